"""A compiled voxel grid over a frame's points: the k nearest neighbours within a bound.

The tracker asks, for a few thousand model points per tree depth, for their k = 8 nearest points of Q
within 10 cm (`nckdtree.NeighbourCache.bind`). scipy's cKDTree answers that from Python in one call,
but the tracker's compiled ICP kernel (`levelicp`) needs it inside its loop. Q is a body surface of a
few thousand points in a ~2 m box, so a uniform grid of 4 cm voxels holds a handful of points each:
the search scans the voxel shells around the query, nearest shell first, and stops once the k-th
best distance is below the nearest any further shell could be. The answers are cKDTree's (tested).

Points are kept in voxel order (a counting sort), so each voxel's points are one contiguous run.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from skelcomp_core.jit import kernel

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

#: Voxel edge (metres): about the distance of the 8th nearest point on a stride-4 body surface.
DEFAULT_VOXEL_M = 0.03
#: A grid never has more voxels than this; a cloud spread wider gets larger voxels.
MAX_VOXELS = 2_000_000


@dataclass(frozen=True)
class VoxelGrid:
    """Points binned into cubic voxels; `sorted_points` are the points in voxel order."""

    points: F64  # (N, 3) float64, the original order
    sorted_points: F64  # (N, 3) float64, voxel order
    order: I64  # (N,) original index of each sorted point
    start: I64  # (V + 1,) first sorted point of each voxel (z fastest, then y, then x)
    origin: F64  # (3,) lower corner of voxel (0, 0, 0)
    dims: I64  # (3,) voxels along x, y, z
    voxel_m: float

    def __len__(self) -> int:
        return int(self.points.shape[0])


def build_grid(points: npt.ArrayLike, voxel_m: float = DEFAULT_VOXEL_M) -> VoxelGrid:
    """Bin (N, 3) points (any frame, metres) into a grid of `voxel_m` voxels over their bounding box
    (larger voxels if that box would need more than MAX_VOXELS)."""
    p = np.ascontiguousarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got shape {p.shape}")
    if not voxel_m > 0:
        raise ValueError(f"voxel_m must be > 0, got {voxel_m}")
    order, sorted_points, start, origin, dims, h, finite = _bin(p, float(voxel_m), MAX_VOXELS)
    if not finite:
        raise ValueError("points must be finite")
    return VoxelGrid(p, sorted_points, order, start, origin, dims, h)


@kernel
def _bin(p: F64, h: float, max_voxels: int) -> tuple[I64, F64, I64, F64, I64, float, bool]:
    """Counting sort of the points by voxel: (order (N,), the sorted points, start (V + 1,), origin,
    dims, voxel edge, all finite). Voxel (i, j, l) is l + nz (j + ny i): z runs fastest, so a column
    of voxels is one run of points."""
    n = p.shape[0]
    lo = np.zeros(3)
    hi = np.zeros(3)
    if n:
        lo[:] = p[0]
        hi[:] = p[0]
    for i in range(n):
        for j in range(3):
            v = p[i, j]
            if not np.isfinite(v):
                z = np.zeros(0, np.int64)
                return z, p[:0].copy(), np.zeros(2, np.int64), lo, np.ones(3, np.int64), h, False
            lo[j] = min(lo[j], v)
            hi[j] = max(hi[j], v)
    dims = np.ones(3, np.int64)
    while True:
        for j in range(3):
            dims[j] = int(np.floor((hi[j] - lo[j]) / h)) + 1
        if dims[0] * dims[1] * dims[2] <= max_voxels:
            break
        h *= 1.5
    nx, ny, nz = dims[0], dims[1], dims[2]
    vox = np.empty(n, np.int64)
    start = np.zeros(nx * ny * nz + 1, np.int64)
    for i in range(n):
        ix = min(max(int(np.floor((p[i, 0] - lo[0]) / h)), 0), nx - 1)
        iy = min(max(int(np.floor((p[i, 1] - lo[1]) / h)), 0), ny - 1)
        iz = min(max(int(np.floor((p[i, 2] - lo[2]) / h)), 0), nz - 1)
        v = iz + nz * (iy + ny * ix)
        vox[i] = v
        start[v + 1] += 1
    for v in range(nx * ny * nz):
        start[v + 1] += start[v]
    fill = start[:-1].copy()
    order = np.empty(n, np.int64)
    sorted_points = np.empty((n, 3))
    for i in range(n):
        s = fill[vox[i]]
        order[s] = i
        sorted_points[s] = p[i]
        fill[vox[i]] += 1
    return order, sorted_points, start, lo, dims, h, True


# The 9 columns of the 3 x 3 x 3 block, the centre first.
_RING_DI = np.array([0, -1, 1, 0, 0, -1, -1, 1, 1])
_RING_DJ = np.array([0, 0, 0, -1, 1, -1, 1, -1, 1])


@kernel
def _scan(
    s0: int, s1: int, x: float, y: float, z: float, sorted_points: F64, order: I64, k: int, b2: float,
    found: int, out_d2: F64, out_i: I64,
) -> int:  # fmt: skip
    """Offer sorted points s0..s1 to the sorted k-best list; returns the new count."""
    for s in range(s0, s1):
        dx = sorted_points[s, 0] - x
        dy = sorted_points[s, 1] - y
        dz = sorted_points[s, 2] - z
        d2 = dx * dx + dy * dy + dz * dz
        if d2 > b2 or (found == k and d2 >= out_d2[k - 1]):
            continue
        # Insert, keeping the list sorted (a new tie goes after the old ones).
        m = found if found < k else k - 1
        while m > 0 and out_d2[m - 1] > d2:
            out_d2[m] = out_d2[m - 1]
            out_i[m] = out_i[m - 1]
            m -= 1
        out_d2[m] = d2
        out_i[m] = order[s]
        if found < k:
            found += 1
    return found


@kernel
def knn_into(
    x: float,
    y: float,
    z: float,
    sorted_points: F64,
    order: I64,
    start: I64,
    origin: F64,
    dims: I64,
    h: float,
    k: int,
    bound: float,
    out_d2: F64,
    out_i: I64,
    hint: float = np.inf,
) -> int:
    """The k nearest points within `bound` (inclusive) of (x, y, z), nearest first, into out_d2 /
    out_i (squared distances, original indices; inf / -1 past the last one found). Returns how many
    were found. `hint`, if given, is a radius known to hold at least k points (a point that moved by
    m since its k-th neighbour was r away has k within r + m): the search stops there. Called per
    point by the kernels that search."""
    radius = min(bound, hint)
    found = _knn_within(x, y, z, sorted_points, order, start, origin, dims, h, k, radius, out_d2, out_i)
    if found < k and radius < bound:  # a wrong hint: search all the way
        found = _knn_within(x, y, z, sorted_points, order, start, origin, dims, h, k, bound, out_d2, out_i)
    return found


@kernel
def _knn_within(
    x: float, y: float, z: float, sorted_points: F64, order: I64, start: I64, origin: F64, dims: I64,
    h: float, k: int, bound: float, out_d2: F64, out_i: I64,
) -> int:  # fmt: skip
    """knn_into's search within `bound`."""
    for j in range(k):
        out_d2[j] = np.inf
        out_i[j] = -1
    nx, ny, nz = dims[0], dims[1], dims[2]
    fx, fy, fz = (x - origin[0]) / h, (y - origin[1]) / h, (z - origin[2]) / h
    ix, iy, iz = int(np.floor(fx)), int(np.floor(fy)), int(np.floor(fz))
    # The nearest a point r voxels away (in the max norm) can be: r - 1 voxels plus the query's
    # distance to the nearest face of its own voxel.
    face = h * min(fx - ix, 1.0 - (fx - ix), fy - iy, 1.0 - (fy - iy), fz - iz, 1.0 - (fz - iz))
    b2 = bound * bound
    # The 3 x 3 x 3 block around the query first, as 9 runs of 3 voxels along z, the query's own
    # column first (its nearest points come early, so fewer farther ones enter the list).
    found = 0
    l0, l1 = max(iz - 1, 0), min(iz + 1, nz - 1)
    if l0 <= l1:
        for c in range(9):
            i, j = ix + _RING_DI[c], iy + _RING_DJ[c]
            if 0 <= i < nx and 0 <= j < ny:
                col = nz * (j + ny * i)
                found = _scan(start[col + l0], start[col + l1 + 1], x, y, z, sorted_points, order, k, b2,
                              found, out_d2, out_i)  # fmt: skip
    # Then shell by shell, while a point farther out could still make the list.
    r = 2
    while True:
        lb = (r - 1) * h + face
        if lb > bound or (found == k and out_d2[k - 1] <= lb * lb):
            break
        if ix - r < 0 and iy - r < 0 and iz - r < 0 and ix + r >= nx and iy + r >= ny and iz + r >= nz:
            break  # past the grid on every side
        for i in range(max(ix - r, 0), min(ix + r, nx - 1) + 1):
            edge_i = i == ix - r or i == ix + r
            for j in range(max(iy - r, 0), min(iy + r, ny - 1) + 1):
                col = nz * (j + ny * i)
                if edge_i or j == iy - r or j == iy + r:  # the whole column of the shell
                    a, b = max(iz - r, 0), min(iz + r, nz - 1)
                    if a <= b:
                        found = _scan(start[col + a], start[col + b + 1], x, y, z, sorted_points, order,
                                      k, b2, found, out_d2, out_i)  # fmt: skip
                else:  # its two ends
                    for ll in (iz - r, iz + r):
                        if 0 <= ll < nz:
                            found = _scan(start[col + ll], start[col + ll + 1], x, y, z, sorted_points,
                                          order, k, b2, found, out_d2, out_i)  # fmt: skip
        r += 1
    return found


@kernel
def _knn_all(
    q: F64,
    sorted_points: F64,
    order: I64,
    start: I64,
    origin: F64,
    dims: I64,
    h: float,
    k: int,
    bound: float,
) -> tuple[F64, I64]:
    m = q.shape[0]
    d = np.empty((m, k))
    idx = np.empty((m, k), np.int64)
    d2 = np.empty(k)
    ii = np.empty(k, np.int64)
    for r in range(m):
        knn_into(q[r, 0], q[r, 1], q[r, 2], sorted_points, order, start, origin, dims, h, k, bound, d2, ii)
        for j in range(k):
            d[r, j] = np.sqrt(d2[j])
            idx[r, j] = ii[j]
    return d, idx


def knn(grid: VoxelGrid, queries: npt.ArrayLike, k: int, bound_m: float) -> tuple[F64, I64]:
    """The k nearest grid points within bound_m (inclusive) of each (M, 3) query, nearest first.

    Returns distances (M, k) float64 metres (inf past the last found) and indices (M, k) int64 into
    `grid.points` (-1 past the last found): what ``cKDTree.query(q, k, distance_upper_bound)`` gives,
    with -1 for its n.
    """
    q = np.ascontiguousarray(queries, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 3:
        raise ValueError(f"queries must be (M, 3), got shape {q.shape}")
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if not (np.isfinite(bound_m) and bound_m >= 0):
        raise ValueError(f"bound_m must be finite and >= 0, got {bound_m}")
    g = grid
    return _knn_all(q, g.sorted_points, g.order, g.start, g.origin, g.dims, g.voxel_m, k, float(bound_m))


def warm_up() -> None:
    """Compile (or load) this module's kernels on a tiny input."""
    g = build_grid(np.random.default_rng(0).random((20, 3)))
    knn(g, g.points[:3], 4, 0.5)
