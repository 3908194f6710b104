"""Global segmentation: every point goes to the cylinder link it fits best (paper Sec. 3.1, 3.4).

Links compete for points, which is what makes segmentation a global measure of the fit: a link that
drifted off its limb loses that limb's points to the links around it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from skelcomp_core.jit import kernel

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


def segment_compiled(
    points: F64,
    T_world_link: F64,
    shapes: LinkShapes,
    normals: F64 | None = None,
    max_dist_m: float = 0.15,
    normal_weight_m: float = 0.02,
) -> tuple[I64, F64]:
    """`segment`, compiled: one pass over the points, every link competing (same labels, tested)."""
    p = np.ascontiguousarray(points, dtype=np.float64)
    if len(p) == 0:
        return np.zeros(0, np.int64), np.zeros(0)
    n = np.zeros((0, 3)) if normals is None else np.ascontiguousarray(normals, dtype=np.float64)
    return _segment(
        p, np.ascontiguousarray(T_world_link, dtype=np.float64), shapes.lengths_m, shapes.radii_m, n,
        normals is not None, max_dist_m, normal_weight_m,
    )  # fmt: skip


@kernel
def _segment(
    p: F64, T: F64, lengths: F64, radii: F64, nrm: F64, use_normals: bool, max_d: float, w: float
) -> tuple[I64, F64]:
    n, L = p.shape[0], T.shape[0]
    labels = np.zeros(n, np.int64)
    best = np.full(n, np.inf)
    slack = max_d + (2.0 * w if use_normals else 0.0)
    mid = np.empty((L, 3))
    reach2 = np.empty(L)
    for i in range(L):
        for j in range(3):
            mid[i, j] = T[i, j, 3] + 0.5 * lengths[i] * T[i, j, 2]
        reach = np.hypot(0.5 * lengths[i], radii[i]) + slack
        reach2[i] = reach * reach
    ball = np.empty(L)
    for i in range(L):
        ball[i] = np.hypot(0.5 * lengths[i], radii[i])
    prev = -1
    for m in range(n):
        best_cost = np.inf
        best_i = -1
        # The previous point's link first (neighbouring points mostly share one): a link whose
        # bounding ball lies farther than the best cost so far cannot win (cost >= distance).
        for step in range(L + 1):
            i = prev if step == 0 else step - 1
            if i < 0 or (step > 0 and i == prev):
                continue
            ox, oy, oz = p[m, 0] - mid[i, 0], p[m, 1] - mid[i, 1], p[m, 2] - mid[i, 2]
            d2_mid = ox * ox + oy * oy + oz * oz
            if d2_mid > reach2[i]:
                continue
            if best_i >= 0 and np.sqrt(d2_mid) - ball[i] > best_cost:
                continue
            R = T[i]
            x = ox * R[0, 0] + oy * R[1, 0] + oz * R[2, 0]
            y = ox * R[0, 1] + oy * R[1, 1] + oz * R[2, 1]
            z = ox * R[0, 2] + oy * R[1, 2] + oz * R[2, 2] + 0.5 * lengths[i]
            radial = np.sqrt(x * x + y * y)
            over = max(0.0, max(-z, z - lengths[i]))
            dr = radial - radii[i]
            d = np.sqrt(dr * dr + over * over)
            cost = d
            if use_normals:
                nx = nrm[m, 0] * R[0, 0] + nrm[m, 1] * R[1, 0] + nrm[m, 2] * R[2, 0]
                ny = nrm[m, 0] * R[0, 1] + nrm[m, 1] * R[1, 1] + nrm[m, 2] * R[2, 1]
                agree = (x * nx + y * ny) / max(radial, 1e-9)
                cost = d + w * (1.0 - agree)
            # Ties go to the lower link index, as in link order.
            if cost < best_cost or (cost == best_cost and i < best_i):
                best_cost = cost
                best_i = i
                best[m] = d
                labels[m] = i
        prev = best_i
        if not best[m] <= max_d:
            labels[m] = -1
    return labels, best


def claim(
    points: F64,
    available: npt.NDArray[np.bool_],
    T_world_link: F64,
    shapes: LinkShapes,
    links: I64,
    parents: I64,
    has_children: npt.NDArray[np.bool_],
    shell_m: float,
) -> npt.NDArray[np.bool_]:
    """(N,) `available` less the points any of `links` explains: within shell_m of its cylinder
    surface, away from the joint ends it shares (the 15% next to its parent, the 15% next to its
    children). What `Tracker._on_surface` marks, for all the links at once."""
    p = np.ascontiguousarray(points, dtype=np.float64)
    return _claim(
        p, np.ascontiguousarray(available, np.bool_), np.ascontiguousarray(T_world_link, np.float64),
        shapes.lengths_m, shapes.radii_m, np.ascontiguousarray(links, np.int64), parents, has_children,
        shell_m,
    )  # fmt: skip


@kernel
def _claim(
    p: F64, available: npt.NDArray[np.bool_], T: F64, lengths: F64, radii: F64, links: I64, parents: I64,
    has_children: npt.NDArray[np.bool_], shell: float,
) -> npt.NDArray[np.bool_]:  # fmt: skip
    out = available.copy()
    for i in links:
        R = T[i]
        lo = 0.15 * lengths[i] if parents[i] >= 0 else -np.inf
        hi = 0.85 * lengths[i] if has_children[i] else lengths[i]
        for m in range(p.shape[0]):
            if not available[m] or not out[m]:
                continue
            ox, oy, oz = p[m, 0] - R[0, 3], p[m, 1] - R[1, 3], p[m, 2] - R[2, 3]
            z = ox * R[0, 2] + oy * R[1, 2] + oz * R[2, 2]
            if not lo < z < hi:
                continue
            x = ox * R[0, 0] + oy * R[1, 0] + oz * R[2, 0]
            y = ox * R[0, 1] + oy * R[1, 1] + oz * R[2, 1]
            if abs(np.sqrt(x * x + y * y) - radii[i]) < shell:
                out[m] = False
    return out


def link_moments(points: F64, labels: I64, T_world_link: F64) -> tuple[F64, I64]:
    """Second moments (L, 3, 3) of each link's labelled points about its joint, in its frame (Eq. 4;
    zeros for a link with none), and the counts (L,): `second_moments` of every link in one pass."""
    p = np.ascontiguousarray(points, dtype=np.float64)
    return _link_moments(p, np.ascontiguousarray(labels, np.int64), np.ascontiguousarray(T_world_link))


@kernel
def _link_moments(p: F64, labels: I64, T: F64) -> tuple[F64, I64]:
    L = T.shape[0]
    S = np.zeros((L, 3, 3))
    counts = np.zeros(L, np.int64)
    for m in range(p.shape[0]):
        i = labels[m]
        if i < 0:
            continue
        R = T[i]
        ox, oy, oz = p[m, 0] - R[0, 3], p[m, 1] - R[1, 3], p[m, 2] - R[2, 3]
        x = ox * R[0, 0] + oy * R[1, 0] + oz * R[2, 0]
        y = ox * R[0, 1] + oy * R[1, 1] + oz * R[2, 1]
        z = ox * R[0, 2] + oy * R[1, 2] + oz * R[2, 2]
        S[i, 0, 0] += x * x
        S[i, 0, 1] += x * y
        S[i, 0, 2] += x * z
        S[i, 1, 1] += y * y
        S[i, 1, 2] += y * z
        S[i, 2, 2] += z * z
        counts[i] += 1
    for i in range(L):
        if counts[i] > 0:
            S[i, 1, 0], S[i, 2, 0], S[i, 2, 1] = S[i, 0, 1], S[i, 0, 2], S[i, 1, 2]
            S[i] /= counts[i]
    return S, counts


def second_moments(points_link: F64) -> F64:
    """(3, 3) second moment of points about the link joint, in the link frame (paper Eq. 4)."""
    if len(points_link) == 0:
        return np.zeros((3, 3))
    out: F64 = points_link.T @ points_link / len(points_link)
    return out


def warm_up() -> None:
    """Compile (or load) this module's kernels on a tiny input."""
    T = np.tile(np.eye(4), (2, 1, 1))
    shapes = LinkShapes(np.array([0.3, 0.2]), np.array([0.05, 0.04]))
    p = np.random.default_rng(0).random((10, 3)) * 0.1
    for n in (None, p):
        segment_compiled(p, T, shapes, n)
    claim(
        p, np.ones(10, bool), T, shapes, np.array([0, 1]), np.array([-1, 0]), np.array([True, False]), 0.015
    )
    link_moments(p, np.zeros(10, np.int64), T)
