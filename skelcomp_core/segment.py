"""Global segmentation: every point goes to the cylinder link it fits best (paper Sec. 3.1, 3.4).

Links compete for points, which is what makes segmentation a global measure of the fit: a link that
drifted off its limb loses that limb's points to the links around it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]


@dataclass(frozen=True)
class LinkShapes:
    """Cylinder sizes of the L links (metres)."""

    lengths_m: F64  # (L,)
    radii_m: F64  # (L,)


def points_in_links(points: F64, T_world_link: F64) -> F64:
    """(N, L, 3) every point in every link's frame (link z along the axis, origin at the joint)."""
    # One small matmul per link beats a (N, L, 3) einsum by an order of magnitude.
    out = np.empty((len(points), len(T_world_link), 3))
    for i, T in enumerate(T_world_link):
        out[:, i, :] = (points - T[:3, 3]) @ T[:3, :3]
    return out


def cylinder_distance(points: F64, T_world_link: F64, shapes: LinkShapes) -> tuple[F64, F64]:
    """Distance of each point to each link's cylinder surface, and the radial unit directions.

    Returns (N, L) distances in metres (beyond the ends, the distance to the nearest rim grows with
    the axial overshoot) and (N, L, 3) world-frame radial directions from the axis to the point.
    """
    pl = points_in_links(points, T_world_link)
    radial = np.hypot(pl[..., 0], pl[..., 1])
    over = np.maximum(0.0, np.maximum(-pl[..., 2], pl[..., 2] - shapes.lengths_m[None, :]))
    d = np.hypot(radial - shapes.radii_m[None, :], over)
    inv_r = 1.0 / np.maximum(radial, 1e-9)
    rdir = np.empty_like(pl)
    for i, T in enumerate(T_world_link):
        rdir[:, i, :] = (pl[:, i, :2] * inv_r[:, i, None]) @ T[:3, :2].T
    return d, rdir


def segment(
    points: F64,
    T_world_link: F64,
    shapes: LinkShapes,
    normals: F64 | None = None,
    max_dist_m: float = 0.15,
    normal_weight_m: float = 0.02,
    allowed: npt.NDArray[np.bool_] | None = None,
) -> tuple[I64, F64]:
    """Assign each (N, 3) world point to a link; -1 where no cylinder is within max_dist_m.

    With normals, a link whose radial direction disagrees with the point's normal pays up to
    2 * normal_weight_m: a tie-break between two nearby limbs, not a veto. `allowed` (L,) restricts
    the competition to some links. Returns labels (N,) and the winning distance (N,) (for an
    unlabelled point: beyond max_dist_m, possibly inf).
    """
    if len(points) == 0:
        return np.zeros(0, np.int64), np.zeros(0)
    n = len(points)
    best_cost = np.full(n, np.inf)
    best = np.full(n, np.inf)
    labels = np.zeros(n, np.int64)
    # A link only competes for the points inside its bounding ball grown by max_dist_m and the
    # largest normal penalty: outside it, its cost exceeds that of any link within max_dist_m, so
    # it could win only points that end up unlabelled anyway. Same labels, a fraction of the work.
    slack = max_dist_m + (2.0 * normal_weight_m if normals is not None else 0.0)
    # One link at a time on (n,) arrays: no (N, L, 3) temporaries, same result as cylinder_distance.
    for i, T in enumerate(T_world_link):
        if allowed is not None and not allowed[i]:
            continue
        R, t = T[:3, :3], T[:3, 3]
        length, radius = shapes.lengths_m[i], shapes.radii_m[i]
        off = points - (t + 0.5 * length * R[:, 2])  # from the middle of the axis
        reach = float(np.hypot(0.5 * length, radius)) + slack
        near = np.flatnonzero(np.einsum("ni,ni->n", off, off) <= reach * reach)
        pl = off[near] @ R
        pl[:, 2] += 0.5 * length
        radial = np.hypot(pl[:, 0], pl[:, 1])
        over = np.maximum(0.0, np.maximum(-pl[:, 2], pl[:, 2] - length))
        d = np.hypot(radial - radius, over)
        cost = d
        if normals is not None:
            nl = normals[near] @ R[:, :2]  # the normal's radial components in the link frame
            agree = (pl[:, 0] * nl[:, 0] + pl[:, 1] * nl[:, 1]) / np.maximum(radial, 1e-9)
            cost = d + normal_weight_m * (1.0 - agree)
        win = cost < best_cost[near]
        won = near[win]
        best_cost[won] = cost[win]
        best[won] = d[win]
        labels[won] = i
    labels[~(best <= max_dist_m)] = -1
    return labels, best


def second_moments(points_link: F64) -> F64:
    """(3, 3) second moment of points about the link joint, in the link frame (paper Eq. 4)."""
    if len(points_link) == 0:
        return np.zeros((3, 3))
    out: F64 = points_link.T @ points_link / len(points_link)
    return out
