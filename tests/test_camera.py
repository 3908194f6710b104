from __future__ import annotations

import numpy as np
import pytest

from skelcomp_core.camera import Camera, Fuser, Intrinsics, PixelRays, invert_transform, look_at, project
from skelcomp_core.synth.rig import RigConfig, make_ring_rig

INTR = Intrinsics(525.0, 525.0, 319.5, 239.5, 640, 480)


def test_project_backproject_round_trip() -> None:
    rng = np.random.default_rng(0)
    depth = np.zeros((480, 640), np.uint16)
    ys, xs = rng.integers(0, 480, 500), rng.integers(0, 640, 500)
    depth[ys, xs] = rng.integers(500, 6000, 500)
    pts, flat = PixelRays(INTR).backproject(depth)
    assert len(pts) == np.count_nonzero(depth)
    uv, z = project(pts.astype(np.float64), INTR)
    # Back-projected points land exactly on their pixel centres at their measured depth.
    np.testing.assert_allclose(uv[:, 0], flat % 640, atol=1e-3)
    np.testing.assert_allclose(uv[:, 1], flat // 640, atol=1e-3)
    np.testing.assert_allclose(z, depth.reshape(-1)[flat] * 1e-3, rtol=1e-6)


def test_backproject_stride_keeps_subgrid_only() -> None:
    depth = np.full((480, 640), 2000, np.uint16)
    pts, flat = PixelRays(INTR).backproject(depth, stride=4)
    assert len(pts) == 120 * 160
    assert np.all((flat % 640) % 4 == 0) and np.all((flat // 640) % 4 == 0)


def test_look_at_points_optical_axis_at_target() -> None:
    eye, target = np.array([3.0, 1.0, 2.0]), np.array([0.0, 0.0, 1.0])
    T = look_at(eye, target)
    p_cam = invert_transform(T) @ np.append(target, 1.0)
    assert p_cam[0] == pytest.approx(0, abs=1e-12) and p_cam[1] == pytest.approx(0, abs=1e-12)
    assert p_cam[2] == pytest.approx(np.linalg.norm(eye - target))
    # Image "up" (-y in the camera) points to world +z.
    assert (T[:3, :3] @ np.array([0.0, -1.0, 0.0]))[2] > 0


def test_fuse_world_points_through_calibration() -> None:
    cams = make_ring_rig(RigConfig(clusters=3, width=64, height=48))
    # A world point seen by every camera lands at the same world position after fusion.
    target = np.array([0.05, -0.02, 0.9])
    depths, colors = [], []
    for cam in cams:
        p = invert_transform(cam.T_world_camera) @ np.append(target, 1.0)
        uv, z = project(p[None, :3], cam.intrinsics)
        u, v = np.rint(uv[0]).astype(int)
        d = np.zeros((48, 64), np.uint16)
        # Put the depth that makes the pixel centre's ray hit the target plane z.
        d[v, u] = round(z[0] * 1000)
        depths.append(d)
        colors.append(np.full((48, 64, 3), 7, np.uint8))
    cloud = Fuser(cams).fuse(depths, colors)
    assert len(cloud) == 3 and set(cloud.cluster.tolist()) == {0, 1, 2}
    # Off by at most half a pixel at ~3 m with f = 52.5 px: 3 m * 0.5 / 52.5 ~ 3 cm.
    assert np.max(np.linalg.norm(cloud.points_world - target, axis=1)) < 0.04
    assert np.all(cloud.colors == 7)


def test_fuse_skips_missing_cluster_and_rejects_wrong_count() -> None:
    cams = make_ring_rig(RigConfig(clusters=2, width=32, height=24))
    d = np.full((24, 32), 3000, np.uint16)
    c = np.zeros((24, 32, 3), np.uint8)
    cloud = Fuser(cams).fuse([d, None], [c, None])
    assert len(cloud) == 32 * 24 and np.all(cloud.cluster == 0)
    with pytest.raises(ValueError, match="expected 2 clusters"):
        Fuser(cams).fuse([d], [c])


def test_camera_rejects_bad_pose() -> None:
    with pytest.raises(ValueError, match="rotation"):
        Camera("x", INTR, np.diag([1.0, 1.0, -1.0, 1.0]))
    with pytest.raises(ValueError, match="positive"):
        Intrinsics(0.0, 1.0, 0, 0, 10, 10)


def test_default_rig_is_a_ring_looking_at_the_subject() -> None:
    cams = make_ring_rig(RigConfig())
    assert len(cams) == 10
    pos = np.array([c.T_world_camera[:3, 3] for c in cams])
    r = np.hypot(pos[:, 0], pos[:, 1])
    assert np.all((r >= 2.5) & (r <= 3.5))
    assert pos[:, 2].max() - pos[:, 2].min() > 1.0  # varied heights
    for c in cams:
        p = invert_transform(c.T_world_camera) @ np.array([0.0, 0.0, 0.95, 1.0])
        uv, _ = project(p[None, :3], c.intrinsics)
        assert np.allclose(uv[0], [319.5, 239.5], atol=1e-6)


def test_normals_from_depth_of_a_tilted_plane() -> None:
    """Normals estimated from a depth image of a plane equal the plane normal, facing the camera."""
    rays = PixelRays(INTR)
    n_true = np.array([0.3, -0.2, -1.0]) / np.linalg.norm([0.3, -0.2, -1.0])
    # Plane n.x = d through (0, 0, 3): z along each pixel ray where it meets the plane.
    d = n_true @ np.array([0.0, 0.0, 3.0])
    denom = n_true[0] * rays.x_over_z + n_true[1] * rays.y_over_z + n_true[2]
    depth = np.rint(1000.0 * d / denom).astype(np.uint16)
    depth[:, :100] = 0  # a hole: normals next to it fall back to one side
    pts, flat = rays.backproject(depth, stride=4)
    n = rays.normals(depth, flat, step=3)
    assert np.all(np.abs(np.linalg.norm(n, axis=1) - 1) < 1e-5)
    # 1 mm depth quantization over a 3-pixel baseline (~1.7 cm at 3 m) allows a few degrees.
    assert np.all(n @ n_true > np.cos(np.deg2rad(5.0)))
    assert np.median(n @ n_true) > np.cos(np.deg2rad(1.0))
    assert np.all(np.sum(n * pts, axis=1) < 0)  # towards the camera


@pytest.mark.parametrize(("stride", "normals"), [(4, True), (2, False), (1, True), (3, True)])
def test_compiled_fusion_equals_the_numpy_reference(stride: int, normals: bool) -> None:
    """Noisy depth with holes and depth jumps (the one-sided and camera-facing normal cases): the
    same points, colours and clusters, normals to float32 rounding; a missing cluster is skipped."""
    cams = make_ring_rig(RigConfig(clusters=3, width=80, height=60))
    rng = np.random.default_rng(stride)
    depths: list[np.ndarray | None] = []
    colors: list[np.ndarray | None] = []
    for _ in cams:
        d = (2500 + 300 * np.sin(np.arange(80) / 9.0)[None, :] + rng.normal(0, 8, (60, 80))).astype(np.uint16)
        d[rng.random((60, 80)) < 0.2] = 0  # holes
        d[20:40, 30:50] += 400  # a depth jump
        depths.append(d)
        colors.append(rng.integers(0, 256, (60, 80, 3), dtype=np.uint8))
    depths[1], colors[1] = None, None
    a = Fuser(cams).fuse(depths, colors, stride, normals)
    b = Fuser(cams, compiled=False).fuse(depths, colors, stride, normals)
    assert len(a) == len(b) > 0 and set(a.cluster.tolist()) == {0, 2}
    np.testing.assert_allclose(a.points_world, b.points_world, atol=2e-6)
    np.testing.assert_array_equal(a.colors, b.colors)
    np.testing.assert_array_equal(a.cluster, b.cluster)
    if normals:
        assert a.normals_world is not None and b.normals_world is not None
        np.testing.assert_allclose(a.normals_world, b.normals_world, atol=2e-6)
    else:
        assert a.normals_world is None


def test_fusion_rejects_images_that_do_not_fit_the_calibration() -> None:
    cams = make_ring_rig(RigConfig(clusters=1, width=32, height=24))
    with pytest.raises(ValueError, match="calibration says"):
        Fuser(cams).fuse([np.zeros((24, 30), np.uint16)], [np.zeros((24, 30, 3), np.uint8)])


def test_fuse_pair_is_both_fusions_in_one_pass() -> None:
    cams = make_ring_rig(RigConfig(clusters=2, width=64, height=48))
    rng = np.random.default_rng(5)
    depths = [(2000 + rng.normal(0, 30, (48, 64))).astype(np.uint16) for _ in cams]
    for d in depths:
        d[rng.random(d.shape) < 0.3] = 0
    colors = [rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for _ in cams]
    fuser = Fuser(cams)
    cloud, dense = fuser.fuse_pair(depths, colors, 4, 2)  # type: ignore[arg-type]
    ref_cloud = fuser.fuse(depths, colors, 4, normals=True)  # type: ignore[arg-type]
    ref_dense = fuser.fuse(depths, colors, 2)  # type: ignore[arg-type]
    for a, b in ((cloud, ref_cloud), (dense, ref_dense)):
        np.testing.assert_array_equal(a.points_world, b.points_world)
        np.testing.assert_array_equal(a.colors, b.colors)
        np.testing.assert_array_equal(a.cluster, b.cluster)
    assert cloud.normals_world is not None and ref_cloud.normals_world is not None
    np.testing.assert_array_equal(cloud.normals_world, ref_cloud.normals_world)
    assert dense.normals_world is None and len(dense) > 3 * len(cloud)
