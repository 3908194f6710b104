"""Each point of a noisy cloud moved onto the plane of its neighbours, before the tracker fits it.

A stereo depth error grows with the square of the distance, and each cluster's calibration error
shifts its whole view: the fused surface of a person is a shell a few centimetres thick. A torso's
cross-section is nearly round, so the turn between two frames moves its surface by about as much
as that shell is thick, and ICP, pairing each point with its nearest one, follows only part of the
turn (docs/tracking.md, "Noisy clouds and spins"). Moving each point onto the least-squares plane of the
points within `radius_m` of it (a first-order moving least squares) thins the shell and keeps the
shape; each normal becomes that plane's, turned to face the way the original one did.

`project_to_planes` is compiled (the points' neighbours from `voxelgrid`, one plane per point in
one loop); `project_to_planes_numpy` is its reference (cKDTree, batched eigh), the same planes.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from skelcomp_core.jit import kernel
from skelcomp_core.track.voxelgrid import build_grid, knn_into

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]


def project_to_planes(
    points: F32, normals: F32, neighbours: int = 24, radius_m: float = 0.03, min_neighbours: int = 6
) -> tuple[F32, F32]:
    """(N, 3) float32 points moved onto the plane of their `neighbours` nearest within radius_m
    (themselves included), and (N, 3) float32 unit normals of those planes, facing as `normals` did.
    A point with fewer than min_neighbours stays, with its normal."""
    p = np.ascontiguousarray(points, np.float64)
    n = np.ascontiguousarray(normals, np.float64)
    if p.shape != n.shape or p.ndim != 2 or p.shape[1:] != (3,):
        raise ValueError(f"points and normals must both be (N, 3), got {p.shape} and {n.shape}")
    if len(p) < min_neighbours:
        return p.astype(np.float32), n.astype(np.float32)
    g = build_grid(p)
    moved, planes = _planes(
        p, n, g.sorted_points, g.order, g.start, g.origin, g.dims, g.voxel_m,
        min(neighbours, len(p)), float(radius_m), min_neighbours,
    )  # fmt: skip
    return moved.astype(np.float32), planes.astype(np.float32)


@kernel
def _planes(
    p: F64, n: F64, sorted_points: F64, order: I64, start: I64, origin: F64, dims: I64, h: float,
    k: int, bound: float, min_n: int,
) -> tuple[F64, F64]:  # fmt: skip
    moved = p.copy()
    planes = n.copy()
    d2 = np.empty(k)
    ii = np.empty(k, np.int64)
    m = np.empty(3)
    for r in range(p.shape[0]):
        found = knn_into(p[r, 0], p[r, 1], p[r, 2], sorted_points, order, start, origin, dims, h, k,
                         bound, d2, ii)  # fmt: skip
        if found < min_n:
            continue
        cx = cy = cz = 0.0
        for j in range(found):
            cx += p[ii[j], 0]
            cy += p[ii[j], 1]
            cz += p[ii[j], 2]
        cx, cy, cz = cx / found, cy / found, cz / found
        xx = xy = xz = yy = yz = zz = 0.0
        for j in range(found):
            dx, dy, dz = p[ii[j], 0] - cx, p[ii[j], 1] - cy, p[ii[j], 2] - cz
            xx += dx * dx
            xy += dx * dy
            xz += dx * dz
            yy += dy * dy
            yz += dy * dz
            zz += dz * dz
        if not _least_axis(xx, xy, xz, yy, yz, zz, m):
            continue
        if m[0] * n[r, 0] + m[1] * n[r, 1] + m[2] * n[r, 2] < 0:
            m[0], m[1], m[2] = -m[0], -m[1], -m[2]
        off = (p[r, 0] - cx) * m[0] + (p[r, 1] - cy) * m[1] + (p[r, 2] - cz) * m[2]
        for a in range(3):
            moved[r, a] = p[r, a] - off * m[a]
            planes[r, a] = m[a]
    return moved, planes


@kernel
def _least_axis(xx: float, xy: float, xz: float, yy: float, yz: float, zz: float, out: F64) -> bool:
    """The unit eigenvector of the symmetric 3 x 3 matrix [[xx xy xz] [xy yy yz] [xz yz zz]] with
    the smallest eigenvalue, into `out` (the eigenvalues in closed form, then the vector as the
    largest cross product of two rows of A - l I); False if the matrix is (nearly) isotropic."""
    q = (xx + yy + zz) / 3.0
    off = xy * xy + xz * xz + yz * yz
    p2 = (xx - q) ** 2 + (yy - q) ** 2 + (zz - q) ** 2 + 2.0 * off
    if p2 <= 1e-30 * max(q * q, 1e-300):
        return False
    pp = np.sqrt(p2 / 6.0)
    b00, b11, b22 = (xx - q) / pp, (yy - q) / pp, (zz - q) / pp
    b01, b02, b12 = xy / pp, xz / pp, yz / pp
    det = b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02)
    rr = min(max(det / 2.0, -1.0), 1.0)
    lam = q + 2.0 * pp * np.cos(np.arccos(rr) / 3.0 + 2.0 * np.pi / 3.0)  # the smallest
    r0x, r0y, r0z = xx - lam, xy, xz
    r1x, r1y, r1z = xy, yy - lam, yz
    r2x, r2y, r2z = xz, yz, zz - lam
    best = -1.0
    for c in range(3):
        if c == 0:
            ux, uy, uz = r0y * r1z - r0z * r1y, r0z * r1x - r0x * r1z, r0x * r1y - r0y * r1x
        elif c == 1:
            ux, uy, uz = r0y * r2z - r0z * r2y, r0z * r2x - r0x * r2z, r0x * r2y - r0y * r2x
        else:
            ux, uy, uz = r1y * r2z - r1z * r2y, r1z * r2x - r1x * r2z, r1x * r2y - r1y * r2x
        nn = ux * ux + uy * uy + uz * uz
        if nn > best:
            best = nn
            out[0], out[1], out[2] = ux, uy, uz
    if not best > 0.0:
        return False
    s = 1.0 / np.sqrt(best)
    out[0] *= s
    out[1] *= s
    out[2] *= s
    return True


def warm_up() -> None:
    """Compile (or load) this module's kernel on a tiny input."""
    rng = np.random.default_rng(0)
    pts = rng.random((20, 3)).astype(np.float32)
    project_to_planes(pts, np.tile(np.array([0.0, 0.0, 1.0], np.float32), (20, 1)), 8, 0.5, 3)


def project_to_planes_numpy(
    points: F32, normals: F32, neighbours: int = 24, radius_m: float = 0.03, min_neighbours: int = 6
) -> tuple[F32, F32]:
    """`project_to_planes` in numpy: its reference."""
    p = np.asarray(points, np.float64)
    out_n = np.asarray(normals, np.float64).copy()
    if p.shape != out_n.shape or p.ndim != 2 or p.shape[1:] != (3,):
        raise ValueError(f"points and normals must both be (N, 3), got {p.shape} and {out_n.shape}")
    n_pts = len(p)
    if n_pts < min_neighbours:
        return p.astype(np.float32), out_n.astype(np.float32)
    k = min(neighbours, n_pts)
    dist, idx = cKDTree(p).query(p, k, distance_upper_bound=radius_m)
    dist, idx = dist.reshape(n_pts, k), idx.reshape(n_pts, k)
    w = np.isfinite(dist)
    count = w.sum(axis=1)
    q = p[np.where(w, idx, 0)]  # (N, k, 3); the missing neighbours weigh nothing
    wf = w[..., None].astype(np.float64)
    centre = (wf * q).sum(axis=1) / np.maximum(count, 1)[:, None]
    d = (q - centre[:, None, :]) * wf
    cov = np.einsum("nki,nkj->nij", d, d)
    _, vecs = np.linalg.eigh(cov)
    plane_n = vecs[:, :, 0]
    plane_n *= np.where(np.einsum("ni,ni->n", plane_n, out_n) < 0, -1.0, 1.0)[:, None]
    ok = count >= min_neighbours
    off = np.einsum("ni,ni->n", p - centre, plane_n)
    moved = np.where(ok[:, None], p - off[:, None] * plane_n, p)
    out_n = np.where(ok[:, None], plane_n, out_n)
    return moved.astype(np.float32), out_n.astype(np.float32)
