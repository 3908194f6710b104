"""Vectorized z-buffer triangle rasterizer for synthetic RGB-D camera views.

Frames and units
----------------
* Camera frame (OpenCV): x right, y down, z forward along the optical axis; metres.
* Image frame: pixel ``(u, v)`` = (column, row). Pixel centres sit at integer coordinates, so
  pixel ``(0, 0)`` has its centre at ``u = 0, v = 0`` (OpenCV convention). A camera point
  projects to ``u = fx * x / z + cx``, ``v = fy * y / z + cy``.

Coverage rule
-------------
A pixel is covered by a triangle iff its centre is inside the projected triangle. Centres lying
exactly on an edge are decided by a tie-break equivalent to nudging the centre by an infinitesimal
``(ε, ε²)``; for axis-aligned edges this makes coverage half-open, ``u0 <= u < u1`` and
``v0 <= v < v1`` (a top-left-style rule). The edge functions are evaluated in a form that is exactly
antisymmetric under swapping the edge's end points, so two triangles sharing an edge see bit-for-bit
opposite values there and each centre on the shared edge is claimed by exactly one of them: no
cracks and no double coverage within a watertight mesh.

Algorithm
---------
Triangles are projected, their integer pixel bounding boxes are computed and clipped to the image,
and triangles are grouped into a few bounding-box size classes. Each class is expanded with
broadcasting into dense (triangle, candidate pixel) blocks, edge functions select the inside
pixels, and a single ``np.minimum.at`` over packed ``(depth, face)`` integer keys resolves the
z-buffer. Barycentrics of the winning face are then recomputed once per covered pixel. There is no
Python loop over triangles or pixels, only over size classes and memory-bounded chunks.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt

__all__ = ["Raster", "interpolate", "rasterize"]

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

# Candidate (triangle, pixel) pairs evaluated per block. Bounds peak memory (~a dozen float64
# temporaries of this size) and keeps temporaries cache-friendly. A block always holds at least one
# whole triangle, so a screen-filling triangle is one larger block (~0.4 M candidates at 640x480).
_CANDIDATE_BUDGET: Final = 1 << 16

# Key value meaning "no fragment yet"; larger than any packed (depth, face) key.
_EMPTY_KEY: Final = np.iinfo(np.int64).max

# Tie threshold for edges that own their boundary: ``E > -tiny`` behaves as ``E >= 0`` without a
# second comparison. The smallest *normal* float is used (not the smallest subnormal) so the test
# still works if some library has enabled flush-to-zero / denormals-are-zero in this process.
_TIE_EPS: Final = float(np.finfo(np.float64).smallest_normal)


@dataclass(frozen=True)
class Raster:
    """One rendered view.

    Attributes:
        depth_m: (H, W) float32, camera-frame z (metres along the optical axis) of the nearest
            surface at each pixel centre; 0 where nothing is visible.
        face_id: (H, W) int32, index into ``faces`` of the visible face; -1 where nothing is visible.
        bary: (H, W, 3) float32, perspective-correct barycentric weights of the visible face's
            three vertices, in the order of ``faces[face_id]``; they sum to 1 on covered pixels
            and are 0 elsewhere.
    """

    depth_m: npt.NDArray[np.float32]
    face_id: npt.NDArray[np.int32]
    bary: npt.NDArray[np.float32]

    @property
    def mask(self) -> BoolArray:
        """(H, W) bool, True where some face is visible."""
        return np.asarray(self.face_id >= 0)


def _empty_raster(width: int, height: int) -> Raster:
    return Raster(
        depth_m=np.zeros((height, width), dtype=np.float32),
        face_id=np.full((height, width), -1, dtype=np.int32),
        bary=np.zeros((height, width, 3), dtype=np.float32),
    )


def _validate_inputs(
    vertices_cam: npt.ArrayLike,
    faces: npt.ArrayLike,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    width: int,
    height: int,
    near_m: float,
) -> tuple[FloatArray, IntArray]:
    verts = np.asarray(vertices_cam)
    tris = np.asarray(faces)
    if verts.ndim != 2 or verts.shape[1] != 3:
        raise ValueError(f"vertices_cam must have shape (V, 3), got {verts.shape}")
    if not (np.issubdtype(verts.dtype, np.floating) or np.issubdtype(verts.dtype, np.integer)):
        raise ValueError(f"vertices_cam must be numeric, got dtype {verts.dtype}")
    # An empty face list may arrive as shape (0,) from np.array([]); accept it as (0, 3).
    if tris.size == 0:
        tris = tris.reshape(0, 3)
    if tris.ndim != 2 or tris.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {tris.shape}")
    if tris.size and not np.issubdtype(tris.dtype, np.integer):
        raise ValueError(f"faces must be an integer array, got dtype {tris.dtype}")
    if tris.size and (int(tris.min()) < 0 or int(tris.max()) >= verts.shape[0]):
        raise ValueError(
            f"faces index out of range [0, {verts.shape[0]}): min {int(tris.min())}, max {int(tris.max())}"
        )
    for name, value in (("width", width), ("height", height)):
        if isinstance(value, bool) or int(value) != value or value <= 0:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
    for name, fvalue in (("fx", fx), ("fy", fy)):
        if not (np.isfinite(fvalue) and fvalue > 0):
            raise ValueError(f"{name} must be a positive finite focal length in pixels, got {fvalue!r}")
    for name, fvalue in (("cx", cx), ("cy", cy)):
        if not np.isfinite(fvalue):
            raise ValueError(f"{name} must be finite, got {fvalue!r}")
    if not (np.isfinite(near_m) and near_m > 0):
        raise ValueError(f"near_m must be a positive finite distance in metres, got {near_m!r}")
    return verts.astype(np.float64, copy=False), tris.astype(np.int64, copy=False)


def _size_classes(limit: int) -> IntArray:
    """Ascending box side lengths 1, 2, 3, 4, 6, 8, 12, ... reaching at least ``limit``.

    Padding a box up to its class wastes at most 1.5x per axis, while the number of classes (and
    hence Python-level iterations) stays logarithmic in the image size.
    """
    sizes = [1]
    p = 2
    while sizes[-1] < limit:
        sizes.extend((p, 3 * p // 2))
        p *= 2
    return np.asarray(sizes, dtype=np.int64)


def _edge_functions(
    u: FloatArray, v: FloatArray, px: FloatArray, py: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Edge functions of pixel centres against triangles (broadcasting).

    ``u``, ``v``: (..., 3) screen coordinates (pixels) of the triangle vertices; ``px``, ``py``: pixel
    centres broadcastable against ``u[..., 0]``. Returns ``E_i`` = twice the signed area of the
    sub-triangle opposite vertex ``i``: ``E_0 = cross(p1 - p, p2 - p)`` and cyclic. Writing it as a
    cross product of vertex-minus-point vectors (rather than the cheaper ``A*px + B*py + C``) makes
    ``E(a, b) == -E(b, a)`` hold exactly in IEEE arithmetic, which is what makes shared edges
    crack-free under the tie rule.
    """
    du0, du1, du2 = u[..., 0] - px, u[..., 1] - px, u[..., 2] - px
    dv0, dv1, dv2 = v[..., 0] - py, v[..., 1] - py, v[..., 2] - py
    e0 = du1 * dv2 - dv1 * du2
    e1 = du2 * dv0 - dv2 * du0
    e2 = du0 * dv1 - dv0 * du1
    return e0, e1, e2


def rasterize(
    vertices_cam: npt.ArrayLike,
    faces: npt.ArrayLike,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    width: int,
    height: int,
    near_m: float = 0.05,
    cull_backfaces: bool = False,
) -> Raster:
    """Z-buffer rasterize a triangle mesh into one pinhole camera view.

    Args:
        vertices_cam: (V, 3) float, vertex positions in the camera frame (OpenCV: x right, y down,
            z forward), metres.
        faces: (F, 3) integer vertex indices.
        fx, fy: focal lengths, pixels. cx, cy: principal point, pixels (pixel centres at integers).
        width, height: image size W, H in pixels.
        near_m: near-plane distance, metres. Faces with ANY vertex at ``z < near_m`` are dropped
            entirely rather than clipped (fine for a person metres away from the camera). Faces
            with any non-finite vertex coordinate are dropped as well.
        cull_backfaces: if True, drop faces whose right-handed normal ``(v1 - v0) x (v2 - v0)``
            does not point towards the camera (i.e. keep faces wound counter-clockwise as seen
            from outside). Default False renders both windings.

    Returns:
        A :class:`Raster` of shape (H, W). Depth is interpolated perspective-correctly (1/z is
        linear in screen space). When two faces tie in float32 depth at a pixel, the lower face
        index wins, so results are deterministic.

    Raises:
        ValueError: on malformed shapes, out-of-range indices or invalid camera parameters.
    """
    verts, tris = _validate_inputs(vertices_cam, faces, fx, fy, cx, cy, width, height, near_m)
    width, height = int(width), int(height)
    if tris.shape[0] == 0:
        return _empty_raster(width, height)
    vertex_ok, face_idx = _visible_faces(verts, tris, near_m, cull_backfaces)
    if face_idx.size == 0:
        return _empty_raster(width, height)
    screen = _screen_triangles(verts, vertex_ok, tris[face_idx], fx, fy, cx, cy, width, height)
    if screen is None:
        return _empty_raster(width, height)
    zkey = _zbuffer(screen, width, height)
    return _resolve(zkey, screen, face_idx, width, height)


def _visible_faces(
    verts: FloatArray, tris: IntArray, near_m: float, cull_backfaces: bool
) -> tuple[BoolArray, IntArray]:
    """Face culling: near plane, non-finite data, optional back faces. Returns (V,) which vertices
    are usable and the indices of the faces kept."""
    finite_vertex = np.isfinite(verts).all(axis=1)
    z_all = verts[:, 2]
    vertex_ok = finite_vertex & (z_all >= near_m)
    ok3 = vertex_ok[tris]
    # Elementwise ANDs/mins over the 3 columns: reductions along a length-3 axis are ~8x slower.
    keep = ok3[:, 0] & ok3[:, 1] & ok3[:, 2]
    if cull_backfaces:
        p0, p1, p2 = verts[tris[:, 0]], verts[tris[:, 1]], verts[tris[:, 2]]
        normal = np.cross(p1 - p0, p2 - p0)
        # Camera at the origin: the face is front-facing iff its normal points back along the
        # viewing ray, n . (p0 - 0) < 0.
        keep &= np.einsum("ij,ij->i", normal, p0) < 0
    return vertex_ok, np.flatnonzero(keep)


@dataclass(frozen=True)
class _Screen:
    """The kept triangles that cover a pixel centre, in screen space, positively oriented."""

    tri: IntArray  # (T, 3) vertex indices (vertices 1 and 2 swapped where `flipped`)
    fu: FloatArray  # (T, 3) screen u of the vertices, pixels
    fv: FloatArray  # (T, 3) screen v
    inv_z: FloatArray  # (T, 3) 1 / z of the vertices
    threshold: FloatArray  # (T, 3) inside iff E_i > threshold_i (the tie rule)
    umin: IntArray  # (T,) pixel bounding box, clipped to the image
    vmin: IntArray
    umax: IntArray
    vmax: IntArray
    box_w: IntArray  # (T,) its width and height in pixels
    box_h: IntArray
    live_idx: IntArray  # (T,) index of each into the kept faces
    flipped: BoolArray  # (kept faces,) which had their vertices 1 and 2 swapped


def _screen_triangles(
    verts: FloatArray,
    vertex_ok: BoolArray,
    tri: IntArray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    width: int,
    height: int,
) -> _Screen | None:
    """Project the kept faces `tri`, orient them positively and box them; None if none covers a
    pixel centre."""
    # Projection (per vertex, so shared vertices get bit-identical screen coordinates).
    z_safe = np.where(vertex_ok, verts[:, 2], 1.0)  # values for dropped vertices are never used
    inv_z_vert = 1.0 / z_safe
    u_vert = fx * verts[:, 0] * inv_z_vert + cx
    v_vert = fy * verts[:, 1] * inv_z_vert + cy
    u_vert = np.where(vertex_ok, u_vert, 0.0)
    v_vert = np.where(vertex_ok, v_vert, 0.0)
    # Signed doubled screen area; positive means counter-clockwise in (u, v) with v pointing down.
    fu = u_vert[tri]
    fv = v_vert[tri]
    area2 = (fu[:, 1] - fu[:, 0]) * (fv[:, 2] - fv[:, 0]) - (fv[:, 1] - fv[:, 0]) * (fu[:, 2] - fu[:, 0])
    # Normalize every triangle to positive orientation by swapping vertices 1 and 2 so that the
    # inside test is "all E_i > 0" for everyone; remember the swap to restore vertex order later.
    flipped = area2 < 0
    tri = np.where(flipped[:, None], tri[:, [0, 2, 1]], tri)
    # Integer bounding boxes of pixel centres, clipped to the image.
    fu = u_vert[tri]
    fv = v_vert[tri]
    # Clip before ceil/floor so vertices projected far off-screen cannot overflow int64.
    u_lo = np.minimum(np.minimum(fu[:, 0], fu[:, 1]), fu[:, 2])
    u_hi = np.maximum(np.maximum(fu[:, 0], fu[:, 1]), fu[:, 2])
    v_lo = np.minimum(np.minimum(fv[:, 0], fv[:, 1]), fv[:, 2])
    v_hi = np.maximum(np.maximum(fv[:, 0], fv[:, 1]), fv[:, 2])
    umin = np.ceil(np.clip(u_lo, -1.0, float(width))).astype(np.int64)
    umax = np.floor(np.clip(u_hi, -1.0, float(width))).astype(np.int64)
    vmin = np.ceil(np.clip(v_lo, -1.0, float(height))).astype(np.int64)
    vmax = np.floor(np.clip(v_hi, -1.0, float(height))).astype(np.int64)
    umin = np.maximum(umin, 0)
    vmin = np.maximum(vmin, 0)
    umax = np.minimum(umax, width - 1)
    vmax = np.minimum(vmax, height - 1)
    box_w = umax - umin + 1
    box_h = vmax - vmin + 1
    # Zero-area triangles cover nothing; boxes with no pixel centre are skipped (most sub-pixel
    # triangles of a dense mesh end here).
    live = (box_w > 0) & (box_h > 0) & (area2 != 0)
    if not live.any():
        return None
    live_idx = np.flatnonzero(live)
    fu, fv = fu[live_idx], fv[live_idx]
    # Per-edge tie thresholds from the (ε, ε²) nudge: the edge a->b opposite vertex i owns the
    # centres on it iff its direction d = b - a has d_v < 0, or d_v == 0 and d_u > 0. Because d
    # flips sign for the neighbouring triangle, exactly one of the two triangles owns the edge.
    d_u = np.stack([fu[:, 2] - fu[:, 1], fu[:, 0] - fu[:, 2], fu[:, 1] - fu[:, 0]], axis=1)
    d_v = np.stack([fv[:, 2] - fv[:, 1], fv[:, 0] - fv[:, 2], fv[:, 1] - fv[:, 0]], axis=1)
    owns_edge = (d_v < 0) | ((d_v == 0) & (d_u > 0))
    threshold = np.where(owns_edge, -_TIE_EPS, 0.0)
    tri = tri[live_idx]
    return _Screen(
        tri, fu, fv, inv_z_vert[tri], threshold, umin[live_idx], vmin[live_idx], umax[live_idx],
        vmax[live_idx], box_w[live_idx], box_h[live_idx], live_idx, flipped,
    )  # fmt: skip


def _zbuffer(s: _Screen, width: int, height: int) -> IntArray:
    """(H * W,) the z-buffer's packed keys (depth, triangle): fragments generated per size class."""
    zkey = np.full(width * height, _EMPTY_KEY, dtype=np.int64)
    sizes = _size_classes(max(width, height))
    cls_w = np.searchsorted(sizes, s.box_w)
    cls_h = np.searchsorted(sizes, s.box_h)
    cls = cls_h * sizes.size + cls_w
    order = np.argsort(cls, kind="stable")
    cls_sorted = cls[order]
    bounds = np.flatnonzero(np.diff(cls_sorted)) + 1
    starts = np.concatenate(([0], bounds))
    stops = np.concatenate((bounds, [cls_sorted.size]))
    for start, stop in zip(starts.tolist(), stops.tolist(), strict=True):
        c = int(cls_sorted[start])
        size_h, size_w = int(sizes[c // sizes.size]), int(sizes[c % sizes.size])
        per_tri = size_h * size_w
        chunk = max(1, _CANDIDATE_BUDGET // per_tri)
        off_u = np.arange(size_w, dtype=np.float64)
        off_v = np.arange(size_h, dtype=np.float64)[:, None]
        for c0 in range(start, stop, chunk):
            sel = order[c0 : min(c0 + chunk, stop)]
            _fragments_into(
                zkey, sel, s.fu, s.fv, s.inv_z, s.threshold, s.umin, s.vmin, s.umax, s.vmax, off_u, off_v,
                width,
            )  # fmt: skip
    return zkey


def _resolve(zkey: IntArray, s: _Screen, face_idx: IntArray, width: int, height: int) -> Raster:
    """Decode the winners and recompute their barycentrics once per covered pixel."""
    covered = np.flatnonzero(zkey != _EMPTY_KEY)
    if covered.size == 0:
        return _empty_raster(width, height)
    winner = (zkey[covered] & 0xFFFFFFFF).astype(np.int64)  # index into the live arrays
    px = (covered % width).astype(np.float64)
    py = (covered // width).astype(np.float64)
    e0, e1, e2 = _edge_functions(s.fu[winner], s.fv[winner], px, py)
    iz = s.inv_z[winner]
    # Perspective correction: screen-space weights E_i / sum(E) scaled by 1/z_i and renormalized.
    w0, w1, w2 = e0 * iz[:, 0], e1 * iz[:, 1], e2 * iz[:, 2]
    w_sum = w0 + w1 + w2
    depth = (e0 + e1 + e2) / w_sum  # = 1 / (sum_i b_i / z_i) with screen-space b_i = E_i / sum(E)
    lam = np.stack([w0, w1, w2], axis=1) / w_sum[:, None]
    # Undo the orientation swap so weights follow the caller's vertex order of faces[face_id].
    was_flipped = s.flipped[s.live_idx[winner]]
    lam[was_flipped] = lam[was_flipped][:, [0, 2, 1]]
    depth_img = np.zeros(width * height, dtype=np.float32)
    face_img = np.full(width * height, -1, dtype=np.int32)
    bary_img = np.zeros((width * height, 3), dtype=np.float32)
    depth_img[covered] = depth
    face_img[covered] = face_idx[s.live_idx[winner]]
    bary_img[covered] = lam
    return Raster(
        depth_m=depth_img.reshape(height, width),
        face_id=face_img.reshape(height, width),
        bary=bary_img.reshape(height, width, 3),
    )


def _fragments_into(
    zkey: IntArray,
    sel: IntArray,
    fu: FloatArray,
    fv: FloatArray,
    inv_z: FloatArray,
    threshold: FloatArray,
    umin: IntArray,
    vmin: IntArray,
    umax: IntArray,
    vmax: IntArray,
    off_u: FloatArray,
    off_v: FloatArray,
    width: int,
) -> None:
    """Rasterize one block of same-size-class triangles into the packed z-buffer ``zkey``.

    ``sel``: (T,) indices into the live per-triangle arrays. Candidates form a dense
    (T, size_h, size_w) block anchored at each box's top-left pixel; ``off_u`` is (size_w,) and
    ``off_v`` is (size_h, 1) pixel offsets.
    """
    u = fu[sel][:, None, None, :]  # (T, 1, 1, 3)
    v = fv[sel][:, None, None, :]
    u0 = umin[sel].astype(np.float64)[:, None, None]
    v0 = vmin[sel].astype(np.float64)[:, None, None]
    px = u0 + off_u  # (T, 1, size_w) pixel-centre columns
    py = v0 + off_v  # (T, size_h, 1) pixel-centre rows
    e0, e1, e2 = _edge_functions(u, v, px, py)  # each (T, size_h, size_w)
    th = threshold[sel]
    inside = (e0 > th[:, 0, None, None]) & (e1 > th[:, 1, None, None]) & (e2 > th[:, 2, None, None])
    # Padding up to the size class can reach past the true box (and the image border).
    inside &= px <= umax[sel].astype(np.float64)[:, None, None]
    inside &= py <= vmax[sel].astype(np.float64)[:, None, None]
    t_loc, r, c = np.nonzero(inside)
    if t_loc.size == 0:
        return
    flat = np.ravel_multi_index((t_loc, r, c), inside.shape)
    f0, f1, f2 = e0.ravel()[flat], e1.ravel()[flat], e2.ravel()[flat]
    iz = inv_z[sel][t_loc]
    depth = (f0 + f1 + f2) / (f0 * iz[:, 0] + f1 * iz[:, 1] + f2 * iz[:, 2])
    # Positive float32 bit patterns order like the values, so (depth bits << 32 | triangle) packs
    # the depth test and the payload into one int64 and a single minimum.at resolves the z-buffer.
    depth_bits = depth.astype(np.float32).view(np.int32).astype(np.int64)
    key = (depth_bits << 32) | sel[t_loc]
    pix = (vmin[sel][t_loc] + r) * width + (umin[sel][t_loc] + c)
    np.minimum.at(zkey, pix, key)


def interpolate(raster: Raster, faces: npt.ArrayLike, vertex_attr: npt.ArrayLike) -> npt.NDArray[np.float32]:
    """Blend per-vertex attributes with the raster's perspective-correct barycentrics.

    Args:
        raster: output of :func:`rasterize` (H, W).
        faces: (F, 3) integer vertex indices, the same array passed to :func:`rasterize`.
        vertex_attr: (V, C) or (V,) per-vertex attribute (e.g. camera-frame xyz in metres, RGB).

    Returns:
        (H, W, C) float32 attribute image (C = 1 for a (V,) input); zeros on uncovered pixels.
        Blending is done in float64 and rounded once.
    """
    tris = np.asarray(faces)
    attr = np.asarray(vertex_attr)
    if attr.ndim == 1:
        attr = attr[:, None]
    if attr.ndim != 2:
        raise ValueError(f"vertex_attr must have shape (V, C) or (V,), got {attr.shape}")
    if tris.size == 0:
        tris = tris.reshape(0, 3)
    if tris.ndim != 2 or tris.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {tris.shape}")
    height, width = raster.face_id.shape
    out = np.zeros((height * width, attr.shape[1]), dtype=np.float32)
    fid = raster.face_id.ravel()
    covered = np.flatnonzero(fid >= 0)
    if covered.size == 0:
        return out.reshape(height, width, attr.shape[1])
    if int(fid[covered].max()) >= tris.shape[0]:
        raise ValueError("raster.face_id refers to faces beyond the given faces array")
    corner = tris[fid[covered]]  # (N, 3)
    if int(corner.min()) < 0 or int(corner.max()) >= attr.shape[0]:
        raise ValueError(f"faces index out of range for vertex_attr with {attr.shape[0]} vertices")
    w = raster.bary.reshape(-1, 3)[covered].astype(np.float64)
    a = attr.astype(np.float64, copy=False)
    blended = w[:, 0:1] * a[corner[:, 0]] + w[:, 1:2] * a[corner[:, 1]] + w[:, 2:3] * a[corner[:, 2]]
    out[covered] = blended
    return out.reshape(height, width, attr.shape[1])
