"""The skeleton codec: what the encoder sends beyond the motion, and how the decoder rebuilds a frame.

Both ends share a `SkeletonModel` (the model packet): the skeleton and the segmented model points in
link coordinates, rounded to float32 as the wire carries them, so that encoder and decoder derive
bit-identical residual grids from it. Per frame the encoder sends the link poses and, at a residual
level x > 0, each link's quantized residual maps: depth (against the model's map), the cells' mean
colour, and where in each cell its points lie. The decoder moves the model by the poses; a link with
residual maps is resampled from them (:func:`~skelcomp_core.residuals.resample_residual`): every
cell the frame saw becomes a point with the current radius and colour, and model points remain only
where the grid saw nothing nearby (by default nowhere). Resampling restores what rigid motion misses
in every direction; a radial-only correction (:func:`~skelcomp_core.residuals.apply_residual`)
cannot undo a tangential misregistration.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from skelcomp_core.residuals import (
    LinkGrid,
    ReferenceMaps,
    Residual,
    cell_of,
    compute_residuals,
    make_grid,
    reference_maps,
    resample_residual,
)
from skelcomp_core.segment import LinkShapes
from skelcomp_core.skeleton import Skeleton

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
        self, model: SkeletonModel, depth_step_m: float = 0.001, offsets: bool = True, reach: int = -1
    ) -> None:
        """offsets: send where in its cell each cell's points lie (else the decoder uses the centre).
        reach: the decoder keeps model points in cells farther than `reach` cells from any cell the
        frame saw; -1 keeps none (measured best against the current frame: every stale point a grid
        gap lets through costs render-PSNR)."""
        self.model = model
        self.depth_step_m = depth_step_m
        self.offsets = offsets
        self.reach = reach
        self._grids: dict[float, GridSet] = {}

    def grids(self, level: float) -> GridSet:
        if level not in self._grids:
            self._grids[level] = GridSet(self.model, level)
        return self._grids[level]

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
        q = np.asarray(points_world, dtype=np.float64)
        if labels is None or len(labels) != len(q):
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

    def reconstruct(
        self, T_world_link: F64, residuals: list[Residual | None] | None, level: float
    ) -> tuple[F32, U8]:
        """The decoded frame: the model moved by the poses, each link with residuals resampled from
        its grid. (N, 3) float32 world points and (N, 3) uint8 colours."""
        gs = self.grids(level)
        m = self.model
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
