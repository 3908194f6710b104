"""Skeleton initialization (`skelcomp init`): from geometry alone (skelcomp_core.track.init) and from
2-D keypoints (skelcomp_core.track.keypoints, with the BlazePose model of services/pose2d.py)."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from skelcomp_core.camera import FusedCloud
from skelcomp_core.capture import (
    Capture,
    CaptureWriter,
    load_ground_truth,
    load_initial_skeleton,
    load_skeleton,
)
from skelcomp_core.synth.body import LINK_TABLE
from skelcomp_core.track.geodesic import geodesic_extrema
from skelcomp_core.track.init import (
    InitError,
    InitResult,
    _aim,
    _snap_feet,
    explained,
    initialize,
    surface_cloud,
    template_skeleton,
)
from skelcomp_core.track.keypoints import N_LANDMARKS, Landmarks, initialize_from_landmarks
from tests.conftest import require_cmu


def require_pose_model() -> None:
    """Skip without the pose model, except in CI (scripts/setup.sh installs it there)."""
    from services import pose2d

    if not pose2d.available():
        if os.environ.get("CI"):
            pytest.fail("the pose model (mediapipe) is not installed: scripts/setup.sh installs it")
        pytest.skip("the pose model (mediapipe) is not installed: run scripts/setup.sh")


def _cloud(points: np.ndarray, normals: np.ndarray | None = None) -> FusedCloud:
    p = np.asarray(points, np.float32)
    n = np.tile([0.0, 0.0, 1.0], (len(p), 1)).astype(np.float32) if normals is None else normals
    return FusedCloud(p, np.full((len(p), 3), 128, np.uint8), np.zeros(len(p), np.uint8), n)


@pytest.fixture(scope="module")
def one_frame(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One frame of CMU 01_01 from mid-clip (not a calibration pose), default rig, ti noise."""
    from services.tools.synth import SynthConfig, synthesize

    out = tmp_path_factory.mktemp("init") / "c1"
    synthesize(SynthConfig(motion=str(require_cmu()), out=out, frames=1, start=1000, seed=3), progress=False)
    return out


def test_template_has_the_capture_links_and_stands_at_its_height() -> None:
    sk = template_skeleton(1.8, np.array([0.5, -0.2, 0.0]), heading_rad=np.pi / 2, arms="t")
    assert sk.names == tuple(row[0] for row in LINK_TABLE)
    assert [lk.parent for lk in sk.links] == [sk.names.index(row[1]) if row[1] else -1 for row in LINK_TABLE]
    head = sk.links[sk.index("head")]
    assert head.end_m[2] == pytest.approx(1.8, abs=0.02)
    # Forearms start where the upper arms end: the template is attached.
    for side in "lr":
        up, fore = sk.links[sk.index(f"{side}_upperarm")], sk.links[sk.index(f"{side}_forearm")]
        np.testing.assert_allclose(fore.joint_m, up.end_m, atol=1e-12)
        assert abs(up.axis[2]) < 0.1  # T-pose: horizontal


def test_a_template_explains_its_own_surface() -> None:
    sk = template_skeleton(1.7, np.zeros(3), arms="a")
    pts = surface_cloud(sk, 0.02).points_world.astype(np.float64)
    assert explained(pts, sk, 0.03) > 0.95
    moved = template_skeleton(1.7, np.array([0.3, 0.0, 0.0]), arms="a")
    assert explained(pts, moved, 0.03) < 0.6


def test_feet_go_back_to_the_toes_the_extrema_show() -> None:
    """A template's own surface, its legs knocked off (shins turned 20 degrees, feet 60): the
    geodesic extrema bring the toe tips back, the nearer with the shins re-aimed as well (the
    extremum lies on the foot cylinder's end ring, up to its 5.3 cm radius off the axis)."""
    sk = template_skeleton(1.7, np.zeros(3), arms="a")
    ext = geodesic_extrema(surface_cloud(sk, 0.015).points_world.astype(np.float64), 5)
    T = np.stack([lk.frame() for lk in sk.links])
    names = list(sk.names)
    for side, turn in (("l", 1.0), ("r", -1.0)):
        leg = [names.index(f"{side}_{n}") for n in ("thigh", "shin", "foot")]
        for k, deg in ((1, 20.0), (2, 60.0)):
            a = np.radians(deg) * turn
            Rz = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
            _aim(T, leg, k, T[leg[k], :3, 3].copy(), Rz @ np.array([0.0, 0.5, -0.5]) + T[leg[k], :3, 2])

    def toe_errors(T: np.ndarray) -> np.ndarray:
        i = [names.index(f"{side}_foot") for side in "lr"]
        got = T[i, :3, 3] + T[i, :3, 2] * sk.links[i[0]].length_m
        return np.linalg.norm(got - np.stack([sk.links[j].end_m for j in i]), axis=1)

    knocked = toe_errors(T)
    feet_only = toe_errors(_snap_feet(sk, T, ext, aim_shins=False))
    with_shins = toe_errors(_snap_feet(sk, T, ext, aim_shins=True))
    assert np.all(knocked > 0.2)  # measured 25 cm
    assert np.all(feet_only < 0.15)  # 13 cm: the ankle is still where the knocked shin put it
    assert np.all(with_shins < 0.08)  # 7 cm


def test_refuses_an_empty_cloud_in_one_line() -> None:
    with pytest.raises(InitError, match=r"^no person to initialize: 0 points in the cloud \(need \d+\)$"):
        initialize(_cloud(np.zeros((0, 3))))


def test_refuses_too_few_points() -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(InitError, match="no person to initialize: 500 points"):
        initialize(_cloud(rng.uniform(-0.3, 0.3, (500, 3)) + np.array([0.0, 0.0, 1.0])))


def test_refuses_a_cloud_that_is_no_person() -> None:
    rng = np.random.default_rng(0)
    floor = np.column_stack([rng.uniform(-1.5, 1.5, (5000, 2)), rng.normal(0, 0.005, 5000)])
    with pytest.raises(InitError, match=r"no person to initialize: the cloud is 0\.\d\d m tall"):
        initialize(_cloud(floor))


def _blind(one_frame: Path, tmp_path: Path) -> Capture:
    blind = tmp_path / "blind"
    shutil.copytree(one_frame, blind, ignore=shutil.ignore_patterns("truth"))
    return Capture(blind)


def test_recovers_a_mid_motion_skeleton_without_truth(one_frame: Path, tmp_path: Path) -> None:
    """Init on a copy without truth/; score against the original's truth. The tolerances are what
    the geometric method reaches on this frame (measured 4.8 cm median, 8.2 cm max: docs/init.md)
    with some margin; the issue's targets are 4 and 10 cm."""
    res = initialize(_blind(one_frame, tmp_path).fuse(0, stride=2, normals=True))
    _assert_near_truth(one_frame, res, MEDIAN_TOL_M, MAX_TOL_M)
    assert res.method == "geometry"


def test_keypoints_meet_the_targets_on_a_mid_motion_frame(one_frame: Path, tmp_path: Path) -> None:
    """BlazePose in each cluster's colour image, triangulated: the issue's targets (4 cm median,
    10 cm max, lengths within 10%) on this frame. Measured 2.7 cm and 6.6 cm (docs/init.md)."""
    require_pose_model()
    from services import pose2d

    cap = _blind(one_frame, tmp_path)
    f = cap.frame(0)
    res = pose2d.estimate(
        cap.cameras, list(f.color_rgb), list(f.depth_mm), cap.fuse(0, stride=2, normals=True)
    )
    assert res.method == "keypoints"
    _assert_near_truth(one_frame, res, 0.04, 0.10)
    assert min(res.scores.values()) >= 0  # every landmark's view count
    assert res.scores["l_hip"] >= 4 and res.scores["r_shoulder"] >= 4


def test_two_pose_models_in_two_threads_see_what_one_sees(one_frame: Path) -> None:
    """`skelcomp init` shares a frame's views between two models in two threads (POSE_WORKERS): each
    view's keypoints are those one model finds, view for view, and a missing view sees nothing."""
    require_pose_model()
    from services import pose2d

    images: list[np.ndarray | None] = list(Capture(one_frame).frame(0).color_rgb)
    images[3] = None
    uv1, vis1 = pose2d.detect_views(images, workers=1)
    uv2, vis2 = pose2d.detect_views(images, workers=2)
    assert len(pose2d._detectors) >= 2
    np.testing.assert_allclose(uv2, uv1, atol=1e-6)
    np.testing.assert_allclose(vis2, vis1, atol=1e-6)
    assert not vis2[3].any() and (vis2.max(axis=1)[[0, 1, 2, 4]] > 0.5).all()


def test_landmarks_that_show_no_body_fall_back_to_geometry(one_frame: Path) -> None:
    cloud = Capture(one_frame).fuse(0, stride=2, normals=True)
    nothing = Landmarks(np.zeros((N_LANDMARKS, 3)), np.zeros(N_LANDMARKS, np.int64))
    res = initialize_from_landmarks(cloud, nothing)
    assert res.method == "geometry" and 0.5 < res.confidence <= 1.0
    with pytest.raises(InitError, match="no person to initialize: 0 points"):
        initialize_from_landmarks(_cloud(np.zeros((0, 3))), nothing)


def _assert_near_truth(path: Path, res: InitResult, median_m: float, max_m: float) -> None:
    gt = load_ground_truth(path)
    truth = load_initial_skeleton(path)
    err = []
    for lk in res.skeleton.links:
        for name, p in ((lk.joint_name, lk.joint_m), (lk.end_name, lk.end_m)):
            err.append(np.linalg.norm(p - gt.joints_m[0, gt.joint_names.index(name)]))
    e = np.asarray(err)
    lengths = np.array(
        [a.length_m / b.length_m - 1 for a, b in zip(res.skeleton.links, truth.links, strict=True)]
    )
    assert res.skeleton.names == truth.names
    assert np.median(e) < median_m
    assert np.max(e) < max_m
    assert np.max(np.abs(lengths)) < 0.10
    assert 0.5 < res.confidence <= 1.0


MEDIAN_TOL_M = 0.06
MAX_TOL_M = 0.15


def test_cli_writes_a_skeleton_in_the_truth_format(one_frame: Path, tmp_path: Path) -> None:
    from services.cli import main

    out = tmp_path / "skel.json"
    assert main(["init", str(one_frame), "--out", str(out), "--json"]) == 0
    written = json.loads(out.read_text())
    truth = json.loads((one_frame / "truth" / "initial_skeleton.json").read_text())
    assert [lk["name"] for lk in written["links"]] == [lk["name"] for lk in truth["links"]]
    assert set(written["links"][0]) == set(truth["links"][0])


def test_cli_refuses_an_empty_capture(
    one_frame: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from services.cli import main

    cap = Capture(one_frame)
    empty = tmp_path / "empty"
    w = CaptureWriter(empty, cap.cameras, cap.fps, 1)
    h, wd = cap.cameras[0].intrinsics.height, cap.cameras[0].intrinsics.width
    zeros_d = [np.zeros((h, wd), np.uint16) for _ in cap.cameras]
    zeros_c = [np.zeros((h, wd, 3), np.uint8) for _ in cap.cameras]
    w.write_frame(0, zeros_d, zeros_c)
    w.close()
    assert main(["init", str(empty)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "skelcomp init: error: frame 0: no person to initialize: 0 points in the cloud (need 1500)"
    ]


def test_a_capture_without_truth_tracks_compresses_and_evaluates(
    one_frame: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """No truth/ (a real recording): track, compress and evaluate start from the estimated skeleton
    (`--init auto`, their default there), report no e_t, and `--init truth` is one clear error."""
    from services.cli import main

    blind = tmp_path / "blind"
    shutil.copytree(one_frame, blind, ignore=shutil.ignore_patterns("truth"))

    def run(*args: str) -> dict[str, object]:
        assert main([*args, "--json"]) == 0
        out: dict[str, object] = json.loads(capsys.readouterr().out)
        return out

    t = run("track", str(blind))
    assert t["init"] == "auto" and t["frames"] == 1 and "mean_e_t" not in t
    c = run("compress", str(blind), "-o", str(tmp_path / "s.skc"))
    assert c["init"] == "auto" and c["frames"] == 1 and float(str(c["ratio"])) > 50
    assert main(["track", str(blind), "--init", "truth"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "has no truth/initial_skeleton.json" in err[0] and "--init auto" in err[0]
    # A skeleton file from `skelcomp init --out` is an --init PATH (evaluate takes it, as track and
    # compress do: one `choose_skeleton`); with truth, e_t is scored.
    skel = tmp_path / "skel.json"
    assert main(["init", str(blind), "--out", str(skel)]) == 0
    capsys.readouterr()
    e = run("evaluate", str(blind), "--methods", "skelcomp-100", "--init", str(skel))
    assert e["init"] == str(skel)
    t2 = run("track", str(one_frame), "--init", str(skel))
    assert t2["init"] == str(skel) and "mean_e_t" in t2
    assert run("track", str(one_frame))["init"] == "truth"
    assert "mean_e_t" in run("track", str(one_frame), "--no-denoise")  # the clouds as fused


def test_the_track_ablation_flags_reach_the_tracker() -> None:
    from services.tools.track import run_from_flags

    cfg = run_from_flags(5, 0.2, True, True, True, True).tracker
    assert not cfg.global_fit.enabled and not cfg.articulation and not cfg.matching.clustered_kdtree
    assert not cfg.denoise.enabled and cfg.model.fraction == 0.2
    assert run_from_flags(None, 0.15, False, False, False).tracker.denoise.enabled  # on by default


def test_init_over_several_frames_takes_their_median_back_at_frame_0(
    capture_30, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:  # type: ignore[no-untyped-def]
    """`skelcomp init` by default estimates frames 0, 3, ..., 15 and carries each link's joint and
    end back to frame 0 by the tracked motion (track/refine.py): the result still meets the targets
    at frame 0, moved off frame 0's own estimate by less than that estimate's error."""
    require_pose_model()
    from services.cli import main
    from services.tools.init import init_capture

    _, cap = capture_30
    src = cap.path
    blind = tmp_path / "blind"
    shutil.copytree(src, blind, ignore=shutil.ignore_patterns("truth"))
    out = tmp_path / "skel.json"
    assert main(["init", str(blind), "--out", str(out), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["frames"] == 6 and s["frames_used"] == 6 and s["method"] == "keypoints"
    one, _ = init_capture(Capture(blind), frames=1, method="keypoints")
    assert one.frames_used == 1
    six = load_skeleton(out)
    res = InitResult(six, s["confidence"], s["height_m"], s["heading_deg"], {}, "keypoints")
    _assert_near_truth(src, res, 0.04, 0.10)
    moved = [
        np.linalg.norm(a.joint_m - b.joint_m) for a, b in zip(six.links, one.skeleton.links, strict=True)
    ]
    assert 0.001 < float(np.median(moved)) < 0.03
    # --frames 1 is frame 0's estimate alone.
    assert main(["init", str(blind), "--frames", "1", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["frames_used"] == 1
