"""Point-to-point ICP with Kabsch updates, optionally constrained to rotate about a joint.

Building block of ARTICP (Lien & Bajcsy Sec. 3.2): each link is registered to the current cloud by ICP;
the articulation constraint replaces both centroids of the Kabsch problem (Eq. 2) by the joint
position, so the link rotates about its joint and stays attached.

`multi_icp`, the tracker's batched ICP, can instead take Gauss-Newton steps on the point-to-plane
error (the target's normals) blended with the point-to-point one, still about the joint
(`ICPConfig.point_to_plane`): on noisy limbs it stops sooner with the limb axis closer to the truth.

Correspondences come from a caller-supplied function (an NCKDTree or a PlainKDTree query bound to the
link's fixed normals/colours), so ICP itself knows nothing about clustering. Binding the source's
*original* normals/colours keeps each point's search cells fixed across iterations, which is what
Theorem 3.1 needs for monotone convergence.
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from skelcomp_core.camera import transform_points
from skelcomp_core.track.nckdtree import PlainKDTree

F64 = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
CorrespondenceFn = Callable[[F64], tuple[F64, IntArray]]


def _weighted_inputs(p: F64, q: F64, weights: F64 | None) -> tuple[F64, F64, F64]:
    p = np.asarray(p, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape != q.shape:
        raise ValueError(f"p and q must both be (N, 3), got {p.shape} and {q.shape}")
    if p.shape[0] == 0:
        raise ValueError("kabsch needs at least one point pair")
    w = np.ones(p.shape[0]) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (p.shape[0],) or np.any(w < 0) or not np.all(np.isfinite(w)) or w.sum() <= 0:
        raise ValueError("weights must be (N,), finite, non-negative and not all zero")
    return p, q, w


def _rotation_from_covariance(H: F64) -> F64:
    """Proper rotation R maximising trace(R H) for H = sum w (p - c_p)(q - c_q)^T."""
    U, _, Vt = np.linalg.svd(H)
    # Flip the least-significant axis if needed so the result is a rotation, not a reflection.
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    D = np.diag([1.0, 1.0, d if d != 0 else 1.0])
    R: F64 = Vt.T @ D @ U.T
    return R


def kabsch(p: F64, q: F64, weights: F64 | None = None) -> tuple[F64, F64]:
    """Rigid (R, t) minimising sum_i w_i |R p_i + t - q_i|^2.

    p, q: (N, 3) float64 corresponding points, metres (p in the source frame, q in the target frame);
    weights: (N,) non-negative. Returns R (3, 3) proper rotation (det +1) and t (3,) metres.
    """
    p, q, w = _weighted_inputs(p, q, weights)
    wn = w / w.sum()
    cp = wn @ p
    cq = wn @ q
    R = _rotation_from_covariance((p - cp).T @ ((q - cq) * wn[:, None]))
    t: F64 = cq - R @ cp
    return R, t


def kabsch_about(p: F64, q: F64, pivot: F64, weights: F64 | None = None) -> F64:
    """Rotation R about `pivot` minimising sum_i w_i |R (p_i - pivot) + pivot - q_i|^2.

    The articulation-constrained Kabsch of Sec. 3.2: both centroids of Eq. 2 are replaced by the joint
    position, so the motion keeps the joint fixed; the matching translation is t = pivot - R pivot.
    p, q: (N, 3) float64 metres, pivot: (3,) metres, same frame as p and q. Returns R (3, 3), det +1.
    """
    p, q, w = _weighted_inputs(p, q, weights)
    c = np.asarray(pivot, dtype=np.float64)
    if c.shape != (3,):
        raise ValueError(f"pivot must be (3,), got {c.shape}")
    return _rotation_from_covariance((p - c).T @ ((q - c) * w[:, None]))


def rigid_transform(R: F64, t: F64) -> F64:
    """(4, 4) homogeneous transform from a (3, 3) rotation and (3,) translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


@dataclass(frozen=True)
class ICPConfig:
    max_iterations: int = 20
    max_corr_dist_m: float = 0.1  # pairs farther apart are outliers (metres)
    trim_fraction: float = 0.1  # drop this worst fraction of the remaining pairs each iteration
    min_pairs: int = 10  # fewer inlier pairs than this: give up
    convergence_m: float = 1e-4  # stop when an update moves the paired points by less than this (RMS, m)
    # multi_icp with target normals only: Gauss-Newton steps on the point-to-plane error plus
    # point_weight times the point-to-point error (_plane_steps) instead of Kabsch steps.
    point_to_plane: bool = False
    point_weight: float = 0.1
    # multi_icp's plane steps only: each update is this multiple of the Gauss-Newton step
    # (over-relaxation; 1 = plain Gauss-Newton). ICP with moving correspondences closes a steady
    # share of the remaining gap per step; a group whose error rises falls back to 1 for good.
    relaxation: float = 1.0

    def __post_init__(self) -> None:
        if self.max_iterations < 0:
            raise ValueError(f"max_iterations must be >= 0, got {self.max_iterations}")
        if not self.max_corr_dist_m > 0:
            raise ValueError(f"max_corr_dist_m must be > 0, got {self.max_corr_dist_m}")
        if not 0.0 <= self.trim_fraction < 1.0:
            raise ValueError(f"trim_fraction must be in [0, 1), got {self.trim_fraction}")
        if self.min_pairs < 3:
            raise ValueError(f"min_pairs must be >= 3 to fix a rotation, got {self.min_pairs}")
        if self.convergence_m < 0:
            raise ValueError(f"convergence_m must be >= 0, got {self.convergence_m}")
        if not self.point_weight > 0:
            raise ValueError(
                f"point_weight must be > 0 (it fixes what the planes leave free), got {self.point_weight}"
            )
        if not 1.0 <= self.relaxation < 2.0:
            raise ValueError(f"relaxation must be in [1, 2), got {self.relaxation}")


@dataclass(frozen=True)
class ICPResult:
    T: F64 = field(repr=False)  # (4, 4) source -> target transform (includes T_init)
    error_m: float  # RMS distance over the inlier pairs at T, metres (inf if never evaluated)
    errors: tuple[float, ...]  # RMS error at each evaluated transform, the last one at T
    iterations: int  # number of updates applied
    pairs: int  # inlier pairs at T
    converged: bool


def _inliers(dist: F64, idx: IntArray, cfg: ICPConfig) -> IntArray:
    """Indices of source points kept as pairs: matched, within max_corr_dist_m, best (1 - trim) part."""
    ok = np.flatnonzero((idx >= 0) & (dist <= cfg.max_corr_dist_m))
    keep = int(np.ceil((1.0 - cfg.trim_fraction) * ok.size))
    if keep < ok.size:
        part = np.argpartition(dist[ok], keep - 1)[:keep] if keep > 0 else np.zeros(0, np.int64)
        ok = ok[part]
    out: IntArray = ok.astype(np.int64)
    return out


def icp(
    source: F64,
    target: F64,
    find_correspondences: CorrespondenceFn | None = None,
    cfg: ICPConfig | None = None,
    pivot: F64 | None = None,
    T_init: F64 | None = None,
) -> ICPResult:
    """Register `source` to `target` by point-to-point ICP.

    source: (N, 3) float64 points, source frame, metres. target: (K, 3) float64, target frame, metres.
    find_correspondences(transformed_source (N, 3)) -> (dist (N,), idx (N,) into target, -1 = none);
    defaults to a plain k-d tree on `target`. pivot: (3,) joint position in the target frame, i.e.
    where the joint is after T_init; if given every update is a rotation about it (kabsch_about), so
    the result maps T_init^-1 pivot to pivot. T_init: (4, 4) initial source -> target guess.

    Each step evaluates correspondences at the current T and records their RMS, then applies a Kabsch
    update; it has converged once an update moves the paired points by less than convergence_m (RMS),
    and the correspondences are evaluated once more at the final T. With no trimming and
    an unbounded correspondence distance the recorded errors never increase (Besl & McKay). If fewer
    than min_pairs pairs are found at the start, returns T_init (identity by default) with
    converged=False; if that happens later, returns the last transform that had enough pairs.
    """
    cfg = cfg if cfg is not None else ICPConfig()
    src = np.asarray(source, dtype=np.float64)
    tgt = np.asarray(target, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or tgt.ndim != 2 or tgt.shape[1] != 3:
        raise ValueError(f"source and target must be (N, 3), got {src.shape} and {tgt.shape}")
    T = np.eye(4) if T_init is None else np.array(T_init, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_init must be (4, 4), got {T.shape}")
    c = None if pivot is None else np.asarray(pivot, dtype=np.float64)
    if c is not None and c.shape != (3,):
        raise ValueError(f"pivot must be (3,), got {c.shape}")
    find = find_correspondences if find_correspondences is not None else PlainKDTree(tgt).query

    errors: list[float] = []
    pairs = 0
    updates = 0
    converged = False
    T_prev = T
    while True:
        moved = transform_points(T, src)
        dist, idx = find(moved)
        sel = _inliers(np.asarray(dist, dtype=np.float64), np.asarray(idx, dtype=np.int64), cfg)
        if sel.size < cfg.min_pairs:
            if updates > 0:
                # The previous update lost the pairs; fall back to the transform that still had them.
                T = T_prev
                updates -= 1
            converged = False
            break
        p, q = moved[sel], tgt[idx[sel]]
        err = float(np.sqrt(np.mean(np.sum((p - q) ** 2, axis=1))))
        errors.append(err)
        pairs = int(sel.size)
        if converged or updates >= cfg.max_iterations:
            break
        if c is None:
            R, t = kabsch(p, q)
        else:
            R = kabsch_about(p, q, c)
            t = c - R @ c
        T_prev = T
        T = rigid_transform(R, t) @ T
        updates += 1
        # Judge convergence by how far the update moves the paired points, not by the error change:
        # near-symmetric shapes (limbs) slide towards the optimum with tiny per-step error gains.
        step = float(np.sqrt(np.mean(np.sum((p @ R.T + t - p) ** 2, axis=1))))
        converged = step < cfg.convergence_m
        # Loop once more either way so errors/pairs describe the returned T.

    return ICPResult(
        T=T,
        error_m=errors[-1] if errors else float("inf"),
        errors=tuple(errors),
        iterations=updates,
        pairs=pairs,
        converged=converged,
    )


def _skew(v: F64) -> F64:
    """(M, 3, 3) cross-product matrices: _skew(v)[m] @ x == cross(v[m], x)."""
    out = np.zeros((len(v), 9))
    out[:, [5, 6, 1]] = -v
    out[:, [7, 2, 3]] = v
    skew: F64 = out.reshape(-1, 3, 3)
    return skew


def _rodrigues(w: F64) -> F64:
    """(U, 3, 3) rotations by the rotation vectors w (U, 3) (axis times angle, radians)."""
    angle = np.sqrt(np.einsum("ui,ui->u", w, w))
    a = w / np.maximum(angle, 1e-300)[:, None]
    s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    R: F64 = c * np.eye(3) + s * _skew(a) + (1.0 - c) * (a[:, :, None] * a[:, None, :])
    return R


def _axis_angle_matrix(x: float, y: float, z: float, s: float, c: float) -> F64:
    """(3, 3) rotation about the unit axis (x, y, z) with sine s and cosine c of its angle."""
    k = 1.0 - c
    out: F64 = np.array(
        [
            [c + k * x * x, k * x * y - s * z, k * x * z + s * y],
            [k * x * y + s * z, c + k * y * y, k * y * z - s * x],
            [k * x * z - s * y, k * y * z + s * x, c + k * z * z],
        ]
    )
    return out


# align and limit_twist run on single 3-vectors several times per link and frame: in plain floats
# they cost a few microseconds, against tens for np.cross and stacked-array helpers.


def align(a: F64, b: F64) -> F64:
    """The smallest rotation taking unit vector a onto unit vector b (about their common normal)."""
    ax, ay, az = (float(v) for v in a)
    bx, by, bz = (float(v) for v in b)
    c = ax * bx + ay * by + az * bz
    if c < -1.0 + 1e-9:  # opposite: a half-turn about any axis normal to a
        n = np.cross(a, [1.0, 0.0, 0.0] if abs(ax) < 0.9 else [0.0, 1.0, 0.0])
        n /= np.linalg.norm(n)
        half: F64 = 2.0 * np.outer(n, n) - np.eye(3)
        return half
    # R = I + [v]x + [v]x^2 / (1 + c), v = a x b, and [v]x^2 = v v^T - |v|^2 I.
    vx, vy, vz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    f = 1.0 / (1.0 + c)
    vv = vx * vx + vy * vy + vz * vz
    R: F64 = np.array(
        [
            [1.0 + f * (vx * vx - vv), f * vx * vy - vz, f * vx * vz + vy],
            [f * vx * vy + vz, 1.0 + f * (vy * vy - vv), f * vy * vz - vx],
            [f * vx * vz - vy, f * vy * vz + vx, 1.0 + f * (vz * vz - vv)],
        ]
    )
    return R


def limit_twist(R: F64, axis: F64, gain: float) -> F64:
    """Scale the twist of rotation R about the unit `axis` by `gain`, keeping its swing.

    Swing-twist decomposition R = R_swing R_twist (R_twist about `axis`, R_swing about an axis normal
    to it): R_swing is the smallest rotation taking `axis` to R `axis`. A cylinder's points do not
    observe its spin, so an ICP update's twist of a limb is noise; gain 0 drops it, 1 keeps it.
    """
    a = np.asarray(axis, dtype=np.float64)
    a = a / float(np.sqrt(a @ a))
    Ra = R @ a
    if Ra @ a < -1.0 + 1e-9:
        return R  # a half-turn swing: the twist is undefined, leave R alone
    swing = align(a, Ra)
    if gain == 0.0:
        return swing
    twist = swing.T @ R  # a rotation about a
    # Its angle: sin from the skew part projected on a, cos from the trace.
    w = np.array([twist[2, 1] - twist[1, 2], twist[0, 2] - twist[2, 0], twist[1, 0] - twist[0, 1]])
    angle = gain * np.arctan2(0.5 * float(w @ a), 0.5 * (float(np.trace(twist)) - 1.0))
    x, y, z = (float(v) for v in a)
    out: F64 = swing @ _axis_angle_matrix(x, y, z, float(np.sin(angle)), float(np.cos(angle)))
    return out


GroupCorrespondenceFn = Callable[[F64, IntArray | None], tuple[F64, IntArray]]


@dataclass(frozen=True)
class MultiICPResult:
    T: F64 = field(repr=False)  # (K, 4, 4) per-group update (source -> target)
    error_m: F64  # (K,) RMS distance over each group's inlier pairs at T (inf if never evaluated)
    iterations: IntArray  # (K,) updates applied per group
    pairs: IntArray  # (K,) inlier pairs at T
    converged: npt.NDArray[np.bool_]  # (K,)


def _group_inliers(dist: F64, idx: IntArray, group: IntArray, k: int, cfg: ICPConfig) -> IntArray:
    """Per group: matched pairs within max_corr_dist_m, the best (1 - trim) part of each group.

    `group` must be sorted (each group one contiguous run, as multi_icp keeps it). Returns ascending
    indices. A group keeps its pairs up to its ceil((1 - trim) n)-th smallest distance: one partial
    sort per group instead of one full sort of all pairs (ties at that distance are all kept).
    """
    ok = np.flatnonzero((idx >= 0) & (dist <= cfg.max_corr_dist_m))
    if cfg.trim_fraction == 0 or ok.size == 0:
        return ok.astype(np.int64)
    g = group[ok]
    d = dist[ok]
    counts = np.bincount(g, minlength=k)
    keep = np.ceil((1.0 - cfg.trim_fraction) * counts).astype(np.int64)
    ends = np.cumsum(counts)
    limit = np.full(k, np.inf)
    for u in np.flatnonzero(keep < counts):
        run = d[ends[u] - counts[u] : ends[u]]
        limit[u] = np.partition(run, keep[u] - 1)[keep[u] - 1]
    out: IntArray = ok[d <= limit[g]]
    return out


def _rotations(H: F64) -> F64:
    """(K, 3, 3) proper rotations maximising trace(R H_k) for a stack of cross-covariances."""
    U, _, Vt = np.linalg.svd(H)
    V = np.swapaxes(Vt, 1, 2)
    Ut = np.swapaxes(U, 1, 2)
    d = np.sign(np.linalg.det(V @ Ut))
    d[d == 0] = 1.0
    V[:, :, 2] *= d[:, None]
    R: F64 = V @ Ut
    return R


_NEXT, _PREV = [1, 2, 0], [2, 0, 1]


@functools.lru_cache(maxsize=8)
def _normal_map(point_weight: float) -> tuple[F64, F64, F64]:
    """The linear maps from a group's Z^T Z (14 x 14, flattened; Z as in _plane_steps) to its normal
    equations (A (6 x 6) and b (6), flattened together): (free map, articulated map, articulated
    constant). An articulated group's v is pinned to 0 (its rows and columns of A are the identity)."""
    w = point_weight

    def at(i: int, j: int) -> int:
        return 14 * i + j

    M = np.zeros((196, 42))
    for i in range(6):  # the plane term: sum u u^T and sum u (r . n)
        for j in range(6):
            M[at(i, j), 6 * i + j] = 1.0
        M[at(i, 12), 36 + i] = 1.0
    for i in range(3):  # the point term, A: [[|d|^2 I - d d^T, [d]x], [-[d]x, I]] summed
        for j in range(3):
            M[at(6 + i, 6 + j), 6 * i + j] -= w
        for k in range(3):
            M[at(6 + k, 6 + k), 6 * i + i] += w
        M[at(13, 13), 6 * (3 + i) + 3 + i] += w
    for (i, j), (k, sign) in {(0, 1): (2, -1), (0, 2): (1, 1), (1, 0): (2, 1), (1, 2): (0, -1),
                              (2, 0): (1, -1), (2, 1): (0, 1)}.items():  # fmt: skip
        # [sum d]x at (i, j) is sign * sum d_k; A's upper right block is [sum d]x, lower left minus it.
        M[at(6 + k, 13), 6 * i + 3 + j] += w * sign
        M[at(6 + k, 13), 6 * (3 + i) + j] -= w * sign
    # b, point term: (sum d x r, sum r); (d x r)_i = d_{i+1} r_{i+2} - d_{i+2} r_{i+1}.
    for i in range(3):
        M[at(6 + _NEXT[i], 9 + _PREV[i]), 36 + i] += w
        M[at(6 + _PREV[i], 9 + _NEXT[i]), 36 + i] -= w
        M[at(9 + i, 13), 39 + i] += w
    joint = M.copy()
    const = np.zeros(42)
    for i in range(6):
        for j in range(6):
            if i >= 3 or j >= 3:
                joint[:, 6 * i + j] = 0.0
        if i >= 3:
            joint[:, 36 + i] = 0.0
            const[6 * i + i] = 1.0
    return M, joint, const


def _plane_steps(
    p: F64,
    q: F64,
    n: F64,
    counts: IntArray,
    centre: F64,
    articulated: npt.NDArray[np.bool_],
    point_weight: float,
    gain: F64 | None = None,
) -> tuple[F64, F64, F64]:
    """One Gauss-Newton step per group on sum ((p' - q) . n)^2 + point_weight |p' - q|^2.

    p, q, n: (M, 3) paired source points, their targets and the targets' unit normals, sorted by
    group: the first counts[0] pairs feed group 0, the next counts[1] group 1, and so on (U groups);
    centre (U, 3) the point each group turns about (its joint when articulated, else its pairs'
    centroid). p' = R (p - c) + c + v with R = exp(w): articulated groups solve for w (3) alone, the
    others for w and v (6). The plane term lets a surface slide onto its target, which
    point-to-point steps resist; the point term pins what the planes leave free (a cylinder's spin
    and its slide along its axis). `gain` (U,) scales each group's step (default 1). Returns
    R (U, 3, 3), t (U, 3): the update p -> R p + t, and step (U,): how far it moves each group's
    pairs (RMS, metres).
    """
    m = len(p)
    # Plane rows u . x + r . n with u = (d x n, n), d = p - c, r = p - q; point rows (-[d]x, I) x + r.
    # Their normal equations are linear in the entries of Z^T Z over a group's pairs,
    # Z = (u, d, r, r . n, 1): one small product per group, then one fixed linear map (_normal_map).
    # Z is built transposed, (14, M): every row below is one contiguous vector operation.
    z = np.empty((14, m))
    z[3:6] = n.T
    nt, dt, rt = z[3:6], z[6:9], z[9:12]
    np.subtract(p.T, np.repeat(centre, counts, axis=0).T, out=dt)
    np.subtract(p.T, q.T, out=rt)
    for i in range(3):  # (d x n)_i = d_{i+1} n_{i+2} - d_{i+2} n_{i+1}
        np.multiply(dt[_NEXT[i]], nt[_PREV[i]], out=z[i])
        z[i] -= dt[_PREV[i]] * nt[_NEXT[i]]
    np.multiply(rt[0], nt[0], out=z[12])
    z[12] += rt[1] * nt[1]
    z[12] += rt[2] * nt[2]
    z[13] = 1.0
    bounds = np.concatenate([[0], np.cumsum(counts)])
    G = np.stack([z[:, a:b] @ z[:, a:b].T for a, b in itertools.pairwise(bounds)])  # (U, 14, 14)
    free_map, joint_map, joint_const = _normal_map(point_weight)
    flat = G.reshape(len(G), -1)
    Ab = np.where(articulated[:, None], flat @ joint_map + joint_const, flat @ free_map)
    A, b = Ab[:, :36].reshape(-1, 6, 6), Ab[:, 36:]
    dd, sd, cnt = G[:, 6:9, 6:9], G[:, 6:9, 13], G[:, 13, 13]
    x = np.asarray(-np.linalg.solve(A, b[:, :, None])[:, :, 0], dtype=np.float64)
    if gain is not None:
        x *= gain[:, None]
    R = _rodrigues(x[:, :3])
    v = x[:, 3:]
    t = centre + v - np.einsum("uij,uj->ui", R, centre)
    # How far the update moves the pairs (RMS), from the moments: p' - p = (R - I) d + v.
    M = R - np.eye(3)
    moved2 = (
        np.einsum("uji,ujk,uki->u", M, M, dd)
        + 2.0 * np.einsum("ui,uij,uj->u", v, M, sd)
        + cnt * np.einsum("ui,ui->u", v, v)
    )
    step = np.sqrt(np.maximum(moved2, 0.0) / cnt)
    return R, t, step


def _point_steps(
    p: F64, q: F64, counts: IntArray, starts: IntArray, cp: F64, cq: F64
) -> tuple[F64, F64, F64]:
    """One Kabsch step per group of pairs p -> q (sorted by group: counts (U,) pairs each, the first
    at starts (U,)) about the centres cp, cq (U, 3). Returns R (U, 3, 3), t (U, 3) and step (U,):
    how far the update moves each group's pairs (RMS, metres)."""
    slot = np.repeat(np.arange(counts.size), counts)
    pc, qc = p - cp[slot], q - cq[slot]
    H = np.add.reduceat((pc[:, :, None] * qc[:, None, :]).reshape(-1, 9), starts, axis=0)
    R = _rotations(H.reshape(-1, 3, 3))
    t = cq - np.einsum("uij,uj->ui", R, cp)
    # Convergence: how far the update moves each group's paired points (RMS).
    shift = np.einsum("mij,mj->mi", R[slot], p) + t[slot] - p
    moved2 = np.einsum("mi,mi->m", shift, shift)
    step = np.sqrt(np.bincount(slot, weights=moved2, minlength=counts.size) / counts)
    return R, t, step


def _group_steps(
    p: F64,
    q: F64,
    n: F64 | None,
    counts: IntArray,
    pivots: F64,
    articulated: npt.NDArray[np.bool_],
    gain: F64,
    cfg: ICPConfig,
) -> tuple[F64, F64, F64]:
    """One update per group of pairs p -> q (sorted by group, counts (U,) pairs each): Gauss-Newton
    plane steps scaled by gain (U,) when the targets' normals n are given, else Kabsch steps. A group
    with articulated[u] turns about pivots[u], the others about their pairs' centroid. Returns R, t
    and the unrelaxed step (U,), as `_plane_steps`."""
    starts = np.cumsum(counts) - counts
    cp = np.add.reduceat(p, starts, axis=0) / counts[:, None]
    a = articulated
    cp[a] = pivots[a]
    if n is not None:
        R, t, step = _plane_steps(p, q, n, counts, cp, a, cfg.point_weight, gain)
        step /= gain  # the convergence test reads the Gauss-Newton step
        return R, t, step
    cq = np.add.reduceat(q, starts, axis=0) / counts[:, None]
    cq[a] = pivots[a]
    return _point_steps(p, q, counts, starts, cp, cq)


def _pair_errors(p: F64, q: F64, group: IntArray, counts: IntArray) -> F64:
    """(K,) RMS distance of the pairs p -> q (M, 3) of each group (`group` (M,), counts (K,))."""
    pq = p - q
    d2 = np.einsum("mi,mi->m", pq, pq)
    out: F64 = np.sqrt(np.bincount(group, weights=d2, minlength=len(counts)) / np.maximum(counts, 1))
    return out


def _rows_of(running: npt.NDArray[np.bool_], group: IntArray, src: F64) -> tuple[IntArray, IntArray, F64]:
    """The source rows of the running groups, in order: (rows, their groups, their points)."""
    rows = np.flatnonzero(running[group])
    return rows, group[rows], src[rows]


class _GroupPoses:
    """The transforms accumulated by K groups so far, and each one's before its last update."""

    def __init__(self, k: int) -> None:
        self.R = np.tile(np.eye(3), (k, 1, 1))
        self.t = np.zeros((k, 3))
        self.R_prev, self.t_prev = self.R.copy(), self.t.copy()

    def move(self, group: IntArray, points: F64) -> F64:
        """(M, 3) the points moved by their groups' transforms."""
        out: F64 = np.einsum("nij,nj->ni", self.R[group], points) + self.t[group]
        return out

    def undo(self, which: npt.NDArray[np.bool_]) -> None:
        """Groups `which` go back to their transforms before their last update."""
        self.R[which], self.t[which] = self.R_prev[which], self.t_prev[which]

    def compose(self, ui: IntArray, R: F64, t: F64) -> None:
        """Groups ui take the update p -> R p + t on top of their transforms."""
        self.R_prev[ui], self.t_prev[ui] = self.R[ui], self.t[ui]
        self.R[ui] = R @ self.R[ui]
        self.t[ui] = np.einsum("uij,uj->ui", R, self.t[ui]) + t

    def matrices(self) -> F64:
        """(K, 4, 4) the accumulated transforms."""
        T = np.tile(np.eye(4), (len(self.R), 1, 1))
        T[:, :3, :3] = self.R
        T[:, :3, 3] = self.t
        return T


def _sorted_by_group(
    src: F64, group: IntArray, find_correspondences: GroupCorrespondenceFn
) -> tuple[F64, IntArray, Callable[[F64, IntArray | None], tuple[F64, IntArray]]]:
    """The source sorted by group (a stable sort, so each group keeps its order: every group's pairs
    are then one contiguous run), its groups, and a correspondence call that still sees the
    caller's row numbers."""
    perm: IntArray | None = None
    if np.any(group[1:] < group[:-1]):
        perm = np.argsort(group, kind="stable")
        src, group = src[perm], group[perm]

    def find(moved: F64, rows: IntArray | None) -> tuple[F64, IntArray]:
        if perm is not None:
            rows = perm if rows is None else perm[rows]
        d, i = find_correspondences(moved, rows)
        return np.asarray(d, np.float64), np.asarray(i, np.int64)

    return src, group, find


# The numpy reference of the compiled level fit, kept as one loop to read beside it (83 lines).
def multi_icp(
    source: F64,
    group: IntArray,
    target: F64,
    find_correspondences: GroupCorrespondenceFn,
    cfg: ICPConfig,
    pivots: F64,
    articulated: npt.NDArray[np.bool_],
    target_normals: F64 | None = None,
    give_up: Callable[[IntArray, IntArray, F64], npt.NDArray[np.bool_]] | None = None,
) -> MultiICPResult:
    """Independent ICP problems solved side by side: one correspondence call per iteration for all.

    source: (N, 3) float64 points, target frame, metres; group: (N,) int64 in [0, K), which problem
    each point belongs to. find_correspondences(moved (M, 3), rows) -> (dist (M,), idx (M,)) for the
    source rows still iterating: `rows` (M,) indices into source, or None for all of them, in order.
    pivots: (K, 3) joint positions; a group with articulated[k] rotates about pivots[k]
    (kabsch_about), the others are free rigid bodies (kabsch). target_normals: (T, 3) unit normals
    of the target points; with cfg.point_to_plane the updates are Gauss-Newton steps on the
    point-to-plane error blended with the point-to-point one (_plane_steps) instead of Kabsch steps.
    give_up(updates (K,), pairs (K,), error_m (K,)) -> (K,) bool: groups to stop now, as they are
    (a rival start that is clearly losing); called after every evaluation.

    Each group follows exactly the steps of `icp` (same inliers, trimming, convergence test and
    fall-back when it loses its pairs); a group stops once it converges, runs out of iterations or
    gives up, and only the groups still running are queried. The updates are batched over groups.
    """
    k = len(pivots)
    piv = np.asarray(pivots, dtype=np.float64)
    art = np.asarray(articulated, dtype=bool)
    nrm = None if target_normals is None or not cfg.point_to_plane else np.asarray(target_normals, np.float64)
    src, g_all, find = _sorted_by_group(
        np.asarray(source, dtype=np.float64), np.asarray(group, dtype=np.int64), find_correspondences
    )
    poses = _GroupPoses(k)
    updates = np.zeros(k, np.int64)
    pairs = np.zeros(k, np.int64)
    err = np.full(k, np.inf)
    converged = np.zeros(k, bool)
    gain = np.full(k, cfg.relaxation)
    running = np.bincount(g_all, minlength=k) > 0
    rows: IntArray | None = None  # the source rows of the running groups (None: all)
    g, src_r = g_all, src
    if not running.all():
        rows, g, src_r = _rows_of(running, g_all, src)
    n_running = int(running.sum())
    while n_running:
        moved = poses.move(g, src_r)
        dist, idx = find(moved, rows)
        sel = _group_inliers(dist, idx, g, k, cfg)  # ascending, so grouped like the source
        gs = g[sel]
        n_g = np.bincount(gs, minlength=k)
        lost = running & (n_g < cfg.min_pairs)
        if lost.any():
            # A group that lost its pairs falls back to the transform that still had them.
            back = lost & (updates > 0)
            poses.undo(back)
            updates[back] -= 1
            converged[lost] = False
            running &= ~lost
        p, q = moved[sel], target[idx[sel]]
        e = _pair_errors(p, q, gs, n_g)
        gain[running & (e > err)] = 1.0  # an over-relaxed step made it worse: plain steps from now
        err[running] = e[running]
        pairs[running] = n_g[running]
        running &= ~(converged | (updates >= cfg.max_iterations))
        if give_up is not None:
            running &= ~give_up(updates, pairs, err)
        if not running.any():
            break
        ui = np.flatnonzero(running)  # the groups updated now, each with >= min_pairs pairs
        upd = running[gs]  # their pairs, still in group order
        if not upd.all():
            p, q, sel = p[upd], q[upd], sel[upd]
        n_u = None if nrm is None else nrm[idx[sel]]
        R, t, step = _group_steps(p, q, n_u, n_g[ui], piv[ui], art[ui], gain[ui], cfg)
        poses.compose(ui, R, t)
        updates[ui] += 1
        converged[ui] = step < cfg.convergence_m
        if ui.size != n_running:  # a group stopped: query only the rows still running
            n_running = ui.size
            rows, g, src_r = _rows_of(running, g_all, src)
    return MultiICPResult(poses.matrices(), error_m=err, iterations=updates, pairs=pairs, converged=converged)
