"""One tree depth's ICP iterations, compiled: `icp.multi_icp` with an `nckdtree.NeighbourCache`.

ARTICP fits the links of one tree depth side by side (`articp.Tracker._fit_links`). In numpy every
iteration is a few dozen calls on a few hundred to a few thousand points, so per-call overhead is
most of its time. `fit_level` runs the whole loop of one depth in one compiled call, with the same
rules, step for step:

- correspondences: each model point's k nearest points of Q within the matching distance plus a
  margin (`voxelgrid.knn_into`), of which the nearest one in an allowed (n, c) cell and not yet
  claimed is its match; a cache answers later iterations from those candidates wherever that is
  provably the search's answer, and re-binds a point that moved too far (`NeighbourCache`);
- inliers: within the matching distance, the best (1 - trim) share of each group;
- updates: Gauss-Newton steps on the point-to-plane error plus a point-to-point term
  (`icp._plane_steps`), over-relaxed, or Kabsch steps; about the joint when articulated;
- stopping: convergence, iteration caps, lost pairs (fall back one step) and the give-up rule
  of rival starts (`articp._give_up`).

`tests/test_levelicp.py` checks it against `multi_icp` + `NeighbourCache` to 1e-9.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from skelcomp_core.jit import kernel, readonly
from skelcomp_core.track.icp import ICPConfig, MultiICPResult
from skelcomp_core.track.nckdtree import ClusterConfig, colour_count, normal_bounds, normal_cell
from skelcomp_core.track.voxelgrid import VoxelGrid, build_grid, knn_into

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
B = npt.NDArray[np.bool_]

#: A group gets a coarse first pass only with at least this many points per coarse share.
COARSE_MIN_ROWS = 40


@dataclass(frozen=True)
class Targets:
    """One frame's Q as the compiled correspondence search needs it."""

    grid: VoxelGrid
    normals: F64  # (N, 3) unit normals, or (0, 3) for point-to-point steps
    cells: I64  # (N,) flat (n, c) cell ids, or zeros when cells are not used
    compat: B  # (C, C) may a point of cell a match one of cell b; (1, 1) True when not used
    use_cells: bool


def make_targets(points: F64, normals: F64 | None, cells: I64 | None, compat: B | None) -> Targets:
    """Q's grid and attributes. Without `cells`, every target is allowed (the plain k-d tree)."""
    grid = build_grid(points)
    n = np.zeros((0, 3)) if normals is None else np.ascontiguousarray(normals, dtype=np.float64)
    if cells is None or compat is None:
        return Targets(grid, n, np.zeros(len(points), np.int64), readonly(np.ones((1, 1), bool)), False)
    return Targets(
        grid, n, np.ascontiguousarray(cells, np.int64), readonly(np.ascontiguousarray(compat)), True
    )


@dataclass(frozen=True)
class Rivals:
    """The give-up rule of extra starts (`articp._give_up`): off when `enabled` is False."""

    enabled: bool
    rival: I64  # (K,) group of the same link's first start, -1 for a first start
    cap: I64  # (K,) updates at most
    patience: int
    gain: float


def fit_level(
    source: F64,
    group: I64,
    source_cells: I64,
    targets: Targets,
    available: B,
    cfg: ICPConfig,
    pivots: F64,
    articulated: B,
    rivals: Rivals | None,
    candidates: int,
    margin_m: float,
    refresh_m: float,
    coarse: int = 1,
    coarse_convergence_m: float = 2e-3,
) -> tuple[MultiICPResult, int]:
    """`multi_icp(source, group, ..., find=NeighbourCache(...).query)` in one compiled call.

    source: (N, 3) float64 model points at their start poses, world frame, sorted by group (each
    group one contiguous run); group (N,) int64 in [0, K); source_cells (N,) flat (n, c) cell ids of
    the model points (ignored unless targets.use_cells); available (T,) bool: the targets that may be
    matched. pivots (K, 3), articulated (K,): as multi_icp. With `coarse` > 1, groups of at least
    COARSE_MIN_ROWS * coarse points are first fitted on every coarse-th of them until an update moves
    less than coarse_convergence_m, then on all (not multi_icp's steps any more; 1 is exactly them).
    Returns the result and how many cache rows were bound again.
    """
    src = np.ascontiguousarray(source, dtype=np.float64)
    g = np.ascontiguousarray(group, dtype=np.int64)
    k = len(pivots)
    if src.ndim != 2 or src.shape[1] != 3 or g.shape != (len(src),):
        raise ValueError(f"source must be (N, 3) with a (N,) group, got {src.shape} and {g.shape}")
    if len(g) and (np.any(g[1:] < g[:-1]) or g[0] < 0 or g[-1] >= k):
        raise ValueError("group must be sorted and within [0, K)")
    if available.shape != (len(targets.grid),):
        raise ValueError(f"available must be ({len(targets.grid)},), got {available.shape}")
    starts = np.searchsorted(g, np.arange(k + 1)).astype(np.int64)
    plane = cfg.point_to_plane and len(targets.normals) == len(targets.grid)
    rv = (
        rivals
        if rivals is not None
        else Rivals(False, np.full(k, -1, np.int64), np.zeros(k, np.int64), 1, 1.0)
    )
    gr = targets.grid
    T, err, updates, pairs, converged, rebinds = _fit_level(
        src, starts, np.ascontiguousarray(source_cells, np.int64),
        gr.points, gr.sorted_points, gr.order, gr.start, gr.origin, gr.dims, gr.voxel_m,
        targets.normals if plane else np.zeros((0, 3)), targets.cells, targets.compat, targets.use_cells,
        np.ascontiguousarray(available, bool),
        np.ascontiguousarray(pivots, np.float64), np.ascontiguousarray(articulated, bool),
        rv.enabled, np.ascontiguousarray(rv.rival, np.int64), np.ascontiguousarray(rv.cap, np.int64),
        rv.patience, rv.gain,
        cfg.max_iterations, cfg.max_corr_dist_m, cfg.trim_fraction, cfg.min_pairs, cfg.convergence_m,
        plane, cfg.point_weight, cfg.relaxation,
        candidates, margin_m, refresh_m, coarse, coarse_convergence_m,
    )  # fmt: skip
    return MultiICPResult(T=T, error_m=err, iterations=updates, pairs=pairs, converged=converged), int(
        rebinds
    )


def place(
    points_link: F64,
    normals_link: F64,
    colour_cells: I64,
    rows: I64,
    group: I64,
    T_world_start: F64,
    clusters: ClusterConfig | None,
) -> tuple[F64, I64]:
    """Model points `rows` at the start pose of their problem (`group` into T_world_start (K, 4, 4))
    in the world frame (N, 3), and their flat (n, c) cell ids (N,) from their normals turned the same
    way and their colour cells (`nckdtree.colour_cells`); zeros without `clusters`."""
    T = np.ascontiguousarray(T_world_start, dtype=np.float64)
    if clusters is None:
        return _place(points_link, normals_link, colour_cells, rows, group, T, False, 0, 0, 0, np.zeros(0))
    return _place(
        points_link, normals_link, colour_cells, rows, group, T, True, clusters.normal_lat_bins,
        clusters.normal_lon_bins, colour_count(clusters), normal_bounds(clusters),
    )  # fmt: skip


@kernel
def _place(
    pts: F64, nrm: F64, colour: I64, rows: I64, grp: I64, T: F64, cells: bool, n_lat: int, n_lon: int,
    n_col: int, bounds: F64,
) -> tuple[F64, I64]:  # fmt: skip
    n = rows.shape[0]
    src = np.empty((n, 3))
    out = np.zeros(n, np.int64)
    for r in range(n):
        R = T[grp[r]]
        m = rows[r]
        x, y, z = pts[m, 0], pts[m, 1], pts[m, 2]
        for j in range(3):
            src[r, j] = R[j, 0] * x + R[j, 1] * y + R[j, 2] * z + R[j, 3]
        if cells:
            a, b, c = nrm[m, 0], nrm[m, 1], nrm[m, 2]
            nx = R[0, 0] * a + R[0, 1] * b + R[0, 2] * c
            ny = R[1, 0] * a + R[1, 1] * b + R[1, 2] * c
            nz = R[2, 0] * a + R[2, 1] * b + R[2, 2] * c
            out[r] = normal_cell(nx, ny, nz, n_lat, n_lon, bounds) * n_col + colour[m]
    return src, out


@kernel
def _bind(
    row: int, x: float, y: float, z: float, qcell: int,
    tpts: F64, sorted_points: F64, order: I64, start: I64, origin: F64, dims: I64, h: float,
    tcell: I64, compat: B, use_cells: bool, avail: B, kc: int, bound: float,
    anchor: F64, cand: I64, n_ok: I64, rel: F64, reach: F64, d2buf: F64, ibuf: I64,
) -> tuple[float, int]:  # fmt: skip
    """Bind cache row `row` at (x, y, z): of its kc nearest targets within `bound`, the ones that may
    be matched, nearest first (n_ok[row] of them), their offsets from (x, y, z), and the reach within
    which every target is among the kc. Returns its answer there (distance, target or -1): the
    nearest of them. (Only allowed candidates can answer, so only they are kept: a lookup scans
    fewer, in the same order, and finds the same one.)"""
    found = knn_into(x, y, z, sorted_points, order, start, origin, dims, h, kc, bound, d2buf, ibuf)
    c = 0
    for j in range(kc):
        i = ibuf[j]
        if i >= 0 and avail[i] and (not use_cells or compat[qcell, tcell[i]]):
            rx, ry, rz = tpts[i, 0] - x, tpts[i, 1] - y, tpts[i, 2] - z
            cand[row, c] = i
            rel[row, c, 0], rel[row, c, 1], rel[row, c, 2] = rx, ry, rz
            rel[row, c, 3] = rx * rx + ry * ry + rz * rz
            c += 1
    n_ok[row] = c
    reach[row] = math.sqrt(d2buf[kc - 1]) if found == kc else bound
    anchor[row, 0], anchor[row, 1], anchor[row, 2] = x, y, z
    if c == 0:
        return np.inf, -1
    return math.sqrt(rel[row, 0, 3]), cand[row, 0]


@kernel
def _select(a: F64, n: int, kth: int) -> float:
    """The kth smallest (0-based) of a[:n], as np.partition finds it; a[:n] is reordered."""
    lo, hi = 0, n - 1
    while lo < hi:
        # Median of three as the pivot, then Hoare partition.
        mid = (lo + hi) // 2
        x, y, z = a[lo], a[mid], a[hi]
        pivot = max(min(x, y), min(max(x, y), z))
        i, j = lo, hi
        while i <= j:
            while a[i] < pivot:
                i += 1
            while a[j] > pivot:
                j -= 1
            if i <= j:
                a[i], a[j] = a[j], a[i]
                i += 1
                j -= 1
        if kth <= j:
            hi = j
        elif kth >= i:
            lo = i
        else:
            break
    out: float = a[kth]
    return out


@kernel
def _solve(A: F64, b: F64, n: int, x: F64) -> None:
    """x[:n] = A[:n, :n]^-1 b[:n] by Gaussian elimination with partial pivoting (A, b overwritten)."""
    for c in range(n):
        p = c
        for r in range(c + 1, n):
            if abs(A[r, c]) > abs(A[p, c]):
                p = r
        if p != c:
            for j in range(n):
                A[c, j], A[p, j] = A[p, j], A[c, j]
            b[c], b[p] = b[p], b[c]
        for r in range(c + 1, n):
            f = A[r, c] / A[c, c]
            for j in range(c, n):
                A[r, j] -= f * A[c, j]
            b[r] -= f * b[c]
    for c in range(n - 1, -1, -1):
        s = b[c]
        for j in range(c + 1, n):
            s -= A[c, j] * x[j]
        x[c] = s / A[c, c]


# Kept whole: one pass over a group's pairs into scalar moment sums, then its 6x6 solve.
@kernel
def _plane_step(
    moved: F64, tpts: F64, tnrm: F64, idx: I64, sel: B, a: int, b: int, cnt: int,
    cx: float, cy: float, cz: float, articulated: bool, w: float, gain: float, R: F64, t: F64,
) -> float:  # fmt: skip
    """One Gauss-Newton step on the plane + point error of the selected pairs of rows a..b about
    (cx, cy, cz) (`icp._plane_steps`); writes R (3, 3) and t (3,), returns the step's RMS move."""
    A = np.zeros((6, 6))
    rhs = np.zeros(6)
    sdd = np.zeros((3, 3))
    sd = np.zeros(3)
    sdr = np.zeros(3)
    sr = np.zeros(3)
    u = np.empty(6)
    for r in range(a, b):
        if not sel[r]:
            continue
        i = idx[r]
        dx, dy, dz = moved[r, 0] - cx, moved[r, 1] - cy, moved[r, 2] - cz
        rx, ry, rz = moved[r, 0] - tpts[i, 0], moved[r, 1] - tpts[i, 1], moved[r, 2] - tpts[i, 2]
        nx, ny, nz = tnrm[i, 0], tnrm[i, 1], tnrm[i, 2]
        u[0], u[1], u[2] = dy * nz - dz * ny, dz * nx - dx * nz, dx * ny - dy * nx
        u[3], u[4], u[5] = nx, ny, nz
        rn = rx * nx + ry * ny + rz * nz
        for p in range(6):
            rhs[p] += u[p] * rn
            for q in range(p, 6):
                A[p, q] += u[p] * u[q]
        sdd[0, 0] += dx * dx
        sdd[0, 1] += dx * dy
        sdd[0, 2] += dx * dz
        sdd[1, 1] += dy * dy
        sdd[1, 2] += dy * dz
        sdd[2, 2] += dz * dz
        sd[0] += dx
        sd[1] += dy
        sd[2] += dz
        sdr[0] += dy * rz - dz * ry
        sdr[1] += dz * rx - dx * rz
        sdr[2] += dx * ry - dy * rx
        sr[0] += rx
        sr[1] += ry
        sr[2] += rz
    sdd[1, 0], sdd[2, 0], sdd[2, 1] = sdd[0, 1], sdd[0, 2], sdd[1, 2]
    for p in range(6):
        for q in range(p):
            A[p, q] = A[q, p]
    # The point term: [[|d|^2 I - d d^T, [sum d]x], [-[sum d]x, n I]] and (sum d x r, sum r).
    tr = sdd[0, 0] + sdd[1, 1] + sdd[2, 2]
    for p in range(3):
        for q in range(3):
            A[p, q] += w * ((tr if p == q else 0.0) - sdd[p, q])
        A[3 + p, 3 + p] += w * cnt
        rhs[p] += w * sdr[p]
        rhs[3 + p] += w * sr[p]
    A[0, 4] -= w * sd[2]
    A[0, 5] += w * sd[1]
    A[1, 3] += w * sd[2]
    A[1, 5] -= w * sd[0]
    A[2, 3] -= w * sd[1]
    A[2, 4] += w * sd[0]
    A[4, 0] -= w * sd[2]
    A[5, 0] += w * sd[1]
    A[3, 1] += w * sd[2]
    A[5, 1] -= w * sd[0]
    A[3, 2] -= w * sd[1]
    A[4, 2] += w * sd[0]
    x = np.zeros(6)
    _solve(A, rhs, 3 if articulated else 6, x)
    for p in range(6):
        x[p] = -x[p] * gain
    _rodrigues(x[0], x[1], x[2], R)
    vx, vy, vz = x[3], x[4], x[5]
    t[0] = cx + vx - (R[0, 0] * cx + R[0, 1] * cy + R[0, 2] * cz)
    t[1] = cy + vy - (R[1, 0] * cx + R[1, 1] * cy + R[1, 2] * cz)
    t[2] = cz + vz - (R[2, 0] * cx + R[2, 1] * cy + R[2, 2] * cz)
    # How far it moves the pairs (RMS), from the moments: p' - p = (R - I) d + v.
    M = R - np.eye(3)
    moved2 = 0.0
    for i in range(3):
        for j in range(3):
            mm = M[0, i] * M[0, j] + M[1, i] * M[1, j] + M[2, i] * M[2, j]
            moved2 += mm * sdd[j, i]
    v = np.array([vx, vy, vz])
    for i in range(3):
        for j in range(3):
            moved2 += 2.0 * v[i] * M[i, j] * sd[j]
    moved2 += cnt * (vx * vx + vy * vy + vz * vz)
    return math.sqrt(max(moved2, 0.0) / cnt) / gain


@kernel
def _rodrigues(wx: float, wy: float, wz: float, R: F64) -> None:
    """R = exp([w]x), the rotation by the rotation vector w (radians), as `icp._rodrigues`."""
    angle = math.sqrt(wx * wx + wy * wy + wz * wz)
    s = max(angle, 1e-300)
    ax, ay, az = wx / s, wy / s, wz / s
    sn, c = math.sin(angle), math.cos(angle)
    k = 1.0 - c
    R[0, 0], R[0, 1], R[0, 2] = c + k * ax * ax, k * ax * ay - sn * az, k * ax * az + sn * ay
    R[1, 0], R[1, 1], R[1, 2] = k * ax * ay + sn * az, c + k * ay * ay, k * ay * az - sn * ax
    R[2, 0], R[2, 1], R[2, 2] = k * ax * az - sn * ay, k * ay * az + sn * ax, c + k * az * az


@kernel
def _kabsch_step(
    moved: F64, tpts: F64, idx: I64, sel: B, a: int, b: int, cnt: int,
    cp: F64, articulated: bool, pivot: F64, R: F64, t: F64,
) -> float:  # fmt: skip
    """One Kabsch update of the selected pairs of rows a..b (about the pivot when articulated);
    writes R and t, returns the RMS move of the pairs."""
    cq = np.zeros(3)
    if articulated:
        cq[:] = pivot
        cp[:] = pivot
    else:
        for r in range(a, b):
            if sel[r]:
                i = idx[r]
                for j in range(3):
                    cq[j] += tpts[i, j]
        cq /= cnt
    H = np.zeros((3, 3))
    for r in range(a, b):
        if sel[r]:
            i = idx[r]
            for p in range(3):
                for q in range(3):
                    H[p, q] += (moved[r, p] - cp[p]) * (tpts[i, q] - cq[q])
    U, _, Vt = np.linalg.svd(H)
    V = Vt.T.copy()
    d = np.sign(np.linalg.det(V @ U.T))
    if d == 0:
        d = 1.0
    V[:, 2] *= d
    R[:, :] = V @ U.T
    for j in range(3):
        t[j] = cq[j] - (R[j, 0] * cp[0] + R[j, 1] * cp[1] + R[j, 2] * cp[2])
    s = 0.0
    for r in range(a, b):
        if sel[r]:
            for j in range(3):
                e = R[j, 0] * moved[r, 0] + R[j, 1] * moved[r, 1] + R[j, 2] * moved[r, 2] + t[j] - moved[r, j]
                s += e * e
    return math.sqrt(s / cnt)


# Kept whole: a level's whole ICP is one compiled loop with its state in locals, on purpose.
@kernel
def _fit_level(
    src: F64, starts: I64, qcell: I64,
    tpts: F64, sorted_points: F64, order: I64, start: I64, origin: F64, dims: I64, h: float,
    tnrm: F64, tcell: I64, compat: B, use_cells: bool, avail: B,
    pivots: F64, art: B,
    give_up: bool, rival: I64, cap: I64, patience: int, hgain: float,
    max_iter: int, max_d: float, trim: float, min_pairs: int, conv: float,
    plane: bool, point_w: float, relax: float,
    kc: int, margin: float, refresh: float, coarse: int, coarse_conv: float,
) -> tuple[F64, F64, I64, I64, B, int]:  # fmt: skip
    n = src.shape[0]
    k = starts.shape[0] - 1
    bound = max_d + margin
    anchor = np.empty((n, 3))
    cand = np.empty((n, kc), np.int64)
    n_ok = np.zeros(n, np.int64)
    rel = np.empty((n, kc, 4))  # offsets from the anchor and their squared length
    reach = np.empty(n)
    d2buf = np.empty(kc)
    ibuf = np.empty(kc, np.int64)
    moved = src.copy()
    dist = np.empty(n)
    idx = np.empty(n, np.int64)
    sel = np.zeros(n, np.bool_)
    scratch = np.empty(n)
    rebinds = 0
    # Coarse to fine: a first pass on every `coarse`-th point of each large group (to a looser
    # convergence), then all points from there; the first pass does most of the moving on a share
    # of the points, and the second starts near the fit, where cached candidates mostly hold.
    stride = np.ones(k, np.int64)
    for u in range(k):
        if coarse > 1 and starts[u + 1] - starts[u] >= COARSE_MIN_ROWS * coarse:
            stride[u] = coarse
    two_phases = False
    for u in range(k):
        two_phases = two_phases or stride[u] > 1
    active = np.zeros(n, np.bool_)
    bound_at = np.zeros(n, np.bool_)  # the row has been bound

    R_acc = np.zeros((k, 3, 3))
    t_acc = np.zeros((k, 3))
    for u in range(k):
        for j in range(3):
            R_acc[u, j, j] = 1.0
    R_prev = R_acc.copy()
    t_prev = t_acc.copy()
    updates = np.zeros(k, np.int64)
    pairs = np.zeros(k, np.int64)
    err = np.full(k, np.inf)
    converged = np.zeros(k, np.bool_)
    done = np.zeros(k, np.bool_)  # lost its pairs, gave up or used up its updates: stops for good
    gain = np.full(k, relax)
    running = np.zeros(k, np.bool_)
    n_g = np.zeros(k, np.int64)
    e = np.zeros(k)
    R = np.empty((3, 3))
    t = np.empty(3)
    cp = np.empty(3)
    for phase in range(2 if two_phases else 1):
        last = phase == 1 or not two_phases
        threshold = conv if last else coarse_conv
        for u in range(k):
            running[u] = starts[u + 1] > starts[u] and not done[u]
            if running[u]:
                # (A group that stopped in the coarse pass keeps its error and pairs from there.)
                converged[u] = False
                err[u] = np.inf
            Ru, tu = R_acc[u], t_acc[u]
            for r in range(starts[u], starts[u + 1]):
                active[r] = last or (r - starts[u]) % stride[u] == 0
                if active[r] and not bound_at[r]:
                    x0, y0, z0 = src[r, 0], src[r, 1], src[r, 2]
                    x = Ru[0, 0] * x0 + Ru[0, 1] * y0 + Ru[0, 2] * z0 + tu[0]
                    y = Ru[1, 0] * x0 + Ru[1, 1] * y0 + Ru[1, 2] * z0 + tu[1]
                    z = Ru[2, 0] * x0 + Ru[2, 1] * y0 + Ru[2, 2] * z0 + tu[2]
                    _bind(r, x, y, z, qcell[r], tpts, sorted_points, order, start, origin, dims, h, tcell,
                          compat, use_cells, avail, kc, bound, anchor, cand, n_ok, rel, reach,
                          d2buf, ibuf)  # fmt: skip
                    bound_at[r] = True
        while True:
            any_running = False
            for u in range(k):
                if not running[u]:
                    continue
                any_running = True
                Ru, tu = R_acc[u], t_acc[u]
                for r in range(starts[u], starts[u + 1]):
                    if not active[r]:
                        continue
                    x0, y0, z0 = src[r, 0], src[r, 1], src[r, 2]
                    x = Ru[0, 0] * x0 + Ru[0, 1] * y0 + Ru[0, 2] * z0 + tu[0]
                    y = Ru[1, 0] * x0 + Ru[1, 1] * y0 + Ru[1, 2] * z0 + tu[1]
                    z = Ru[2, 0] * x0 + Ru[2, 1] * y0 + Ru[2, 2] * z0 + tu[2]
                    moved[r, 0], moved[r, 1], moved[r, 2] = x, y, z
                    # The cached answer (NeighbourCache.query): the nearest allowed candidate, from
                    # |c - x|^2 = |c - a|^2 - 2 (c - a).(x - a) + |x - a|^2, a the anchor (the last
                    # term is the same for every candidate).
                    ox, oy, oz = x - anchor[r, 0], y - anchor[r, 1], z - anchor[r, 2]
                    m2 = ox * ox + oy * oy + oz * oz
                    best, bd = -1, np.inf
                    for j in range(n_ok[r]):
                        d2 = rel[r, j, 3] - 2.0 * (rel[r, j, 0] * ox + rel[r, j, 1] * oy + rel[r, j, 2] * oz)
                        if d2 < bd:
                            best, bd = j, d2
                    dd = math.sqrt(max(bd + m2, 0.0)) if best >= 0 else np.inf
                    ii = cand[r, best] if best >= 0 else -1
                    # Provably the search's answer when no target outside the cache (all at least
                    # reach - mv from here) could be nearer than it, or within max_d.
                    mv = math.sqrt(m2)
                    if mv > refresh and min(dd, max_d) > reach[r] - mv:
                        rebinds += 1
                        dd, ii = _bind(r, x, y, z, qcell[r], tpts, sorted_points, order, start, origin, dims,
                                       h, tcell, compat, use_cells, avail, kc, bound, anchor, cand, n_ok,
                                       rel, reach, d2buf, ibuf)  # fmt: skip
                    if ii < 0 or not dd <= max_d:
                        dd, ii = np.inf, -1
                    dist[r], idx[r] = dd, ii
            if not any_running:
                break
            # Inliers: matched within max_d, each group's best (1 - trim) share (icp._group_inliers).
            for u in range(k):
                n_g[u] = 0
                e[u] = 0.0
                if not running[u]:
                    continue
                a, b = starts[u], starts[u + 1]
                c = 0
                for r in range(a, b):
                    ok = active[r] and idx[r] >= 0 and dist[r] <= max_d
                    sel[r] = ok
                    if ok:
                        scratch[c] = dist[r]
                        c += 1
                if trim > 0 and c > 0:
                    keep = math.ceil((1.0 - trim) * c)
                    if keep < c:
                        limit = _select(scratch, c, keep - 1)
                        for r in range(a, b):
                            if sel[r] and dist[r] > limit:
                                sel[r] = False
                s = 0.0
                m = 0
                for r in range(a, b):
                    if sel[r]:
                        i = idx[r]
                        px, py, pz = (
                            moved[r, 0] - tpts[i, 0],
                            moved[r, 1] - tpts[i, 1],
                            moved[r, 2] - tpts[i, 2],
                        )
                        s += px * px + py * py + pz * pz
                        m += 1
                n_g[u] = m
                e[u] = math.sqrt(s / max(m, 1))
            for u in range(k):
                # Too few pairs (a coarse pass counts its share of the points as all of them).
                if running[u] and n_g[u] * (1 if last else stride[u]) < min_pairs:
                    # A group that lost its pairs falls back to the transform that still had them.
                    if updates[u] > 0:
                        R_acc[u] = R_prev[u]
                        t_acc[u] = t_prev[u]
                        updates[u] -= 1
                    converged[u] = False
                    running[u] = False
                    done[u] = True
            for u in range(k):
                if running[u]:
                    if e[u] > err[u]:
                        gain[u] = 1.0  # an over-relaxed step made it worse: plain steps from now
                    err[u] = e[u]
                    pairs[u] = n_g[u]
            for u in range(k):
                if updates[u] >= max_iter:
                    done[u] = True
                if converged[u] or done[u]:
                    running[u] = False
            if give_up:
                stop = np.zeros(k, np.bool_)
                for u in range(k):
                    v = rival[u]
                    behind = v >= 0 and updates[u] >= patience and pairs[u] * hgain < pairs[v]
                    stop[u] = behind or updates[u] >= cap[u]
                for u in range(k):
                    if stop[u]:
                        running[u] = False
                        done[u] = True
            for u in range(k):
                if not running[u]:
                    continue
                a, b = starts[u], starts[u + 1]
                cnt = n_g[u]
                if art[u]:
                    cp[:] = pivots[u]
                else:
                    cp[:] = 0.0
                    for r in range(a, b):
                        if sel[r]:
                            for j in range(3):
                                cp[j] += moved[r, j]
                    cp /= cnt
                if plane:
                    step = _plane_step(moved, tpts, tnrm, idx, sel, a, b, cnt, cp[0], cp[1], cp[2], art[u],
                                       point_w, gain[u], R, t)  # fmt: skip
                else:
                    step = _kabsch_step(moved, tpts, idx, sel, a, b, cnt, cp, art[u], pivots[u], R, t)
                R_prev[u] = R_acc[u]
                t_prev[u] = t_acc[u]
                Ra = R_acc[u].copy()
                ta = t_acc[u].copy()
                for i in range(3):
                    for j in range(3):
                        R_acc[u, i, j] = R[i, 0] * Ra[0, j] + R[i, 1] * Ra[1, j] + R[i, 2] * Ra[2, j]
                    t_acc[u, i] = R[i, 0] * ta[0] + R[i, 1] * ta[1] + R[i, 2] * ta[2] + t[i]
                updates[u] += 1
                converged[u] = step < threshold
    T = np.zeros((k, 4, 4))
    for u in range(k):
        T[u, :3, :3] = R_acc[u]
        T[u, :3, 3] = t_acc[u]
        T[u, 3, 3] = 1.0
    return T, err, updates, pairs, converged, rebinds


def warm_up() -> None:
    """Compile (or load) this module's kernels on a tiny problem, both step kinds."""
    rng = np.random.default_rng(0)
    place(rng.random((4, 3)), np.ones((4, 3)), np.zeros(4, np.int64), np.arange(4), np.zeros(4, np.int64),
          np.eye(4)[None], ClusterConfig())  # fmt: skip
    q = rng.random((40, 3))
    nrm = rng.normal(size=(40, 3))
    nrm /= np.linalg.norm(nrm, axis=1)[:, None]
    tg = make_targets(q, nrm, np.zeros(40, np.int64), np.ones((1, 1), bool))
    src = q[:20] + 0.01
    grp = np.repeat(np.arange(2), 10)
    for plane in (True, False):
        cfg = ICPConfig(max_iterations=2, min_pairs=3, point_to_plane=plane)
        fit_level(src, grp, np.zeros(20, np.int64), tg, np.ones(40, bool), cfg, q[:2],
                  np.array([True, False]), None, 4, 0.02, 0.01)  # fmt: skip
