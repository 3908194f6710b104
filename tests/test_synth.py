"""Acceptance of `skelcomp synth` on a real CMU clip, and the capture format."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from skelcomp_core.capture import Capture, CaptureError, load_ground_truth, load_initial_skeleton
from skelcomp_core.synth.noise import NOISE_LEVELS
from skelcomp_core.synth.scene import posed_vertices


def _surface_samples(v: np.ndarray, faces: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    a, b, c = v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    f = rng.choice(len(faces), n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    return (1 - s)[:, None] * a[f] + (s * (1 - r2))[:, None] * b[f] + (s * r2)[:, None] * c[f]


def test_capture_has_default_rig(capture_30) -> None:  # type: ignore[no-untyped-def]
    cfg, cap = capture_30
    assert len(cap.cameras) == 10 and cap.frame_count == 30 and cap.fps == 15.0
    for cam in cap.cameras:
        assert (cam.intrinsics.width, cam.intrinsics.height) == (640, 480)
        assert cam.intrinsics.fx == pytest.approx(525.0)
    f = cap.frame(0)
    assert f.depth_mm[0].shape == (480, 640) and f.depth_mm[0].dtype == np.uint16
    assert f.color_rgb[0].shape == (480, 640, 3) and f.color_rgb[0].dtype == np.uint8
    # Only the subject is foreground: colour is black wherever depth is empty and the image border is empty.
    for d, c in zip(f.depth_mm, f.color_rgb, strict=True):
        assert np.count_nonzero(d) > 2000
        assert not c[d == 0].any() or np.count_nonzero(c[d == 0].any(axis=1)) < 0.5 * np.count_nonzero(d == 0)
        assert not d[0].any() and not d[-1].any()
    assert (cfg.out / "preview.png").stat().st_size > 10_000


def test_fused_cloud_lies_on_the_body(capture_30) -> None:  # type: ignore[no-untyped-def]
    """Median distance of fused frame-0 points to the rendered mesh is at most the noise level."""
    from services.tools.synth import build_scene

    cfg, cap = capture_30
    scene, _ = build_scene(cfg)
    mesh = _surface_samples(posed_vertices(scene, 0), scene.body.faces, 400_000)
    cloud = cap.fuse(0)
    dist, _ = cKDTree(mesh).query(cloud.points_world)
    z = np.concatenate([d[d > 0] for d in cap.frame(0).depth_mm]) / 1000.0
    noise_level = NOISE_LEVELS["ti"].depth_k_per_m * float(np.median(z)) ** 2
    assert 0.0 < np.median(dist) <= noise_level
    # Overlapping views see the same surface: most of the body is seen by 2+ clusters.
    tree = cKDTree(cloud.points_world)
    pairs = tree.query_ball_point(mesh[::40], 0.02)
    seen_by = np.array([len(set(cloud.cluster[p].tolist())) for p in pairs])
    assert np.mean(seen_by >= 2) > 0.5


def test_ground_truth_joints_inside_cloud(capture_30) -> None:  # type: ignore[no-untyped-def]
    cfg, cap = capture_30
    gt = load_ground_truth(cfg.out)
    assert gt.joints_m.shape == (30, len(gt.joint_names), 3)
    for i in (0, 15, 29):
        pts = cap.fuse(i).points_world
        lo, hi = pts.min(0), pts.max(0)
        assert np.all(gt.joints_m[i] >= lo - 1e-3) and np.all(gt.joints_m[i] <= hi + 1e-3), i
    skel = load_initial_skeleton(cfg.out)
    assert len(skel) == 15
    # The initial skeleton is the frame-0 truth.
    for lk in skel.links:
        np.testing.assert_allclose(lk.joint_m, gt.joints_m[0, gt.joint_names.index(lk.joint_name)], atol=1e-5)
    np.testing.assert_allclose(gt.link_poses[0, :, :3, 3], [lk.joint_m for lk in skel.links], atol=1e-5)


def test_inspect_json_matches_synth_summary(capture_30) -> None:  # type: ignore[no-untyped-def]
    cfg, _ = capture_30
    r = subprocess.run(
        [sys.executable, "-m", "services.cli", "inspect", str(cfg.out), "--json"],
        capture_output=True,
        text=True,
        check=True,
    )
    s = json.loads(r.stdout)
    for k in ("clusters", "width", "height", "frames", "fps", "valid_points_median", "raw_bytes_per_frame"):
        assert k in s
    assert (s["clusters"], s["width"], s["height"], s["frames"], s["fps"]) == (10, 640, 480, 30, 15.0)
    assert s["raw_bytes_per_frame"] == 10 * 640 * 480 * 5
    assert s["valid_points_median"] > 20_000


def test_capture_reader_rejects_incomplete_and_wrong_files(tmp_path: Path, capture_30) -> None:  # type: ignore[no-untyped-def]
    cfg, _ = capture_30
    with pytest.raises(CaptureError, match="not a capture directory"):
        Capture(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CaptureError, match=r"no capture\.json"):
        Capture(tmp_path / "empty")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "capture.json").write_text("{not json")
    with pytest.raises(CaptureError, match="cannot read JSON"):
        Capture(bad)
    (bad / "capture.json").write_text(json.dumps({"format": "skelcomp-capture", "version": 99}))
    with pytest.raises(CaptureError, match="version 99"):
        Capture(bad)
    # A capture whose arrays disagree with its metadata.
    meta = json.loads((cfg.out / "capture.json").read_text())
    meta["frame_count"] = 31
    (bad / "capture.json").write_text(json.dumps(meta))
    (bad / "clusters").symlink_to(cfg.out / "clusters")
    with pytest.raises(CaptureError, match="expected"):
        Capture(bad)


def test_prefetch_reads_ahead_without_changing_a_frame(capture_30) -> None:  # type: ignore[no-untyped-def]
    """`Capture.prefetch` (the replay's read-ahead) takes any count, even past the end, and the
    frames read afterwards are the same bytes."""
    _, cap = capture_30
    f = cap.frame(3)
    before = [np.array(a) for a in (*f.depth_mm, *f.color_rgb)]
    for n in (0, 5, None, 10**6):
        cap.prefetch(n)
    f = cap.frame(3)
    after = [*f.depth_mm, *f.color_rgb]
    assert len(after) == 2 * len(cap.cameras)
    for a, b in zip(before, after, strict=True):
        np.testing.assert_array_equal(a, b)


def test_deepmimic_dance_with_skirt(tmp_path: Path) -> None:
    """The second motion format and the loose garment, end to end on a small rig."""
    import importlib.util

    from services.tools.synth import SynthConfig, synthesize

    if importlib.util.find_spec("pybullet_data") is None:
        pytest.skip("pybullet_data not installed (the 'deepmimic' extra; make test installs it)")
    cfg = SynthConfig(
        motion="deepmimic:dance_a",
        out=tmp_path / "d",
        frames=3,
        clusters=4,
        width=160,
        height=120,
        garment="skirt",
        jobs=1,
    )
    cap = synthesize(cfg, progress=False)
    assert cap.frame_count == 3 and len(cap.cameras) == 4
    assert cap.meta["source"]["garment"] == "skirt"
    gt = load_ground_truth(cfg.out)
    pts = cap.fuse(1).points_world
    # Feet on the floor, head at a standing person's height, joints inside the cloud.
    assert pts[:, 2].min() < 0.1 and 1.2 < pts[:, 2].max() < 2.0
    assert np.all(gt.joints_m[1] >= pts.min(0) - 0.02) and np.all(gt.joints_m[1] <= pts.max(0) + 0.02)


def test_biovision_boxing_clip_synthesizes(tmp_path: Path) -> None:
    """A Biovision-named BVH (Hips, LeftHip, LeftCollar ...; root ZXY, centimetres) end to end."""
    from services.tools.synth import SynthConfig, synthesize
    from tests.conftest import BVH_DIR

    boxing = BVH_DIR / "Boxing_Toes.bvh"
    if not boxing.exists():
        pytest.skip("assimp's BVH test models not installed (apt-get install assimp-testmodels)")
    cfg = SynthConfig(
        motion=str(boxing), out=tmp_path / "b", frames=8, clusters=4, width=160, height=120, jobs=1
    )
    cap = synthesize(cfg, progress=False)
    assert cap.frame_count == 8 and len(cap.cameras) == 4
    assert cap.meta["source"]["joint_map"] == "names (Biovision)"
    gt = load_ground_truth(cfg.out)
    names = list(gt.joint_names)
    head = gt.joints_m[:, names.index("head_top"), 2]
    feet = gt.joints_m[:, [names.index(n) for n in ("l_toe_tip", "r_toe_tip", "LeftFoot", "RightFoot")], 2]
    assert np.all((head > 1.5) & (head < 2.0)) and 0.0 <= feet.min() < 0.05
    pts = cap.fuse(4).points_world
    assert pts[:, 2].min() < 0.1 and 1.5 < pts[:, 2].max() < 2.0


def test_non_humanoid_clip_is_one_line_and_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from services.cli import main

    chain = tmp_path / "chain.bvh"
    chain.write_text(
        "HIERARCHY\nROOT Base\n{\n OFFSET 0 0 0\n CHANNELS 6 Xposition Yposition Zposition "
        "Zrotation Xrotation Yrotation\n JOINT Arm\n {\n  OFFSET 10 0 0\n  CHANNELS 3 Zrotation Xrotation "
        "Yrotation\n  End Site\n  {\n   OFFSET 10 0 0\n  }\n }\n}\nMOTION\nFrames: 2\nFrame Time: 0.1\n"
        + "0 0 0 0 0 0 0 0 0\n"
        * 2
    )
    rc = main(["synth", "--motion", str(chain), "--out", str(tmp_path / "out"), "--frames", "1"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1
    assert err.startswith(f"skelcomp synth: error: {chain}: not a humanoid skeleton: only one chain reaches")
    assert not (tmp_path / "out").exists()
