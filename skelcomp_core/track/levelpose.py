"""The pose updates of one tree depth's fitted links, compiled (`articp.Tracker._fit_links`).

After a depth's batched ICP, each of its links takes its update (or its winning start's), keeps
only the swing of it where its spin is not observable (`icp.limit_twist`), moves its whole subtree,
is held within its bend limit (`Tracker._limit_bend`) and gets the canonical spin of the smallest
turn from its start pose (`Tracker._untwist`). In numpy that is a dozen small matrix operations per
link, each a few microseconds of call overhead; `apply_level` does a depth's links in one call.
`tests/test_levelpose.py` checks it against the tracker's numpy methods.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from skelcomp_core.jit import kernel

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
B = npt.NDArray[np.bool_]


@kernel
def _mm(A: F64, B: F64) -> F64:
    """A @ B for small square matrices (no BLAS call)."""
    n = A.shape[0]
    out = np.zeros((n, n))
    for i in range(n):
        for k in range(n):
            a = A[i, k]
            for j in range(n):
                out[i, j] += a * B[k, j]
    return out


@kernel
def _mv(A: F64, x: F64) -> F64:
    """A @ x for a (3, 3) (or the top-left 3 x 3 of a larger) matrix and a 3-vector."""
    out = np.empty(3)
    for i in range(3):
        out[i] = A[i, 0] * x[0] + A[i, 1] * x[1] + A[i, 2] * x[2]
    return out


@kernel
def align(a: F64, b: F64) -> F64:
    """`icp.align`: the smallest rotation taking unit vector a onto unit vector b."""
    ax, ay, az = a[0], a[1], a[2]
    bx, by, bz = b[0], b[1], b[2]
    c = ax * bx + ay * by + az * bz
    R = np.empty((3, 3))
    if c < -1.0 + 1e-9:  # opposite: a half-turn about any axis normal to a
        ex, ey, ez = (1.0, 0.0, 0.0) if abs(ax) < 0.9 else (0.0, 1.0, 0.0)
        nx, ny, nz = ay * ez - az * ey, az * ex - ax * ez, ax * ey - ay * ex
        s = math.sqrt(nx * nx + ny * ny + nz * nz)
        n = np.array([nx / s, ny / s, nz / s])
        for i in range(3):
            for j in range(3):
                R[i, j] = 2.0 * n[i] * n[j] - (1.0 if i == j else 0.0)
        return R
    vx, vy, vz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    f = 1.0 / (1.0 + c)
    vv = vx * vx + vy * vy + vz * vz
    R[0, 0], R[0, 1], R[0, 2] = 1.0 + f * (vx * vx - vv), f * vx * vy - vz, f * vx * vz + vy
    R[1, 0], R[1, 1], R[1, 2] = f * vx * vy + vz, 1.0 + f * (vy * vy - vv), f * vy * vz - vx
    R[2, 0], R[2, 1], R[2, 2] = f * vx * vz - vy, f * vy * vz + vx, 1.0 + f * (vz * vz - vv)
    return R


@kernel
def limit_twist(R: F64, axis: F64, gain: float) -> F64:
    """`icp.limit_twist`: R with its twist about the unit `axis` scaled by `gain`."""
    a = axis / math.sqrt(axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2])
    Ra = _mv(R, a)
    if Ra[0] * a[0] + Ra[1] * a[1] + Ra[2] * a[2] < -1.0 + 1e-9:
        return R.copy()
    swing = align(a, Ra)
    if gain == 0.0:
        return swing
    tw = _mm(swing.T.copy(), R)
    w0, w1, w2 = tw[2, 1] - tw[1, 2], tw[0, 2] - tw[2, 0], tw[1, 0] - tw[0, 1]
    angle = gain * math.atan2(
        0.5 * (w0 * a[0] + w1 * a[1] + w2 * a[2]), 0.5 * (tw[0, 0] + tw[1, 1] + tw[2, 2] - 1.0)
    )
    s, c = math.sin(angle), math.cos(angle)
    x, y, z = a[0], a[1], a[2]
    k = 1.0 - c
    M = np.array(
        [
            [c + k * x * x, k * x * y - s * z, k * x * z + s * y],
            [k * x * y + s * z, c + k * y * y, k * y * z - s * x],
            [k * x * z - s * y, k * y * z + s * x, c + k * z * z],
        ]
    )
    return _mm(swing, M)


@kernel
def _turn_subtree(T: F64, i: int, R: F64, sub_ptr: I64, sub_idx: I64) -> None:
    """Rotate link i and everything below it by R about link i's joint, in place."""
    c = T[i, :3, 3].copy()
    for s in sub_idx[sub_ptr[i] : sub_ptr[i + 1]]:
        d = T[s, :3, 3] - c
        T[s, :3, 3] = c + _mv(R, d)
        T[s, :3, :3] = _mm(R, T[s, :3, :3].copy())


@kernel
def _limit_bend(T: F64, i: int, parent: int, limit: float, ref: F64, sub_ptr: I64, sub_idx: I64) -> None:
    """`Tracker._limit_bend`: turn link i back within `limit` (radians) of the direction `ref` in its
    parent's frame (the parent's axis, or the link's start direction)."""
    a = T[i, :3, 2].copy()
    b = _mv(T[parent, :3, :3].copy(), ref.copy())
    bend = math.acos(min(max(a[0] * b[0] + a[1] * b[1] + a[2] * b[2], -1.0), 1.0))
    if bend <= limit:
        return
    frac = (bend - limit) / bend
    # The unit vector frac of the way from a to b along the great circle (articp._slerp_dir).
    if bend < 1e-9:
        target = a.copy()
    else:
        target = (math.sin((1 - frac) * bend) * a + math.sin(frac * bend) * b) / math.sin(bend)
        target /= math.sqrt(target[0] * target[0] + target[1] * target[1] + target[2] * target[2])
    _turn_subtree(T, i, align(a, target), sub_ptr, sub_idx)


@kernel
def _untwist(T: F64, i: int, parent: int, rel_rest: F64, sub_ptr: I64, sub_idx: I64) -> None:
    """`Tracker._untwist`: give link i the spin of the smallest turn from its start pose relative
    to its parent."""
    Rp = T[parent, :3, :3].copy()
    rel_axis = _mv(Rp.T.copy(), T[i, :3, 2].copy())
    R_new = _mm(_mm(Rp, align(rel_rest[:, 2].copy(), rel_axis)), rel_rest)
    _turn_subtree(T, i, _mm(R_new, T[i, :3, :3].T.copy()), sub_ptr, sub_idx)


def apply_level(
    T_world_link: F64,
    links: I64,
    steps: F64,
    twist_gain: F64,
    bend_limit: F64,
    bend_ref: F64,
    untwist: bool,
    parents: I64,
    rel_rest: F64,
    sub_ptr: I64,
    sub_idx: I64,
) -> None:
    """Apply each of `links`' world updates steps (n, 4, 4) to T_world_link (L, 4, 4), in place and
    in order: the twist limit about the link's axis, its whole subtree moved, its bend limit (from
    bend_ref (L, 3), each link's reference direction in its parent's frame), and
    (with `untwist`) the canonical spin of links with twist gain 0. Subtrees as CSR: link i's are
    sub_idx[sub_ptr[i]:sub_ptr[i + 1]], itself first."""
    _apply_level(
        T_world_link, np.ascontiguousarray(links, np.int64), np.ascontiguousarray(steps, np.float64),
        twist_gain, bend_limit, bend_ref, untwist, parents, rel_rest, sub_ptr, sub_idx,
    )  # fmt: skip


@kernel
def _apply_level(
    T: F64, links: I64, steps: F64, twist_gain: F64, bend_limit: F64, bend_ref: F64, untwist: bool,
    parents: I64, rel_rest: F64, sub_ptr: I64, sub_idx: I64,
) -> None:  # fmt: skip
    for n in range(links.shape[0]):
        i = links[n]
        step = steps[n].copy()
        if twist_gain[i] < 1.0:
            R = limit_twist(step[:3, :3].copy(), T[i, :3, 2].copy(), twist_gain[i])
            piv = T[i, :3, 3].copy()
            moved = _mv(step, piv) + step[:3, 3]
            step[:3, :3] = R
            step[:3, 3] = moved - _mv(R, piv)
        for s in sub_idx[sub_ptr[i] : sub_ptr[i + 1]]:
            T[s] = _mm(step, T[s].copy())
        if bend_limit[i] < np.pi:
            _limit_bend(T, i, parents[i], bend_limit[i], bend_ref[i], sub_ptr, sub_idx)
        if twist_gain[i] == 0.0 and untwist:
            _untwist(T, i, parents[i], rel_rest[i], sub_ptr, sub_idx)


def warm_up() -> None:
    """Compile (or load) this module's kernels on a two-link chain."""
    T = np.tile(np.eye(4), (2, 1, 1))
    steps = np.tile(np.eye(4), (2, 1, 1))
    apply_level(
        T, np.array([0, 1]), steps, np.array([1.0, 0.0]), np.array([np.pi, 1.0]),
        np.tile([0.0, 0.0, 1.0], (2, 1)), True, np.array([-1, 0]),
        np.tile(np.eye(3), (2, 1, 1)), np.array([0, 2, 3]), np.array([0, 1, 1]),
    )  # fmt: skip
