"""Wire quantization of protocols version 2 and 3: model points, model normals and link poses.

Every quantizer here has a matching dequantizer, and a message stores the *dequantized* value (see
:mod:`protocol.messages`), so ``decode(encode(msg)) == msg`` holds exactly.  That needs each
quantizer to be idempotent on its own output, which the choices below guarantee:

* **Model points** (link frame, metres): int16 multiples of :data:`POINT_STEP_M` = 2^-12 m
  (0.244 mm; error <= 0.122 mm per axis; range +-8 m).  ``k * 2^-12`` with ``|k| < 2^15`` is exact in
  float32, so snapping a snapped value is the identity.
* **Model normals**: octahedral mapping to two int8 (scale 127; error <= ~0.9 degrees).  The inverse
  mapping lands on the L1 unit octahedron exactly, so re-encoding finds the same two ints.
* **Pose rotations**: a quaternion scaled so its largest component is exactly +32767, as four int16
  (rotation error <= ~6e-5 rad, i.e. 0.06 mm at 1 m).  Scaling by the largest component (instead of
  rounding a unit quaternion) is what makes re-encoding reproduce the same ints.
* **Pose translations**: int32 multiples of :data:`TRANSLATION_STEP_M` = 2^-16 m (15 um); |t| <=
  :data:`MAX_TRANSLATION_M` = 256 m, below which the multiples are exact in float32.

Only numpy; every failure is an :class:`InvalidField` naming ``field``.
"""

from __future__ import annotations

import math
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from .errors import InvalidField

__all__ = [
    "MAX_TRANSLATION_M",
    "NORMAL_SCALE",
    "POINT_STEP_M",
    "QUAT_SCALE",
    "ROTATION_TOL",
    "TRANSLATION_STEP_M",
    "dequantize_normals",
    "dequantize_points",
    "dequantize_poses",
    "quantize_normals",
    "quantize_points",
    "quantize_poses",
    "snap_poses",
]

POINT_STEP_M: Final = 2.0**-12
TRANSLATION_STEP_M: Final = 2.0**-16
MAX_TRANSLATION_M: Final = 256.0
QUAT_SCALE: Final = 32767
NORMAL_SCALE: Final = 127
#: max |R^T R - I| and |det R - 1| accepted for a pose's rotation block (float32 rounding is ~1e-7).
ROTATION_TOL: Final = 1e-4

_I16_MAX = 32767


def quantize_points(field: str, points: NDArray[Any]) -> NDArray[np.int16]:
    """(M, 3) metres -> (M, 3) int16 multiples of POINT_STEP_M; InvalidField outside +-8 m."""
    q = np.rint(np.asarray(points, dtype=np.float64) / POINT_STEP_M)
    if q.size and float(np.abs(q).max()) > _I16_MAX:
        lim = _I16_MAX * POINT_STEP_M
        raise InvalidField(f"{field}: a coordinate exceeds the +-{lim:.3f} m range of the int16 point grid")
    return q.astype(np.int16)


def dequantize_points(q: NDArray[np.int16]) -> NDArray[np.float32]:
    out: NDArray[np.float32] = (q.astype(np.float64) * POINT_STEP_M).astype(np.float32)
    return out


def quantize_normals(normals: NDArray[Any]) -> NDArray[np.int8]:
    """(M, 3) unit vectors -> (M, 2) int8 octahedral coordinates (scale NORMAL_SCALE)."""
    n = np.asarray(normals, dtype=np.float64)
    l1 = np.abs(n).sum(axis=1, keepdims=True)
    p = n / np.where(l1 > 0, l1, 1.0)
    u, v = p[:, 0].copy(), p[:, 1].copy()
    low = p[:, 2] < 0
    # The lower half is folded onto the outer triangles of the square.
    u[low] = (1.0 - np.abs(p[low, 1])) * np.where(p[low, 0] >= 0, 1.0, -1.0)
    v[low] = (1.0 - np.abs(p[low, 0])) * np.where(p[low, 1] >= 0, 1.0, -1.0)
    uv = np.stack([u, v], axis=1) * NORMAL_SCALE
    return np.clip(np.rint(uv), -NORMAL_SCALE, NORMAL_SCALE).astype(np.int8)


def dequantize_normals(q: NDArray[np.int8]) -> NDArray[np.float32]:
    """(M, 2) int8 octahedral coordinates -> (M, 3) float32 unit vectors."""
    uv = q.astype(np.float64) / NORMAL_SCALE
    u, v = uv[:, 0], uv[:, 1]
    z = 1.0 - np.abs(u) - np.abs(v)
    x, y = u.copy(), v.copy()
    low = z < 0
    x[low] = (1.0 - np.abs(v[low])) * np.where(u[low] >= 0, 1.0, -1.0)
    y[low] = (1.0 - np.abs(u[low])) * np.where(v[low] >= 0, 1.0, -1.0)
    n = np.stack([x, y, z], axis=1)
    out: NDArray[np.float32] = (n / np.linalg.norm(n, axis=1, keepdims=True)).astype(np.float32)
    return out


def _quaternions(R: NDArray[np.float64]) -> NDArray[np.float64]:
    """(L, 3, 3) rotations -> (L, 4) quaternions (w, x, y, z), Shepperd's method (stable everywhere).

    In plain floats, a link at a time: for the ~15 links of a frame that is several times faster
    than numpy's per-call overhead on (L,) arrays, with the same operations."""
    q = np.empty((len(R), 4))
    for i, m in enumerate(R.tolist()):
        (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = m
        tr = m00 + m11 + m22
        c = max(range(4), key=(tr, m00, m11, m22).__getitem__)  # the first largest, as np.argmax
        if c == 0:
            s = 2.0 * math.sqrt(max(1.0 + tr, 1e-300))
            q[i] = (0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s)
        elif c == 1:
            s = 2.0 * math.sqrt(max(1.0 + m00 - m11 - m22, 1e-300))
            q[i] = ((m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s)
        elif c == 2:
            s = 2.0 * math.sqrt(max(1.0 + m11 - m00 - m22, 1e-300))
            q[i] = ((m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s)
        else:
            s = 2.0 * math.sqrt(max(1.0 + m22 - m00 - m11, 1e-300))
            q[i] = ((m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s)
    return q


def quantize_poses(field: str, poses: NDArray[Any]) -> tuple[NDArray[np.int16], NDArray[np.int32]]:
    """(L, 4, 4) rigid transforms -> (L, 4) int16 quaternions and (L, 3) int32 translations.

    Raises InvalidField if a rotation block is not a proper rotation within ROTATION_TOL or a
    translation exceeds MAX_TRANSLATION_M (the caller has already checked shape and finiteness).
    """
    T = np.asarray(poses, dtype=np.float64)
    R = T[:, :3, :3]
    ortho = np.abs(np.einsum("lji,ljk->lik", R, R) - np.eye(3)).max(axis=(1, 2)) if len(T) else np.zeros(0)
    det = np.linalg.det(R) if len(T) else np.zeros(0)
    bad = (ortho > ROTATION_TOL) | (np.abs(det - 1.0) > ROTATION_TOL)
    if bool(bad.any()):
        i = int(np.argmax(bad))
        raise InvalidField(
            f"{field}: pose {i} is not a rigid transform (|R^T R - I| = {ortho[i]:.2e}, det = {det[i]:.6f})"
        )
    t = T[:, :3, 3]
    if t.size and float(np.abs(t).max()) > MAX_TRANSLATION_M:
        raise InvalidField(f"{field}: a translation exceeds {MAX_TRANSLATION_M:g} m")
    q = _quaternions(R)
    big = np.argmax(np.abs(q), axis=1)
    q = q / q[np.arange(len(q)), big][:, None]  # largest component exactly +1
    rot_q = np.rint(q * QUAT_SCALE).astype(np.int16)
    trans_q = np.rint(t / TRANSLATION_STEP_M).astype(np.int32)
    return rot_q, trans_q


def dequantize_poses(field: str, rot_q: NDArray[np.int16], trans_q: NDArray[np.int32]) -> NDArray[np.float32]:
    """Inverse of :func:`quantize_poses`: (L, 4, 4) float32 transforms, last row exactly 0 0 0 1."""
    q = rot_q.astype(np.float64)
    norm = np.linalg.norm(q, axis=1) if len(q) else np.zeros(0)
    if bool((norm < QUAT_SCALE).any()):  # its largest component is QUAT_SCALE, so |q| >= QUAT_SCALE
        raise InvalidField(f"{field}: quaternion without a full-scale component")
    if trans_q.size and int(np.abs(trans_q.astype(np.int64)).max()) > MAX_TRANSLATION_M / TRANSLATION_STEP_M:
        raise InvalidField(f"{field}: a translation exceeds {MAX_TRANSLATION_M:g} m")
    w, x, y, z = (q / norm[:, None]).T
    T = np.zeros((len(q), 4, 4))
    T[:, 0, 0] = 1 - 2 * (y * y + z * z)
    T[:, 0, 1] = 2 * (x * y - w * z)
    T[:, 0, 2] = 2 * (x * z + w * y)
    T[:, 1, 0] = 2 * (x * y + w * z)
    T[:, 1, 1] = 1 - 2 * (x * x + z * z)
    T[:, 1, 2] = 2 * (y * z - w * x)
    T[:, 2, 0] = 2 * (x * z - w * y)
    T[:, 2, 1] = 2 * (y * z + w * x)
    T[:, 2, 2] = 1 - 2 * (x * x + y * y)
    T[:, :3, 3] = trans_q.astype(np.float64) * TRANSLATION_STEP_M
    T[:, 3, 3] = 1.0
    out: NDArray[np.float32] = T.astype(np.float32)
    return out


def snap_poses(field: str, poses: NDArray[Any]) -> NDArray[np.float32]:
    """The poses exactly as a receiver decodes them: dequantize(quantize(poses))."""
    return dequantize_poses(field, *quantize_poses(field, poses))
