"""The skeleton codec: what the encoder sends beyond the motion, and how the decoder rebuilds a frame.

Both ends share a `SkeletonModel` (the model packet): the skeleton and the segmented model points in
link coordinates, rounded to float32 as the wire carries them, so that encoder and decoder derive
bit-identical residual grids from it. Per frame the encoder sends the link poses and, at a residual
level x > 0, each link's quantized residual maps: depth (against the model's map), the cells' mean
colour, and where in each cell its points lie. The decoder moves the model by the poses; a link with
residual maps is resampled from them (:func:`~skelcomp_core.codec.residuals.resample_residual`): every
cell the frame saw becomes a point with the current radius and colour, and model points remain only
where the grid saw nothing nearby (by default nowhere). Resampling restores what rigid motion misses
in every direction; a radial-only correction (:func:`~skelcomp_core.codec.residuals.apply_residual`)
cannot undo a tangential misregistration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from skelcomp_core.codec.residuals import (
    NO_DATA,
    OFFSET_LEVELS,
    GridTable,
    LinkGrid,
    ReferenceMaps,
    Residual,
    cell_of,
    compute_residuals,
    frame_residuals,
    make_grid,
    reference_maps,
    resample_residual,
)
from skelcomp_core.jit import kernel, readonly
from skelcomp_core.skeleton import Skeleton
from skelcomp_core.track.segment import LinkShapes

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
U8 = npt.NDArray[np.uint8]


@dataclass(frozen=True)
class SkeletonModel:
    """The shared model: skeleton plus model points (link index, link-frame position, colour)."""

    skeleton: Skeleton
    link: I64  # (M,)
    points_link: F64  # (M, 3), exactly float32-representable
    colors: U8  # (M, 3)

    @staticmethod
    def create(
        skeleton: Skeleton, link: npt.ArrayLike, points_link: npt.ArrayLike, colors: npt.ArrayLike
    ) -> SkeletonModel:
        pts = np.asarray(points_link, dtype=np.float32).astype(np.float64)
        return SkeletonModel(
            skeleton, np.asarray(link, dtype=np.int64), pts, np.asarray(colors, dtype=np.uint8)
        )

    @property
    def shapes(self) -> LinkShapes:
        links = self.skeleton.links
        return LinkShapes(np.array([lk.length_m for lk in links]), np.array([lk.radius_m for lk in links]))


@dataclass(frozen=True)
class _LinkGrids:
    grid: LinkGrid
    ref: ReferenceMaps
    members: I64  # model point indices of this link
    cells: I64  # their cells


#: Residual levels whose grids a Codec keeps (each is a few hundred KB to a few MB on the full rig).
GRID_LEVELS = 8


class GridSet:
    """Every link's grid and reference maps at one residual level (derived, never sent)."""

    def __init__(self, model: SkeletonModel, level: float) -> None:
        self.level = level
        self.links: list[_LinkGrids | None] = []
        for i, lk in enumerate(model.skeleton.links):
            members = np.flatnonzero(model.link == i)
            pts = model.points_link[members]
            if len(members) == 0:
                self.links.append(None)
                continue
            grid = make_grid(len(members), lk.radius_m, float(pts[:, 2].min()), float(pts[:, 2].max()), level)
            if grid is None:
                self.links.append(None)
                continue
            ref = reference_maps(pts, model.colors[members], grid)
            self.links.append(_LinkGrids(grid, ref, members, cell_of(pts, grid)))
        self.table = GridTable.create(
            [None if g is None else g.grid for g in self.links],
            [None if g is None else g.ref for g in self.links],
        )

    def grid(self, link: int) -> LinkGrid | None:
        g = self.links[link]
        return None if g is None else g.grid


def segment_cylinders(points: F64 | F32, T_world_link: F64, shapes: LinkShapes, max_dist_m: float) -> I64:
    """:func:`skelcomp_core.segment.segment` without normals (each point to the nearest cylinder
    surface; -1 beyond max_dist_m), in float32 arithmetic (a point whose two nearest cylinders lie
    within float32 rounding of each other may go to either).

    Faster: the points are sorted by height once, and each link only looks at the slab of heights
    its cylinder, grown by its radius and max_dist_m, spans: a point outside it is farther than
    max_dist_m from that cylinder, so it could only win there when it wins nowhere.
    """
    p = np.asarray(points, dtype=np.float32)
    order = np.argsort(p[:, 2])  # any order of equal heights gives the same labels
    ps = p[order]
    zs = ps[:, 2]
    best = np.full(len(p), np.inf, np.float32)
    lab = np.full(len(p), -1, np.int64)
    for i, T in enumerate(T_world_link):
        z0 = T[2, 3]
        z1 = z0 + T[2, 2] * shapes.lengths_m[i]
        grow = shapes.radii_m[i] + max_dist_m
        lo, hi = np.searchsorted(zs, [min(z0, z1) - grow, max(z0, z1) + grow])
        if hi <= lo:
            continue
        pl = (ps[lo:hi] - T[:3, 3].astype(np.float32)) @ T[:3, :3].astype(np.float32)
        over = np.maximum(np.float32(0.0), np.maximum(-pl[:, 2], pl[:, 2] - np.float32(shapes.lengths_m[i])))
        d = np.hypot(np.hypot(pl[:, 0], pl[:, 1]) - np.float32(shapes.radii_m[i]), over)
        seg = best[lo:hi]
        win = d < seg
        seg[win] = d[win]
        lab[lo:hi][win] = i
    lab[~(best <= max_dist_m)] = -1
    labels = np.empty_like(lab)
    labels[order] = lab
    return labels


class Codec:
    """Residual encoding and frame reconstruction over one shared model (both ends use one)."""

    def __init__(
        self,
        model: SkeletonModel,
        depth_step_m: float = 0.001,
        offsets: bool = True,
        reach: int = -1,
        compiled: bool = True,
    ) -> None:
        """offsets: send where in its cell each cell's points lie (else the decoder uses the centre).
        reach: the decoder keeps model points in cells farther than `reach` cells from any cell the
        frame saw; -1 keeps none (measured best against the current frame: every stale point a grid
        gap lets through costs render-PSNR). compiled: the kernels `residuals.frame_residuals` and
        `rebuild` (with offsets and reach -1); False, or another setting, runs the numpy reference."""
        self.model = model
        self.depth_step_m = depth_step_m
        self.offsets = offsets
        self.reach = reach
        self.compiled = compiled
        self._grids: dict[float, GridSet] = {}
        self._angles: dict[float, tuple[I64, F64, F64]] = {}  # level -> the rebuild's angle table
        # The model's points link by link (each link's in their model order), for the rebuild.
        self._by_link = np.argsort(model.link, kind="stable").astype(np.int64)
        self._link_start = np.searchsorted(model.link[self._by_link], np.arange(len(model.skeleton) + 1))

    def grids(self, level: float) -> GridSet:
        """The grids at `level`, kept for the GRID_LEVELS levels used last: a stream whose level
        changes every frame (a hostile one, or one adapting to its link) costs a rebuild of the grids
        a frame, never unbounded memory."""
        gs = self._grids.pop(level, None)
        if gs is None:
            gs = GridSet(self.model, level)
            if len(self._grids) >= GRID_LEVELS:
                old = next(iter(self._grids))  # the least recently used
                del self._grids[old]
                self._angles.pop(old, None)  # and its rebuild's angle table
        self._grids[level] = gs
        return gs

    def residuals(
        self,
        T_world_link: F64,
        points_world: F32 | F64,
        colors: U8,
        level: float,
        labels: I64 | None = None,
        max_dist_m: float = 0.12,
    ) -> list[Residual | None]:
        """Per link, the residual of the current cloud against the model at residual `level`.

        The cloud is segmented onto the fitted skeleton (or `labels` says which link each point
        belongs to: the tracker's own final segmentation); each link's points are taken into its
        frame and resampled on its grid. None for links without a grid (level 0, or no model points).
        """
        gs = self.grids(level)
        L = len(self.model.skeleton)
        out: list[Residual | None] = [None] * L
        if level == 0.0 or len(points_world) == 0:
            return out
        if labels is not None and len(labels) != len(points_world):
            labels = None
        if self.compiled and self.offsets:
            atlas = self.residual_atlas(T_world_link, points_world, colors, level, labels, max_dist_m)
            assert atlas is not None
            return atlas.per_link(gs.table)
        q = np.asarray(points_world, dtype=np.float64)
        if labels is None:
            labels = segment_cylinders(points_world, T_world_link, self.model.shapes, max_dist_m)
        order = np.argsort(labels.astype(np.int16), kind="stable")  # 16-bit keys: a radix sort
        bounds = np.searchsorted(labels[order], np.arange(L + 1))
        links, items = [], []
        for i in range(L):
            g = gs.links[i]
            if g is None:
                continue
            rows = order[bounds[i] : bounds[i + 1]]
            T = T_world_link[i]
            links.append(i)
            items.append((g.ref, g.grid, (q[rows] - T[:3, 3]) @ T[:3, :3], colors[rows]))
        for i, r in zip(
            links, compute_residuals(items, self.depth_step_m, self.offsets, absolute_color=True), strict=True
        ):
            out[i] = r
        return out

    def residual_atlas(
        self,
        T_world_link: F64,
        points_world: F32 | F64,
        colors: U8,
        level: float,
        labels: I64 | None = None,
        max_dist_m: float = 0.12,
    ) -> Atlas | None:
        """Every link's residual maps at once, as the atlases of `GridSet.table` (what the wire
        carries; `residuals` gives the same per link). None at level 0."""
        gs = self.grids(level)
        if level == 0.0:
            return None
        if labels is not None and len(labels) != len(points_world):
            labels = None
        shapes = self.model.shapes
        depth, color, offset = frame_residuals(
            points_world, colors, T_world_link, shapes.lengths_m, shapes.radii_m, gs.table, labels,
            max_dist_m, self.depth_step_m,
        )  # fmt: skip
        return Atlas(depth, color, offset if self.offsets else None, self.depth_step_m)

    def reconstruct(
        self, T_world_link: F64, residuals: list[Residual | None] | Atlas | None, level: float
    ) -> tuple[F32, U8]:
        """The decoded frame: the model moved by the poses, each link with residuals resampled from
        its grid (given per link, or as an Atlas). (N, 3) float32 world points and (N, 3) uint8
        colours."""
        gs = self.grids(level)
        m = self.model
        if self.compiled and self.reach < 0:
            atlas = (
                residuals
                if isinstance(residuals, Atlas) or residuals is None
                else Atlas.of(residuals, gs.table)
            )
            return self._rebuild(level, gs, T_world_link, atlas)
        if isinstance(residuals, Atlas):
            residuals = residuals.per_link(gs.table)
        pts_all: list[F64] = []
        col_all: list[U8] = []
        for i in range(len(m.skeleton)):
            T = T_world_link[i]
            g = gs.links[i]
            res = None if residuals is None else residuals[i]
            if g is None or res is None:
                members = np.flatnonzero(m.link == i)
                p, c = m.points_link[members], m.colors[members]
            else:
                p, c = resample_residual(
                    m.points_link[g.members], m.colors[g.members], g.cells, g.ref, g.grid, res, self.reach
                )
            pts_all.append(p @ T[:3, :3].T + T[:3, 3])
            col_all.append(c)
        pts = np.concatenate(pts_all).astype(np.float32)
        return pts, np.concatenate(col_all)

    def _rebuild(self, level: float, gs: GridSet, T_world_link: F64, atlas: Atlas | None) -> tuple[F32, U8]:
        """`reconstruct` with reach -1 in one compiled pass (`_rebuild`): the same points and colours."""
        t = gs.table
        L = len(self.model.skeleton)
        if atlas is None:
            use = np.zeros(L, bool)
            depth = np.full(t.shape, NO_DATA, np.int16)
            color = np.zeros((*t.shape, 3), np.uint8)
            offset = np.full(t.shape, 255, np.uint8)
            step = self.depth_step_m
        else:
            if atlas.depth.shape != t.shape or atlas.color.shape != (*t.shape, 3):
                raise ValueError(f"residual maps of {atlas.depth.shape}, the model's grids make {t.shape}")
            if atlas.offset is not None and atlas.offset.shape != t.shape:
                raise ValueError(f"offset map of {atlas.offset.shape}, the model's grids make {t.shape}")
            use, depth, color, step = t.has, atlas.depth, atlas.color, atlas.depth_step_m
            offset = atlas.offset if atlas.offset is not None else np.full(t.shape, 255, np.uint8)
        m = self.model
        if level not in self._angles:
            self._angles[level] = _angle_table(np.ascontiguousarray(t.width, np.int64))
        col0, cos_t, sin_t = self._angles[level]
        return _rebuild(
            readonly(m.points_link), readonly(m.colors), self._by_link, self._link_start.astype(np.int64),
            np.ascontiguousarray(T_world_link, np.float64), np.ascontiguousarray(use), t.height, t.width,
            t.z_min_m, t.z_max_m, t.base, t.atlas_width, t.ref_radial_m, col0, cos_t, sin_t,
            readonly(np.ascontiguousarray(depth, np.int16).reshape(-1)),
            readonly(np.ascontiguousarray(color, np.uint8).reshape(-1, 3)),
            readonly(np.ascontiguousarray(offset, np.uint8).reshape(-1)),
            atlas is not None and atlas.offset is not None, step,
        )  # fmt: skip


@dataclass(frozen=True)
class Atlas:
    """One frame's residual maps of every link, stacked as `residuals.GridTable` lays them out."""

    depth: npt.NDArray[np.int16]  # (rows, cols) depth codes, NO_DATA where nothing was seen
    color: U8  # (rows, cols, 3) mean colours
    offset: U8 | None  # (rows, cols) packed cell offsets, or None (cell centres)
    depth_step_m: float

    def per_link(self, table: GridTable) -> list[Residual | None]:
        """Each link's residual maps (views of the atlas); None for links without a grid."""
        out: list[Residual | None] = []
        for i in range(len(table.has)):
            off = None if self.offset is None else table.cells_of(self.offset, i)
            d, c = table.cells_of(self.depth, i), table.cells_of(self.color, i)
            out.append(Residual(d, c, self.depth_step_m, off, absolute_color=True) if table.has[i] else None)
        return out

    @staticmethod
    def of(residuals: list[Residual | None], table: GridTable) -> Atlas | None:
        """The atlas of per-link residuals (absolute colours); None if no link has any."""
        given = [(i, r) for i, r in enumerate(residuals) if r is not None and table.has[i]]
        if not given:
            return None
        depth = np.full(table.shape, NO_DATA, np.int16)
        color = np.full((*table.shape, 3), 128, np.uint8)
        offsets = all(r.offset is not None for _, r in given)
        offset = np.full(table.shape, 255, np.uint8) if offsets else None
        for i, r in given:
            if not r.absolute_color:
                raise ValueError("the compiled rebuild reads absolute colour maps (protocol version >= 3)")
            table.cells_of(depth, i)[...] = r.depth
            table.cells_of(color, i)[...] = r.color
            if offset is not None and r.offset is not None:
                table.cells_of(offset, i)[...] = r.offset
        return Atlas(depth, color, offset, given[0][1].depth_step_m)


@kernel
def _angle_table(W: I64) -> tuple[I64, F64, F64]:
    """Where each link's columns start in the table, and the cosine and sine of the angle of every
    (column, sub-cell offset) of every link's grid: the rebuild looks them up instead of computing
    two transcendentals per seen cell. The same expression as the rebuild had, so the same values."""
    col0 = np.zeros(len(W) + 1, np.int64)
    for i in range(len(W)):
        col0[i + 1] = col0[i] + W[i] * OFFSET_LEVELS
    cos_t = np.empty(col0[-1])
    sin_t = np.empty(col0[-1])
    for i in range(len(W)):
        w = W[i]
        for col in range(w):
            for k in range(OFFSET_LEVELS):
                fu = (k + 0.5) / OFFSET_LEVELS
                theta = (col + fu) / w * 2 * math.pi - math.pi
                cos_t[col0[i] + col * OFFSET_LEVELS + k] = math.cos(theta)
                sin_t[col0[i] + col * OFFSET_LEVELS + k] = math.sin(theta)
    return col0, cos_t, sin_t


@kernel
def _rebuild(
    pts: F64, cols: U8, by_link: I64, link_start: I64, T: F64, use: npt.NDArray[np.bool_], H: I64, W: I64,
    zmin: F64, zmax: F64, base: I64, aw: int, ref: F64, col0: I64, cos_t: F64, sin_t: F64,
    depth: npt.NDArray[np.int16], color: U8, offset: U8, has_offsets: bool, step: float,
) -> tuple[F32, U8]:  # fmt: skip
    """Model points of the links without residuals moved by their poses, and one point per seen cell
    of the links with them (`residuals.resample_residual`), in the world; model points first in
    link order as `Codec.reconstruct` concatenates them. Residual maps as atlases (flattened)."""
    L = T.shape[0]
    n = 0
    for i in range(L):
        if not use[i]:
            n += link_start[i + 1] - link_start[i]
            continue
        for row in range(H[i]):
            for col in range(W[i]):
                if depth[base[i] + row * aw + col] != NO_DATA:
                    n += 1
    out = np.empty((n, 3), np.float32)
    out_c = np.empty((n, 3), np.uint8)
    k = 0
    top = OFFSET_LEVELS - 1
    for i in range(L):
        R = T[i]
        if not use[i]:
            for m in by_link[link_start[i] : link_start[i + 1]]:
                x, y, z = pts[m, 0], pts[m, 1], pts[m, 2]
                for j in range(3):
                    out[k, j] = R[j, 0] * x + R[j, 1] * y + R[j, 2] * z + R[j, 3]
                    out_c[k, j] = cols[m, j]
                k += 1
            continue
        w, h = W[i], H[i]
        for row in range(h):
            for col in range(w):
                c = base[i] + row * aw + col
                if depth[c] == NO_DATA:
                    continue
                ku = OFFSET_LEVELS // 2  # the cell's centre: (7 + 0.5) / 15 is exactly 0.5
                fz = 0.5
                if has_offsets:
                    o = offset[c]
                    ku = int(np.int64(o)) >> 4
                    if ku > top:
                        ku = top
                    fz = (min(o & 0x0F, top) + 0.5) / OFFSET_LEVELS
                r = ref[c] + depth[c] * step
                a = col0[i] + col * OFFSET_LEVELS + ku
                x, y = r * cos_t[a], r * sin_t[a]
                z = zmin[i] + (row + fz) / h * (zmax[i] - zmin[i])
                for j in range(3):
                    out[k, j] = R[j, 0] * x + R[j, 1] * y + R[j, 2] * z + R[j, 3]
                    out_c[k, j] = color[c, j]
                k += 1
    return out, out_c


def warm_up() -> None:
    """Compile (or load) this module's kernel on a two-link model, one link with residuals."""
    from skelcomp_core.skeleton import Link

    links = (Link("a", -1, np.zeros(3), np.array([0.0, 0, 1]), 0.3, 0.05),
             Link("b", 0, np.array([0.0, 0, 0.3]), np.array([0.0, 0, 1]), 0.3, 0.05))  # fmt: skip
    rng = np.random.default_rng(0)
    model = SkeletonModel.create(Skeleton(links), np.repeat([0, 1], 20), rng.random((40, 3)) * 0.05,
                                 np.zeros((40, 3), np.uint8))  # fmt: skip
    codec = Codec(model)
    T = np.tile(np.eye(4), (2, 1, 1))
    res = codec.residuals(T, rng.random((30, 3)) * 0.05, np.zeros((30, 3), np.uint8), 50.0)
    codec.reconstruct(T, [res[0], None], 50.0)
    codec.reconstruct(T, None, 50.0)
