"""Prediction residuals on per-link cylindrical grids (Lien & Bajcsy, Sec. 4).

Each link l carries a 2-D grid wrapped around its cylinder: rows run along the link axis (over the
axial extent of the link's model points), columns around it (2 pi R_l). Points in link coordinates
project to a cell by (axial position, azimuth); a map stores per cell the mean radial distance and
the mean colour. The projection is invariant to the link's rigid motion, so the model's maps are
computed once; every frame only the current points Q_l are re-sampled.

Grid size follows the paper: with S = sqrt(|P_l| / (pi R_l L_l)) the grid is (L_l S) x (2 pi R_l S),
about 2 |P_l| cells; a level of x% scales the cell count by x / 100.

Residuals are the current map minus the model's map. Cells the model never saw use the cylinder
itself (radius R_l, mid-grey) as the reference, so a residual there is absolute and the decoder adds
new points: surface seen now that the first frame missed. Cells with no current points carry
`NO_DATA`, and the decoder leaves the model there as rigid motion predicts it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, TypeVar, cast

import numpy as np
import numpy.typing as npt

from skelcomp_core.jit import kernel

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
I16 = npt.NDArray[np.int16]
U8 = npt.NDArray[np.uint8]

A = TypeVar("A", bound=npt.NDArray[Any])

NO_DATA = np.int16(-32768)  # depth-residual code of a cell without current points


@dataclass(frozen=True)
class LinkGrid:
    """The cylindrical grid of one link: `height` rows over [z_min, z_max], `width` columns."""

    height: int
    width: int
    z_min_m: float
    z_max_m: float
    radius_m: float

    @property
    def cells(self) -> int:
        return self.height * self.width

    def centres_link(self, radial: F64) -> F64:
        """(H*W, 3) link-frame points at every cell centre with the given (H*W,) radial distances."""
        rows, cols = np.divmod(np.arange(self.cells), self.width)
        theta = (cols + 0.5) / self.width * 2 * np.pi - np.pi
        z = self.z_min_m + (rows + 0.5) / self.height * (self.z_max_m - self.z_min_m)
        return np.stack([radial * np.cos(theta), radial * np.sin(theta), z], axis=1)


#: Largest side of a link's grid, in cells (the wire's MAX_MAP_DIM of a residual map).
MAX_GRID_DIM = 4096


def make_grid(
    n_points: int, radius_m: float, z_min_m: float, z_max_m: float, level: float
) -> LinkGrid | None:
    """The paper's grid for a link with `n_points` model points at residual level `level` (0-100 %).

    Returns None at level 0 or for a link without points.
    """
    if not 0.0 <= level <= 100.0:
        raise ValueError(f"residual level must be within [0, 100], got {level}")
    length = max(z_max_m - z_min_m, 1e-3)
    if level == 0.0 or n_points == 0:
        return None
    s = np.sqrt(n_points / (np.pi * radius_m * length)) * np.sqrt(level / 100.0)
    # height x width is about 2 n_points x level / 100, unless one side rounds to 1: a link 1e-300 m
    # thin (a hostile model: fuzzing found it) would ask for 1e150 rows. Real grids are far smaller.
    return LinkGrid(
        height=int(min(MAX_GRID_DIM, max(1, round(length * s)))),
        width=int(min(MAX_GRID_DIM, max(1, round(2 * np.pi * radius_m * s)))),
        z_min_m=z_min_m,
        z_max_m=z_max_m,
        radius_m=radius_m,
    )


def _locate(points_link: F64, grid: LinkGrid, margin_m: float = 0.02) -> tuple[I64, F64, F64]:
    """(N,) flat cell index (-1 beyond the axial extent + margin) and where in its cell each point
    lies, (N,) azimuthal and (N,) axial fractions in [0, 1]."""
    theta = np.arctan2(points_link[:, 1], points_link[:, 0])
    uc = (theta + np.pi) / (2 * np.pi) * grid.width
    fc = np.floor(uc)
    col = fc.astype(np.int64) % grid.width
    z = points_link[:, 2]
    uz = (z - grid.z_min_m) / max(grid.z_max_m - grid.z_min_m, 1e-9) * grid.height
    row = np.clip(np.floor(uz).astype(np.int64), 0, grid.height - 1)
    out = row * grid.width + col
    outside = (z < grid.z_min_m - margin_m) | (z > grid.z_max_m + margin_m)
    out[outside] = -1
    return out, uc - fc, np.clip(uz - row, 0.0, 1.0)


def cell_of(points_link: F64, grid: LinkGrid, margin_m: float = 0.02) -> I64:
    """(N,) flat cell index of link-frame points; -1 for points beyond the axial extent + margin."""
    return _locate(points_link, grid, margin_m)[0]


def sample_maps(points_link: F64, colors: U8, grid: LinkGrid) -> tuple[F64, F64, I64]:
    """Per-cell mean radial distance (H*W,), mean colour (H*W, 3) and point count (H*W,)."""
    cell = cell_of(points_link, grid)
    ok = cell >= 0
    c = cell[ok]
    count = np.bincount(c, minlength=grid.cells)
    r = np.hypot(points_link[ok, 0], points_link[ok, 1])
    with np.errstate(invalid="ignore", divide="ignore"):
        radial = np.bincount(c, weights=r, minlength=grid.cells) / count
        col = np.stack(
            [
                np.bincount(c, weights=colors[ok, k].astype(np.float64), minlength=grid.cells) / count
                for k in range(3)
            ],
            axis=1,
        )
    radial[count == 0] = np.nan
    col[count == 0] = np.nan
    return radial, col, count.astype(np.int64)


@dataclass(frozen=True)
class ReferenceMaps:
    """What residuals are measured against: the model's maps, or the bare cylinder where empty."""

    radial_m: F64  # (H*W,)
    color: F64  # (H*W, 3)
    model_has: npt.NDArray[np.bool_]  # (H*W,) the model has points in the cell


def reference_maps(model_points_link: F64, model_colors: U8, grid: LinkGrid) -> ReferenceMaps:
    radial, col, count = sample_maps(model_points_link, model_colors, grid)
    has = count > 0
    radial = np.where(has, radial, grid.radius_m)
    # Mid-grey where the model saw nothing: any absolute colour is then a residual within +-128.
    col = np.where(has[:, None], col, 128.0)
    return ReferenceMaps(radial, col, has)


@dataclass(frozen=True)
class Residual:
    """One link's quantized residual maps, ready for an image codec."""

    depth: I16  # (H, W) radial residual in units of `depth_step_m`; NO_DATA where nothing was seen
    color: U8  # (H, W, 3) colour residual + 128, clipped to [-128, 127]; or, if absolute_color, the
    # cells' mean colour itself (empty cells: any value; 128 here, an image codec may fill them)
    depth_step_m: float
    # (H, W) where in its cell the cell's points lie on average: the azimuth offset in the high
    # nibble, the axial offset in the low one, each in OFFSET_LEVELS steps of the cell; OFFSET_NONE
    # where the cell is empty. None: every point at its cell's centre.
    offset: U8 | None = None
    absolute_color: bool = False


OFFSET_LEVELS = 15  # per axis; packed, the largest code is 0xEE, below OFFSET_NONE
OFFSET_NONE = np.uint8(255)


def compute_residual(
    ref: ReferenceMaps,
    points_link: F64,
    colors: U8,
    grid: LinkGrid,
    depth_step_m: float = 0.001,
    offsets: bool = False,
    absolute_color: bool = False,
) -> Residual:
    """Residual of the current frame's link points (already in the link frame) against `ref`;
    with `offsets`, also where in each cell its points lie (for :func:`resample_residual`); with
    `absolute_color`, the colour map holds the cells' mean colours (see `Residual.color`)."""
    cell, fu, fz = _locate(points_link, grid)
    ok = cell >= 0
    c = cell[ok]
    count = np.bincount(c, minlength=grid.cells)
    seen = count > 0
    inv = 1.0 / np.maximum(count, 1)

    def mean(w: F64) -> F64:
        out: F64 = np.bincount(c, weights=w, minlength=grid.cells) * inv
        return out

    radial = mean(np.hypot(points_link[ok, 0], points_link[ok, 1]))
    cv = colors[ok].astype(np.float64)
    col = np.stack([mean(cv[:, k]) for k in range(3)], axis=1)
    d = np.full(grid.cells, NO_DATA, np.int16)
    q = np.rint((radial[seen] - ref.radial_m[seen]) / depth_step_m)
    d[seen] = np.clip(q, -32767, 32767).astype(np.int16)
    if absolute_color:
        cres = np.full((grid.cells, 3), 128, np.uint8)
        cres[seen] = np.clip(np.rint(col[seen]), 0, 255).astype(np.uint8)
    else:
        cres = np.full((grid.cells, 3), 128, np.uint8)
        cres[seen] = np.clip(np.rint(col[seen] - ref.color[seen]) + 128, 0, 255).astype(np.uint8)
    off: U8 | None = None
    if offsets:
        n = OFFSET_LEVELS
        qu = np.clip(np.floor(mean(fu[ok]) * n), 0, n - 1).astype(np.uint8)
        qz = np.clip(np.floor(mean(fz[ok]) * n), 0, n - 1).astype(np.uint8)
        packed: U8 = ((qu << 4) | qz).astype(np.uint8)
        packed[~seen] = OFFSET_NONE
        off = packed.reshape(grid.height, grid.width)
    return Residual(
        d.reshape(grid.height, grid.width),
        cres.reshape(grid.height, grid.width, 3),
        depth_step_m,
        off,
        absolute_color,
    )


def apply_residual(
    model_points_link: F64,
    model_colors: U8,
    model_cells: I64,
    ref: ReferenceMaps,
    grid: LinkGrid,
    res: Residual,
) -> tuple[F64, U8]:
    """Reconstruct one link: model points moved radially by their cell's residual, recoloured, plus
    new points at the centres of cells the model never saw but the frame did. Link frame.

    model_cells: (M,) precomputed `cell_of(model_points_link, grid)`.
    Returns (K, 3) link-frame points and (K, 3) uint8 colours.
    """
    d = res.depth.reshape(-1)
    dc = res.color.reshape(-1, 3).astype(np.float64) - 128.0
    seen = d != NO_DATA
    pts = model_points_link.copy()
    col = model_colors.astype(np.float64)
    inside = model_cells >= 0
    mc = model_cells[inside]
    upd = seen[mc]
    rows = np.flatnonzero(inside)[upd]
    cells = mc[upd]
    # Move each model point by its cell's change of mean radius: the cell's surface moves as a whole.
    r_old = np.hypot(pts[rows, 0], pts[rows, 1])
    r_new = np.maximum(r_old + d[cells] * res.depth_step_m, 0.0)
    k = np.divide(r_new, r_old, out=np.ones_like(r_old), where=r_old > 1e-9)
    pts[rows, :2] *= k[:, None]
    col[rows] += dc[cells]
    new = np.flatnonzero(seen & ~ref.model_has)
    if new.size:
        radial = ref.radial_m + d.astype(np.float64) * res.depth_step_m
        pts = np.concatenate([pts, grid.centres_link(radial)[new]])
        col = np.concatenate([col, ref.color[new] + dc[new]])
    out_col: U8 = np.clip(np.rint(col), 0, 255).astype(np.uint8)
    return pts, out_col


def covered_cells(seen: npt.NDArray[np.bool_], grid: LinkGrid, reach: int) -> npt.NDArray[np.bool_]:
    """(H*W,) cells within `reach` cells (rows, and columns around the seam) of a seen cell."""
    from scipy.ndimage import maximum_filter

    s = seen.reshape(grid.height, grid.width).astype(np.uint8)
    size = 2 * reach + 1
    rows = maximum_filter(s, size=(size, 1), mode="constant", cval=0)
    out = maximum_filter(rows, size=(1, size), mode="wrap")
    return np.asarray(out.reshape(-1) > 0)


def resample_residual(
    model_points_link: F64,
    model_colors: U8,
    model_cells: I64,
    ref: ReferenceMaps,
    grid: LinkGrid,
    res: Residual,
    reach: int = 2,
) -> tuple[F64, U8]:
    """Reconstruct one link from the grid itself: every cell the frame saw becomes one point at its
    centre (axial position, azimuth) with the current mean radius and colour; model points remain
    only where no cell within `reach` cells saw anything (surface the frame did not see at all, e.g.
    behind an occluder), so the grid's sampling gaps do not mix stale points into current surface.

    Unlike :func:`apply_residual` this restores tangential change too (a misregistered stripe is
    resampled where it is now) and adds the surface the model never saw. Link frame.
    Returns (K, 3) link-frame points and (K, 3) uint8 colours.
    """
    d = res.depth.reshape(-1)
    seen = d != NO_DATA
    idx = np.flatnonzero(seen)
    radial = ref.radial_m[idx] + d[idx].astype(np.float64) * res.depth_step_m
    rows, cols = np.divmod(idx, grid.width)
    fu = fz = np.full(len(idx), 0.5)
    if res.offset is not None:
        o = res.offset.reshape(-1)[idx]
        top = OFFSET_LEVELS - 1  # a corrupt code stays within its cell
        fu = (np.minimum(o >> 4, top) + 0.5) / OFFSET_LEVELS
        fz = (np.minimum(o & 0x0F, top) + 0.5) / OFFSET_LEVELS
    theta = (cols + fu) / grid.width * 2 * np.pi - np.pi
    z = grid.z_min_m + (rows + fz) / grid.height * (grid.z_max_m - grid.z_min_m)
    pts = np.stack([radial * np.cos(theta), radial * np.sin(theta), z], axis=1)
    cmap = res.color.reshape(-1, 3)[idx]
    if res.absolute_color:
        col: U8 = np.ascontiguousarray(cmap, dtype=np.uint8)
    else:
        col = np.clip(np.rint(ref.color[idx] + cmap.astype(np.float64) - 128.0), 0, 255).astype(np.uint8)
    if reach >= 0:
        cov = covered_cells(seen, grid, reach)
        keep = (model_cells < 0) | ~cov[np.maximum(model_cells, 0)]
        if keep.any():
            pts = np.concatenate([pts, model_points_link[keep]])
            col = np.concatenate([col, model_colors[keep]])
    return pts, col


def compute_residuals(
    items: list[tuple[ReferenceMaps, LinkGrid, F64, U8]],
    depth_step_m: float = 0.001,
    offsets: bool = False,
    absolute_color: bool = False,
) -> list[Residual]:
    """:func:`compute_residual` of several links at once, (ref, grid, link-frame points, colours)
    each: the same result, with one set of per-cell sums over all links' cells (about 3x faster
    than one call per link for the 15 links of a body)."""
    if not items:
        return []
    sizes = np.array([len(p) for _, _, p, _ in items])
    cells = np.array([g.cells for _, g, _, _ in items])
    base = np.concatenate([[0], np.cumsum(cells)])
    link = np.repeat(np.arange(len(items)), sizes)
    p = np.concatenate([pts for _, _, pts, _ in items]) if sizes.sum() else np.zeros((0, 3))
    col_in = np.concatenate([c for _, _, _, c in items]) if sizes.sum() else np.zeros((0, 3), np.uint8)
    width = np.array([g.width for _, g, _, _ in items])[link]
    height = np.array([g.height for _, g, _, _ in items])[link]
    z_min = np.array([g.z_min_m for _, g, _, _ in items])[link]
    z_max = np.array([g.z_max_m for _, g, _, _ in items])[link]
    # As _locate, per point with its own link's grid.
    theta = np.arctan2(p[:, 1], p[:, 0])
    uc = (theta + np.pi) / (2 * np.pi) * width
    fc = np.floor(uc)
    colm = fc.astype(np.int64) % width
    z = p[:, 2]
    uz = (z - z_min) / np.maximum(z_max - z_min, 1e-9) * height
    row = np.clip(np.floor(uz).astype(np.int64), 0, height - 1)
    ok = (z >= z_min - 0.02) & (z <= z_max + 0.02)
    c = (base[link] + row * width + colm)[ok]
    total = int(base[-1])
    count = np.bincount(c, minlength=total)
    seen = count > 0
    inv = 1.0 / np.maximum(count, 1)

    def mean(w: F64) -> F64:
        out: F64 = np.bincount(c, weights=w, minlength=total) * inv
        return out

    radial = mean(np.hypot(p[ok, 0], p[ok, 1]))
    cv = col_in[ok].astype(np.float64)
    col = np.stack([mean(cv[:, k]) for k in range(3)], axis=1)
    ref_r = np.concatenate([r.radial_m for r, _, _, _ in items])
    d = np.full(total, NO_DATA, np.int16)
    d[seen] = np.clip(np.rint((radial[seen] - ref_r[seen]) / depth_step_m), -32767, 32767).astype(np.int16)
    cres = np.full((total, 3), 128, np.uint8)
    if absolute_color:
        cres[seen] = np.clip(np.rint(col[seen]), 0, 255).astype(np.uint8)
    else:
        ref_c = np.concatenate([r.color for r, _, _, _ in items])
        cres[seen] = np.clip(np.rint(col[seen] - ref_c[seen]) + 128, 0, 255).astype(np.uint8)
    packed: U8 | None = None
    if offsets:
        n = OFFSET_LEVELS
        qu = np.clip(np.floor(mean((uc - fc)[ok]) * n), 0, n - 1).astype(np.uint8)
        qz = np.clip(np.floor(mean(np.clip(uz - row, 0.0, 1.0)[ok]) * n), 0, n - 1).astype(np.uint8)
        packed = ((qu << 4) | qz).astype(np.uint8)
        packed[~seen] = OFFSET_NONE
    out = []
    for j, (_, g, _, _) in enumerate(items):
        a, b = int(base[j]), int(base[j + 1])
        off = None if packed is None else packed[a:b].reshape(g.height, g.width)
        out.append(
            Residual(
                d[a:b].reshape(g.height, g.width),
                cres[a:b].reshape(g.height, g.width, 3),
                depth_step_m,
                off,
                absolute_color,
            )
        )
    return out


# --------------------------------------------------------------------------------------------------
# Compiled: a whole frame's grids in one pass (encoder), and a whole frame rebuilt (decoder)
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GridTable:
    """Every link's grid in one image, the atlas the kernels and the wire use: the grids packed on
    shelves as wide as the widest grid (`_shelves`); cells between them hold no data. Link i's
    cell (row, col) is atlas cell base[i] + row * atlas_width + col, base[i] being its first cell."""

    has: npt.NDArray[np.bool_]  # (L,) the link has a grid
    height: I64  # (L,)
    width: I64  # (L,)
    z_min_m: F64  # (L,)
    z_max_m: F64  # (L,)
    base: I64  # (L,) first atlas cell of each link's grid
    atlas_height: int
    atlas_width: int
    ref_radial_m: F64  # (atlas cells,) the reference radius of each cell, 0 past a grid's width

    @staticmethod
    def create(grids: list[LinkGrid | None], refs: list[ReferenceMaps | None]) -> GridTable:
        has = np.array([g is not None for g in grids])
        h = np.array([g.height if g else 0 for g in grids], np.int64)
        w = np.array([g.width if g else 0 for g in grids], np.int64)
        zmin = np.array([g.z_min_m if g else 0.0 for g in grids])
        zmax = np.array([g.z_max_m if g else 0.0 for g in grids])
        aw, ah, row0, col0 = _shelves(h, w)
        ref = np.zeros((ah, aw))
        for i, r in enumerate(refs):
            if r is not None and has[i]:
                ref[row0[i] : row0[i] + h[i], col0[i] : col0[i] + w[i]] = r.radial_m.reshape(h[i], w[i])
        return GridTable(has, h, w, zmin, zmax, row0 * aw + col0, ah, aw, ref.reshape(-1))

    @property
    def shape(self) -> tuple[int, int]:
        """The atlas (rows, columns)."""
        return self.atlas_height, self.atlas_width

    def cells_of(self, atlas: A, link: int) -> A:
        """Link `link`'s (H, W, ...) grid: a view of an (atlas rows, atlas columns, ...) array."""
        r0, c0 = divmod(int(self.base[link]), max(self.atlas_width, 1))
        return cast(A, atlas[r0 : r0 + int(self.height[link]), c0 : c0 + int(self.width[link])])


def _shelves(h: I64, w: I64) -> tuple[int, int, I64, I64]:
    """Grids of heights h and widths w packed on shelves as wide as the widest grid: the tallest
    first, each on the first shelf it fits beside the grids already there, else on a new shelf.
    Returns (atlas width, atlas height, each grid's first row, first column); deterministic, so
    both ends lay out the same atlas from the same model."""
    aw = int(w.max(initial=0))
    row0 = np.zeros(len(h), np.int64)
    col0 = np.zeros(len(h), np.int64)
    shelves: list[list[int]] = []  # [first row, height, next free column]
    top = 0
    for i in sorted(range(len(h)), key=lambda k: (-int(h[k]), k)):
        if h[i] == 0 or w[i] == 0:
            continue
        for sh in shelves:
            if h[i] <= sh[1] and sh[2] + w[i] <= aw:
                row0[i], col0[i] = sh[0], sh[2]
                sh[2] += int(w[i])
                break
        else:
            shelves.append([top, int(h[i]), int(w[i])])
            row0[i], col0[i] = top, 0
            top += int(h[i])
    return aw, top, row0, col0


def frame_residuals(
    points_world: F32 | F64,
    colors: U8,
    T_world_link: F64,
    lengths_m: F64,
    radii_m: F64,
    table: GridTable,
    labels: I64 | None,
    max_dist_m: float,
    depth_step_m: float,
) -> tuple[I16, U8, U8]:
    """The residual maps of every link with a grid, in one pass over a frame's points: what
    `codec.segment_cylinders` (when no `labels` say which link each point is on) and
    `compute_residuals(..., offsets=True, absolute_color=True)` give (tested), as atlases of
    `table` (see GridTable): depth codes (rows, cols) int16 with NO_DATA where nothing was seen,
    mean colours (rows, cols, 3) uint8 (128 where nothing was seen) and packed offsets (rows, cols)
    uint8 (OFFSET_NONE likewise)."""
    p = np.ascontiguousarray(points_world, dtype=np.float64)
    lab = np.zeros(0, np.int64) if labels is None else np.ascontiguousarray(labels, np.int64)
    if labels is not None and len(lab) != len(p):
        raise ValueError(f"{len(lab)} labels for {len(p)} points")
    t = table
    depth, color, offset = _frame_residuals(
        p, np.ascontiguousarray(colors, np.uint8), np.ascontiguousarray(T_world_link, np.float64),
        lengths_m, radii_m, t.has, t.height, t.width, t.z_min_m, t.z_max_m, t.base, t.atlas_width,
        t.ref_radial_m, lab, labels is not None, max_dist_m, depth_step_m,
    )  # fmt: skip
    return depth.reshape(t.shape), color.reshape(*t.shape, 3), offset.reshape(t.shape)


# Kept whole: one compiled pass over a frame's points into cell sums, then one over the cells.
@kernel
def _frame_residuals(
    p: F64, colors: U8, T: F64, lengths: F64, radii: F64, has: npt.NDArray[np.bool_], H: I64, W: I64,
    zmin: F64, zmax: F64, base: I64, aw: int, ref: F64, labels: I64, use_labels: bool, max_d: float,
    step: float,
) -> tuple[I16, U8, U8]:  # fmt: skip
    total = ref.shape[0]
    count = np.zeros(total, np.int64)
    sums = np.zeros((total, 6))  # radius, r, g, b, azimuth and axial offset within the cell
    prev = -1
    if not use_labels:
        vox, lo, size, dims = _link_voxels(p, T, lengths, radii, max_d)
        L = T.shape[0]
        mid = np.empty((L, 3))
        ball = np.empty(L)
        for i in range(L):
            for j in range(3):
                mid[i, j] = T[i, j, 3] + 0.5 * lengths[i] * T[i, j, 2]
            ball[i] = math.sqrt(0.25 * lengths[i] ** 2 + radii[i] ** 2)
    for m in range(p.shape[0]):
        x, y, z = p[m, 0], p[m, 1], p[m, 2]
        if use_labels:
            best = labels[m]
        else:  # the nearest cylinder surface within max_d (codec.segment_cylinders)
            best, best_d = -1, np.inf
            ix = min(max(int((x - lo[0]) / size), 0), dims[0] - 1)
            iy = min(max(int((y - lo[1]) / size), 0), dims[1] - 1)
            iz = min(max(int((z - lo[2]) / size), 0), dims[2] - 1)
            bits = vox[ix, iy, iz]
            # The previous point's link first (neighbouring pixels mostly share one): once a near
            # surface is known, a link whose bounding ball is farther cannot win and is skipped.
            if prev >= 0 and (bits >> prev) & 1:
                best, best_d = prev, _surface_distance(x, y, z, T[prev], lengths[prev], radii[prev])
            i = 0
            while bits:
                if bits & 1 and i != prev:
                    ox, oy, oz = x - mid[i, 0], y - mid[i, 1], z - mid[i, 2]
                    lb = math.sqrt(ox * ox + oy * oy + oz * oz) - ball[i]
                    if lb <= best_d:
                        d = _surface_distance(x, y, z, T[i], lengths[i], radii[i])
                        if d < best_d or (d == best_d and i < best):
                            best, best_d = i, d
                bits >>= 1
                i += 1
            prev = best
            if not best_d <= max_d:
                best = -1
        if best < 0 or not has[best]:
            continue
        R = T[best]
        ox, oy, oz = x - R[0, 3], y - R[1, 3], z - R[2, 3]
        lx = ox * R[0, 0] + oy * R[1, 0] + oz * R[2, 0]
        ly = ox * R[0, 1] + oy * R[1, 1] + oz * R[2, 1]
        lz = ox * R[0, 2] + oy * R[1, 2] + oz * R[2, 2]
        if lz < zmin[best] - 0.02 or lz > zmax[best] + 0.02:
            continue
        w, h = W[best], H[best]
        uc = (math.atan2(ly, lx) + math.pi) / (2 * math.pi) * w
        fc = math.floor(uc)
        col = int(fc) % w
        uz = (lz - zmin[best]) / max(zmax[best] - zmin[best], 1e-9) * h
        row = min(max(math.floor(uz), 0), h - 1)
        c = base[best] + row * aw + col
        count[c] += 1
        sums[c, 0] += math.sqrt(lx * lx + ly * ly)
        sums[c, 1] += colors[m, 0]
        sums[c, 2] += colors[m, 1]
        sums[c, 3] += colors[m, 2]
        sums[c, 4] += uc - fc
        sums[c, 5] += min(max(uz - row, 0.0), 1.0)
    depth = np.full(total, NO_DATA, np.int16)
    color = np.full((total, 3), 128, np.uint8)
    offset = np.full(total, OFFSET_NONE, np.uint8)
    n_lv = OFFSET_LEVELS
    for c in range(total):
        if count[c] == 0:
            continue
        inv = 1.0 / count[c]
        q = np.rint((sums[c, 0] * inv - ref[c]) / step)
        depth[c] = np.int16(min(max(q, -32767.0), 32767.0))
        for k in range(3):
            color[c, k] = np.uint8(min(max(np.rint(sums[c, 1 + k] * inv), 0.0), 255.0))
        qu = int(min(max(math.floor(sums[c, 4] * inv * n_lv), 0.0), n_lv - 1.0))
        qz = int(min(max(math.floor(sums[c, 5] * inv * n_lv), 0.0), n_lv - 1.0))
        offset[c] = np.uint8((qu << 4) | qz)
    return depth, color, offset


@kernel
def _surface_distance(x: float, y: float, z: float, R: F64, length: float, radius: float) -> float:
    """Distance of (x, y, z) to the surface of the cylinder of pose R (joint at its origin, axis z)."""
    ox, oy, oz = x - R[0, 3], y - R[1, 3], z - R[2, 3]
    lx = ox * R[0, 0] + oy * R[1, 0] + oz * R[2, 0]
    ly = ox * R[0, 1] + oy * R[1, 1] + oz * R[2, 1]
    lz = ox * R[0, 2] + oy * R[1, 2] + oz * R[2, 2]
    over = max(0.0, max(-lz, lz - length))
    dr = math.sqrt(lx * lx + ly * ly) - radius
    return math.sqrt(dr * dr + over * over)


@kernel
def _link_voxels(p: F64, T: F64, lengths: F64, radii: F64, max_d: float) -> tuple[I64, F64, float, I64]:
    """Which links may lie within max_d of the points of each voxel: (nx, ny, nz) bit masks (bit i:
    link i) over the points' bounding box, a link marked in every voxel its cylinder's box grown by
    its radius and max_d touches (so every other link is farther than max_d). Voxels of about 8 cm
    (fewer, larger ones for a cloud spread wide)."""
    lo = np.empty(3)
    hi = np.empty(3)
    for j in range(3):
        lo[j], hi[j] = np.inf, -np.inf
    for m in range(p.shape[0]):
        for j in range(3):
            lo[j] = min(lo[j], p[m, j])
            hi[j] = max(hi[j], p[m, j])
    size = 0.08
    for j in range(3):
        if not lo[j] <= hi[j]:
            lo[j], hi[j] = 0.0, 0.0
    while (hi[0] - lo[0]) * (hi[1] - lo[1]) * (hi[2] - lo[2]) / size**3 > 1e6:
        size *= 2
    dims = np.empty(3, np.int64)
    for j in range(3):
        dims[j] = int((hi[j] - lo[j]) / size) + 1
    vox = np.zeros((dims[0], dims[1], dims[2]), np.int64)
    for i in range(min(T.shape[0], 63)):
        g = radii[i] + max_d
        a = np.empty(3, np.int64)
        b = np.empty(3, np.int64)
        for j in range(3):
            e0, e1 = T[i, j, 3], T[i, j, 3] + T[i, j, 2] * lengths[i]
            a[j] = max(math.floor((min(e0, e1) - g - lo[j]) / size), 0)
            b[j] = min(math.floor((max(e0, e1) + g - lo[j]) / size), dims[j] - 1)
        for ix in range(a[0], b[0] + 1):
            for iy in range(a[1], b[1] + 1):
                for iz in range(a[2], b[2] + 1):
                    vox[ix, iy, iz] |= 1 << i
    return vox, lo, size, dims


def fill_unseen(color: U8, seen: npt.NDArray[np.bool_], box: int = 5) -> U8:
    """(H, W, 3) uint8 with each cell not `seen` set to the mean colour of the seen cells in the
    `box` x `box` cells around it (image edges replicated), or of all seen cells where none is that
    near: what a decoder never reads, made smooth so that an image codec spends few bytes on it and
    rings little into the seen cells. (services.compress.fill_empty does it with OpenCV.)"""
    if seen.all() or not seen.any():
        return color
    return _fill_unseen(np.ascontiguousarray(color), np.ascontiguousarray(seen), box)


@kernel
def _fill_unseen(color: U8, seen: npt.NDArray[np.bool_], box: int) -> U8:
    h, w = seen.shape
    out = color.copy()
    r = box // 2
    # The seen cells' colours and a count of 1 (others 0), box-summed along each row, then down
    # each column (cells past the image edges repeat the edge cells, as a replicated border). The
    # sums are of integers, so int32 holds them exactly (a third faster than float64: half the memory).
    v = np.zeros((h, w, 4), np.int32)
    total = np.zeros(4, np.int64)
    for i in range(h):
        for j in range(w):
            if seen[i, j]:
                for k in range(3):
                    v[i, j, k] = color[i, j, k]
                    total[k] += color[i, j, k]
                v[i, j, 3] = 1
                total[3] += 1
    rows = np.empty((h, w, 4), np.int32)
    for i in range(h):
        for k in range(4):
            acc = 0
            for dj in range(-r, r + 1):
                acc += v[i, min(max(dj, 0), w - 1), k]
            rows[i, 0, k] = acc
            for j in range(1, w):  # a running sum: one cell in, one out
                acc += v[i, min(j + r, w - 1), k] - v[i, max(j - r - 1, 0), k]
                rows[i, j, k] = acc
    for i in range(h):
        for j in range(w):
            if seen[i, j]:
                continue
            a0 = a1 = a2 = n = 0
            for di in range(-r, r + 1):
                ii = min(max(i + di, 0), h - 1)
                a0 += rows[ii, j, 0]
                a1 += rows[ii, j, 1]
                a2 += rows[ii, j, 2]
                n += rows[ii, j, 3]
            if n == 0:  # no seen cell in the box: the mean of all seen cells
                b0, b1, b2, m = float(total[0]), float(total[1]), float(total[2]), float(total[3])
            else:
                b0, b1, b2, m = float(a0), float(a1), float(a2), float(n)
            out[i, j, 0] = np.uint8(min(max(np.rint(b0 / m), 0.0), 255.0))
            out[i, j, 1] = np.uint8(min(max(np.rint(b1 / m), 0.0), 255.0))
            out[i, j, 2] = np.uint8(min(max(np.rint(b2 / m), 0.0), 255.0))
    return out


def warm_up() -> None:
    """Compile (or load) this module's kernels on a tiny grid."""
    g = LinkGrid(2, 3, 0.0, 0.3, 0.05)
    ref = ReferenceMaps(np.full(6, 0.05), np.full((6, 3), 128.0), np.ones(6, bool))
    table = GridTable.create([g], [ref])
    pts = np.array([[0.05, 0.0, 0.1], [0.0, 0.05, 0.2]])
    T = np.eye(4)[None]
    for labels in (None, np.zeros(2, np.int64)):
        _, color, _ = frame_residuals(pts, np.zeros((2, 3), np.uint8), T, np.array([0.3]), np.array([0.05]),
                                      table, labels, 0.12, 0.001)  # fmt: skip
        fill_unseen(color, np.array([[True, False, False], [False, False, True]]))
