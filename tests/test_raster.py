"""Tests for skelcomp_core.synth.raster: z-buffer coverage, depth, barycentrics, edge rules, validation."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from skelcomp_core.synth.raster import Raster, interpolate, rasterize

# ----------------------------------------------------------------------------------------------
# Mesh builders (camera frame, OpenCV: x right, y down, z forward; metres)
# ----------------------------------------------------------------------------------------------


def grid_mesh(
    corners: np.ndarray, nx: int, ny: int, jitter: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear (ny+1) x (nx+1) vertex grid over 4 corners (00, 10, 01, 11), 2 triangles per cell.

    ``jitter``: optional ((ny+1)*(nx+1), 3) offsets, applied to interior vertices only so the outer
    boundary stays straight. Faces are ordered cell by cell: even index = triangle (00, 10, 11),
    odd index = triangle (00, 11, 01); every edge is shared between an even and an odd face.
    """
    c00, c10, c01, c11 = (np.asarray(c, dtype=np.float64) for c in corners)
    s = np.linspace(0.0, 1.0, nx + 1)[None, :, None]
    t = np.linspace(0.0, 1.0, ny + 1)[:, None, None]
    verts = (1 - s) * (1 - t) * c00 + s * (1 - t) * c10 + (1 - s) * t * c01 + s * t * c11
    if jitter is not None:
        jit = jitter.reshape(ny + 1, nx + 1, 3).copy()
        jit[0, :] = jit[-1, :] = 0.0
        jit[:, 0] = jit[:, -1] = 0.0
        verts = verts + jit
    idx = np.arange((ny + 1) * (nx + 1)).reshape(ny + 1, nx + 1)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.stack([np.stack([a, b, d], axis=1), np.stack([a, d, c], axis=1)], axis=1).reshape(-1, 3)
    return verts.reshape(-1, 3), faces


def quad(x0: float, x1: float, y0: float, y1: float, z: float) -> tuple[np.ndarray, np.ndarray]:
    """Fronto-parallel rectangle [x0, x1] x [y0, y1] at depth z, two triangles."""
    verts = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], dtype=np.float64)
    return verts, np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int64)


def cube(centre: np.ndarray, half: float) -> tuple[np.ndarray, np.ndarray]:
    """Closed cube with outward normals by the right-hand rule (fixed up and asserted below)."""
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
    verts = centre + half * corners
    quads = [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]]
    faces = np.array([t for q in quads for t in ([q[0], q[1], q[2]], [q[0], q[2], q[3]])], dtype=np.int64)
    normals = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    outward = np.einsum("ij,ij->i", normals, verts[faces].mean(axis=1) - centre) > 0
    faces[~outward] = faces[~outward][:, [0, 2, 1]]
    return verts, faces


def uv_sphere(centre: np.ndarray, radius: float, n_lat: int, n_lon: int) -> tuple[np.ndarray, np.ndarray]:
    """Closed UV sphere (poles shared), vertices exactly on the sphere."""
    theta = np.linspace(0.0, np.pi, n_lat + 1)[1:-1]
    phi = np.linspace(0.0, 2 * np.pi, n_lon, endpoint=False)
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    ring = np.stack([np.sin(th) * np.cos(ph), np.cos(th), np.sin(th) * np.sin(ph)], axis=-1).reshape(-1, 3)
    verts = np.vstack([[0.0, 1.0, 0.0], ring, [0.0, -1.0, 0.0]]) * radius + centre
    south = verts.shape[0] - 1
    faces = []
    for j in range(n_lon):
        faces.append([0, 1 + j, 1 + (j + 1) % n_lon])
        base = 1 + (n_lat - 2) * n_lon
        faces.append([south, base + (j + 1) % n_lon, base + j])
    for i in range(n_lat - 2):
        for j in range(n_lon):
            a, b = 1 + i * n_lon + j, 1 + i * n_lon + (j + 1) % n_lon
            c, d = a + n_lon, b + n_lon
            faces += [[a, c, b], [b, c, d]]
    return verts, np.asarray(faces, dtype=np.int64)


# ----------------------------------------------------------------------------------------------
# Independent brute-force reference: a ray per pixel centre, Möller–Trumbore against every face
# ----------------------------------------------------------------------------------------------


def brute_force(
    verts: np.ndarray, faces: np.ndarray, fx: float, fy: float, cx: float, cy: float, w: int, h: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Returns (face_id (H, W), depth (H, W), min barycentric margin of the hit (H, W))."""
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    d = np.stack([(uu - cx) / fx, (vv - cy) / fy, np.ones_like(uu)], axis=-1).reshape(-1, 1, 3)
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    e1, e2 = (b - a)[None], (c - a)[None]
    pvec = np.cross(d, e2)
    det = np.sum(e1 * pvec, axis=-1)
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    tvec = -a[None]  # ray origin (camera centre) minus a
    bu = np.sum(tvec * pvec, axis=-1) * inv
    qvec = np.cross(tvec, e1)
    bv = np.sum(d * qvec, axis=-1) * inv
    t = np.sum(e2 * qvec, axis=-1) * inv  # d_z == 1, so the ray parameter is the camera z
    margin = np.minimum(np.minimum(bu, bv), 1.0 - bu - bv)
    hit = ok & (margin >= 0) & (t > 0)
    t_hit = np.where(hit, t, np.inf)
    best = np.argmin(t_hit, axis=1)
    rows = np.arange(best.size)
    any_hit = np.isfinite(t_hit[rows, best])
    fid = np.where(any_hit, best, -1).reshape(h, w)
    depth = np.where(any_hit, t_hit[rows, best], 0.0).reshape(h, w)
    return fid, depth, np.where(any_hit, margin[rows, best], 0.0).reshape(h, w)


def test_matches_brute_force_random_overlapping_mesh() -> None:
    rng = np.random.default_rng(12345)
    w, h, fx, fy, cx, cy = 64, 48, 55.0, 57.0, 31.3, 23.6
    n = 40
    z = rng.uniform(1.5, 4.0, n)
    centre = np.stack(
        [rng.uniform(-0.7, 0.7, n) * z, rng.uniform(-0.5, 0.5, n) * z, z], axis=1
    )  # some reach off-screen
    offsets = rng.normal(0.0, 0.25, (n, 3, 3)) * z[:, None, None] * np.array([1.0, 1.0, 0.3])
    verts = (centre[:, None, :] + offsets).reshape(-1, 3)
    faces = np.arange(3 * n).reshape(n, 3)  # random vertex order: both windings present
    r = rasterize(verts, faces, fx, fy, cx, cy, w, h)
    ref_fid, ref_depth, _ = brute_force(verts, faces, fx, fy, cx, cy, w, h)

    assert (ref_fid >= 0).mean() > 0.5  # the scene actually covers the image
    assert (ref_fid >= 0).sum() > len(np.unique(ref_fid))  # and has real overlaps
    mismatch = r.face_id != ref_fid
    assert mismatch.mean() < 0.005
    same = ~mismatch & (ref_fid >= 0)
    np.testing.assert_allclose(r.depth_m[same], ref_depth[same], atol=1e-5, rtol=0)
    assert np.all(r.depth_m[ref_fid < 0] == 0)


def test_output_types_and_bary_invariants() -> None:
    verts, faces = uv_sphere(np.array([0.1, -0.05, 3.0]), 0.6, 12, 18)
    r = rasterize(verts.astype(np.float32), faces.astype(np.int32), 100.0, 100.0, 40.0, 30.0, 80, 60)
    assert isinstance(r, Raster)
    assert r.depth_m.shape == (60, 80) and r.depth_m.dtype == np.float32
    assert r.face_id.shape == (60, 80) and r.face_id.dtype == np.int32
    assert r.bary.shape == (60, 80, 3) and r.bary.dtype == np.float32
    m = r.mask
    assert m.any()
    np.testing.assert_allclose(r.bary[m].sum(axis=-1), 1.0, atol=1e-6)
    assert np.all(r.bary[m] >= -1e-6)
    assert np.all(r.bary[~m] == 0) and np.all(r.depth_m[~m] == 0)


# ----------------------------------------------------------------------------------------------
# Planes: exact depth, exact covered set (half-open edge rule)
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("x0", "x1", "y0", "y1"),
    [
        (-0.25, 0.5, -0.125, 0.375),  # edges exactly on pixel centres: u in [10, 40], v in [5, 25]
        (-0.2431, 0.4817, -0.1093, 0.3561),  # generic fractional edges
    ],
)
@pytest.mark.parametrize("flip_winding", [False, True])
def test_fronto_parallel_plane_depth_and_exact_coverage(
    x0: float, x1: float, y0: float, y1: float, flip_winding: bool
) -> None:
    w, h, f, cx, cy, z = 64, 48, 80.0, 20.0, 10.0, 2.0
    verts, faces = quad(x0, x1, y0, y1, z)
    if flip_winding:
        faces = faces[:, ::-1].copy()
    r = rasterize(verts, faces, f, f, cx, cy, w, h)
    u0, u1 = f * x0 / z + cx, f * x1 / z + cx
    v0, v1 = f * y0 / z + cy, f * y1 / z + cy
    vv, uu = np.mgrid[0:h, 0:w]
    # Documented half-open rule for axis-aligned edges: u0 <= u < u1 and v0 <= v < v1.
    expected = (uu >= u0) & (uu < u1) & (vv >= v0) & (vv < v1)
    np.testing.assert_array_equal(r.mask, expected)
    assert np.all(r.depth_m[expected] == np.float32(z))


def test_plane_far_larger_than_screen() -> None:
    # Corners project thousands of pixels off-screen: the slow path for huge boxes must still
    # cover every pixel with the exact depth.
    w, h, f = 160, 120, 150.0
    verts, faces = quad(-50.0, 60.0, -40.0, 45.0, 1.0)
    r = rasterize(verts, faces, f, f, w / 2, h / 2, w, h)
    assert r.mask.all()
    assert np.all(r.depth_m == np.float32(1.0))


def test_tilted_plane_perspective_correct_barycentrics() -> None:
    w, h, fx, fy, cx, cy = 96, 72, 90.0, 95.0, 47.2, 35.9
    # A strongly tilted plane spanning z from ~1.2 m to ~4.5 m, made of two big triangles and a
    # finer grid (so both large and small triangles are exercised).
    n = np.array([0.55, -0.3, -0.78])
    n /= np.linalg.norm(n)
    p0 = np.array([0.1, 0.05, 2.5])
    e1 = np.cross(n, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    corners = np.array([p0 + a * e1 * 1.6 + b * e2 * 1.2 for b in (-1, 1) for a in (-1, 1)])
    for nx, ny in ((1, 1), (7, 5)):
        verts, faces = grid_mesh(corners, nx, ny)
        r = rasterize(verts, faces, fx, fy, cx, cy, w, h)
        m = r.mask
        assert m.sum() > 1000
        pts = interpolate(r, faces, verts)[m].astype(np.float64)  # (N, 3) metres
        vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
        ray = np.stack([(uu[m] - cx) / fx, (vv[m] - cy) / fy, np.ones(m.sum())], axis=1)
        ray /= np.linalg.norm(ray, axis=1, keepdims=True)
        off_ray = pts - np.sum(pts * ray, axis=1, keepdims=True) * ray
        assert np.max(np.linalg.norm(off_ray, axis=1)) < 1e-5
        assert np.max(np.abs((pts - p0) @ n)) < 1e-5
        np.testing.assert_allclose(r.depth_m[m], pts[:, 2], atol=1e-5, rtol=0)
        # Depth must also match the analytic ray/plane intersection.
        t = (p0 @ n) / (ray @ n)
        np.testing.assert_allclose(r.depth_m[m], t * ray[:, 2], atol=1e-5, rtol=0)


# ----------------------------------------------------------------------------------------------
# Watertightness: no cracks, shared edges owned by exactly one triangle
# ----------------------------------------------------------------------------------------------


def test_grid_has_no_cracks_and_single_ownership_with_exact_ties() -> None:
    # Vertices snapped to integer pixel positions (exactly representable projection: u = 32 x),
    # so many pixel centres lie exactly on edges and vertices: the tie rule is fully exercised.
    w, h, f, z = 64, 48, 64.0, 2.0
    nx, ny, cell = 6, 4, 10
    u_c = np.array([2, 2 + nx * cell, 2, 2 + nx * cell], dtype=np.float64)
    v_c = np.array([3, 3, 3 + ny * cell, 3 + ny * cell], dtype=np.float64)
    corners = np.stack([u_c * z / f, v_c * z / f, np.full(4, z)], axis=1)
    rng = np.random.default_rng(7)
    jit_px = rng.integers(-2, 3, ((ny + 1) * (nx + 1), 2)).astype(np.float64)
    jitter = np.concatenate([jit_px * z / f, np.zeros((jit_px.shape[0], 1))], axis=1)
    verts, faces = grid_mesh(corners, nx, ny, jitter)
    vv, uu = np.mgrid[0:h, 0:w]
    expected = (uu >= 2) & (uu < 2 + nx * cell) & (vv >= 3) & (vv < 3 + ny * cell)

    full = rasterize(verts, faces, f, f, 0.0, 0.0, w, h)
    np.testing.assert_array_equal(full.mask, expected)
    # Every edge joins an even and an odd face, so rendering the two halves separately must
    # partition the rectangle: disjoint (no double coverage) and complete (no cracks).
    even = rasterize(verts, faces[0::2], f, f, 0.0, 0.0, w, h).mask
    odd = rasterize(verts, faces[1::2], f, f, 0.0, 0.0, w, h).mask
    assert not np.any(even & odd)
    np.testing.assert_array_equal(even | odd, expected)


def test_tilted_jittered_grid_has_no_holes() -> None:
    w, h, fx, fy, cx, cy = 80, 60, 70.0, 72.0, 39.7, 29.4
    corners = np.array([[-1.2, -0.8, 2.2], [1.1, -0.9, 3.4], [-1.0, 0.9, 2.0], [1.2, 0.8, 3.1]])
    nx, ny = 24, 18
    rng = np.random.default_rng(3)
    # In-plane-ish jitter of interior vertices, well below a cell so no triangle folds over.
    jitter = rng.uniform(-0.015, 0.015, ((ny + 1) * (nx + 1), 3)) * np.array([1.0, 1.0, 0.0])
    verts, faces = grid_mesh(corners, nx, ny, jitter)
    r = rasterize(verts, faces, fx, fy, cx, cy, w, h)

    # Projected boundary: the 4 corners form a convex quadrilateral in the image.
    cu = fx * corners[:, 0] / corners[:, 2] + cx
    cv = fy * corners[:, 1] / corners[:, 2] + cy
    ring = [0, 1, 3, 2]
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    sides = []
    for k in range(4):
        a, b = ring[k], ring[(k + 1) % 4]
        sides.append((cu[b] - cu[a]) * (vv - cv[a]) - (cv[b] - cv[a]) * (uu - cu[a]))
    s = np.stack(sides)
    s *= np.sign(s.sum())  # orientation-independent
    strictly_inside = np.all(s > 1e-6, axis=0)
    assert strictly_inside.sum() > 1500
    assert np.all(r.mask[strictly_inside])  # zero holes
    assert not np.any(r.mask & ~np.all(s >= -1e-6, axis=0))  # nothing outside the boundary
    even = rasterize(verts, faces[0::2], fx, fy, cx, cy, w, h).mask
    odd = rasterize(verts, faces[1::2], fx, fy, cx, cy, w, h).mask
    assert not np.any(even & odd)


def test_sphere_silhouette_is_solid() -> None:
    centre, radius = np.array([0.05, 0.02, 3.0]), 0.8
    verts, faces = uv_sphere(centre, radius, 24, 36)
    w, h, f = 96, 80, 120.0
    r = rasterize(verts, faces, f, f, 47.5, 39.5, w, h)
    m = r.mask
    assert m.sum() > 1000
    assert not np.any(ndimage.binary_fill_holes(m) & ~m)
    # Inscribed polyhedron: visible points lie between the sphere and its tessellation error.
    pts = interpolate(r, faces, verts)[m].astype(np.float64)
    dist = np.linalg.norm(pts - centre, axis=1)
    assert np.all(dist <= radius + 1e-5) and np.all(dist > radius * 0.98)
    # The visible hemisphere faces the camera.
    assert np.all(pts[:, 2] < centre[2] + 0.1 * radius)


# ----------------------------------------------------------------------------------------------
# Occlusion, culling
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("near_first", [False, True])
def test_near_square_occludes_far_square(near_first: bool) -> None:
    w, h, f = 64, 48, 60.0
    v_far, f_far = quad(-1.0, 1.0, -0.8, 0.8, 3.0)
    v_near, f_near = quad(-0.2, 0.3, -0.25, 0.2, 1.0)
    if near_first:
        verts, faces = np.vstack([v_near, v_far]), np.vstack([f_near, f_far + 4])
        near_ids = {0, 1}
    else:
        verts, faces = np.vstack([v_far, v_near]), np.vstack([f_far, f_near + 4])
        near_ids = {2, 3}
    r = rasterize(verts, faces, f, f, 31.5, 23.5, w, h)
    near_only = rasterize(v_near, f_near, f, f, 31.5, 23.5, w, h).mask
    far_only = rasterize(v_far, f_far, f, f, 31.5, 23.5, w, h).mask
    assert near_only.sum() > 100 and np.all(far_only[near_only])
    assert set(np.unique(r.face_id[near_only]).tolist()) <= near_ids
    assert np.all(r.depth_m[near_only] == np.float32(1.0))
    rest = far_only & ~near_only
    assert np.all(r.depth_m[rest] == np.float32(3.0))
    assert not set(np.unique(r.face_id[rest]).tolist()) & near_ids


def test_backface_culling_on_closed_cube() -> None:
    verts, faces = cube(np.array([0.3, -0.2, 3.0]), 0.5)
    args = (70.0, 70.0, 31.5, 23.5, 64, 48)
    both = rasterize(verts, faces, *args)
    culled = rasterize(verts, faces, *args, cull_backfaces=True)
    # On a closed convex mesh the front faces hide the back faces anyway.
    np.testing.assert_array_equal(culled.face_id, both.face_id)
    np.testing.assert_array_equal(culled.depth_m, both.depth_m)
    # A lone triangle wound so its normal points away from the camera is culled.
    away = np.array([[0.0, 0.0, 2.0], [0.5, 0.0, 2.0], [0.0, 0.5, 2.0]])
    tri = np.array([[0, 1, 2]])
    n = np.cross(away[1] - away[0], away[2] - away[0])
    assert n @ away[0] > 0
    assert rasterize(away, tri, *args).mask.any()
    assert not rasterize(away, tri, *args, cull_backfaces=True).mask.any()
    assert rasterize(away, tri[:, ::-1], *args, cull_backfaces=True).mask.any()


# ----------------------------------------------------------------------------------------------
# Empty inputs, near plane, validation
# ----------------------------------------------------------------------------------------------


def _assert_empty(r: Raster, w: int, h: int) -> None:
    assert r.depth_m.shape == (h, w) and r.face_id.shape == (h, w) and r.bary.shape == (h, w, 3)
    assert np.all(r.face_id == -1) and np.all(r.depth_m == 0) and np.all(r.bary == 0)


def test_empty_inputs_return_empty_raster() -> None:
    verts, faces = quad(-1.0, 1.0, -1.0, 1.0, 2.0)
    _assert_empty(rasterize(verts, np.zeros((0, 3), dtype=np.int64), 50.0, 50.0, 16.0, 12.0, 32, 24), 32, 24)
    _assert_empty(
        rasterize(np.zeros((0, 3)), np.zeros((0, 3), np.int64), 50.0, 50.0, 16.0, 12.0, 32, 24), 32, 24
    )
    behind = verts * np.array([1.0, 1.0, -1.0])
    _assert_empty(rasterize(behind, faces, 50.0, 50.0, 16.0, 12.0, 32, 24), 32, 24)
    # Entirely off-screen, and degenerate (zero-area) faces.
    _assert_empty(
        rasterize(verts + np.array([100.0, 0.0, 0.0]), faces, 50.0, 50.0, 16.0, 12.0, 32, 24), 32, 24
    )
    _assert_empty(rasterize(verts, np.array([[0, 0, 1], [1, 1, 1]]), 50.0, 50.0, 16.0, 12.0, 32, 24), 32, 24)
    empty = rasterize(verts, faces[:0], 50.0, 50.0, 16.0, 12.0, 32, 24)
    assert interpolate(empty, faces, verts).shape == (24, 32, 3)
    assert not interpolate(empty, faces, verts).any()


def test_faces_crossing_near_plane_are_dropped() -> None:
    verts = np.array([[0.0, 0.0, 0.01], [0.2, 0.0, 2.0], [0.0, 0.2, 2.0], [0.2, 0.2, 2.0]])
    faces = np.array([[0, 1, 2], [1, 3, 2]])
    r = rasterize(verts, faces, 50.0, 50.0, 16.0, 12.0, 32, 24, near_m=0.05)
    assert set(np.unique(r.face_id).tolist()) == {-1, 1}
    r2 = rasterize(verts, faces, 50.0, 50.0, 16.0, 12.0, 32, 24, near_m=0.005)
    assert 0 in set(np.unique(r2.face_id).tolist())


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"vertices_cam": np.zeros((4, 2))}, "vertices_cam must have shape"),
        ({"vertices_cam": np.zeros(12)}, "vertices_cam must have shape"),
        ({"faces": np.zeros((2, 4), dtype=np.int64)}, "faces must have shape"),
        ({"faces": np.array([[0, 1, 4]])}, "out of range"),
        ({"faces": np.array([[0, -1, 2]])}, "out of range"),
        ({"faces": np.array([[0.0, 1.0, 2.0]])}, "integer"),
        ({"width": 0}, "width"),
        ({"height": 2.5}, "height"),
        ({"fx": -1.0}, "fx"),
        ({"cy": float("nan")}, "cy"),
        ({"near_m": 0.0}, "near_m"),
    ],
)
def test_invalid_inputs_raise_value_error(kwargs: dict[str, object], match: str) -> None:
    verts, faces = quad(-1.0, 1.0, -1.0, 1.0, 2.0)
    args: dict[str, object] = {
        "vertices_cam": verts,
        "faces": faces,
        "fx": 50.0,
        "fy": 50.0,
        "cx": 16.0,
        "cy": 12.0,
        "width": 32,
        "height": 24,
    }
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        rasterize(**args)  # type: ignore[arg-type]


def test_interpolate_validates_and_blends() -> None:
    verts, faces = quad(-1.0, 1.0, -1.0, 1.0, 2.0)
    r = rasterize(verts, faces, 50.0, 50.0, 16.0, 12.0, 32, 24)
    ones = interpolate(r, faces, np.ones(4))
    assert ones.shape == (24, 32, 1)
    np.testing.assert_allclose(ones[r.mask], 1.0, atol=1e-6)
    with pytest.raises(ValueError, match="vertex_attr"):
        interpolate(r, faces, np.ones((4, 2, 2)))
    with pytest.raises(ValueError, match="out of range"):
        interpolate(r, faces, np.ones((3, 2)))
    with pytest.raises(ValueError, match="beyond"):
        interpolate(r, faces[:1], np.ones((4, 2)))
