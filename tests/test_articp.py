"""ARTICP: recover known articulated motion, keep joints attached, degrade cleanly."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from skelcomp_core.camera import FusedCloud
from skelcomp_core.metrics import bounding_ball, normalized_joint_error
from skelcomp_core.synth.body import (
    TRACKED_POINT_NAMES,
    initial_skeleton,
    skin,
    tracked_points,
    vertex_normals,
)
from skelcomp_core.synth.texture import albedo
from skelcomp_core.track.articp import Tracker
from skelcomp_core.track.config import (
    DenoiseConfig,
    GlobalFitConfig,
    HypothesisConfig,
    JointConfig,
    MatchingConfig,
    ModelConfig,
    TrackerConfig,
)
from tests.conftest import require_cmu


def _cloud(scene, frame: int, keep: float, rng: np.random.Generator) -> FusedCloud:  # type: ignore[no-untyped-def]
    """The skinned body's vertices at a frame, with normals and colours, keeping a random share."""
    v = skin(scene.body, scene.motion.rotations[frame], scene.motion.joints[frame])
    n = vertex_normals(v, scene.body.faces)
    col = (255 * albedo(scene.body.region, scene.body.rest_vertices)).astype(np.uint8)
    k = rng.random(len(v)) < keep
    return FusedCloud(v[k].astype(np.float32), col[k], np.zeros(k.sum(), np.uint8), n[k].astype(np.float32))


@pytest.fixture(scope="module")
def walk():  # type: ignore[no-untyped-def]
    from services.tools.synth import SynthConfig, build_scene

    cfg = SynthConfig(motion=str(require_cmu()), out=Path("unused"), frames=8, noise="none")
    scene, _ = build_scene(cfg)
    return scene


@pytest.mark.slow  # about 50 s
def test_recovers_known_articulated_motion_with_75_percent_dropped(walk) -> None:  # type: ignore[no-untyped-def]
    """Real CMU motion skinned onto the body; each frame keeps a fresh random 25% of the points, so
    no point has its exact correspondence (as in the paper). Joints within 3 cm mean, 8 cm worst."""
    rng = np.random.default_rng(0)
    skel = initial_skeleton(walk.body, walk.motion, 0)
    tracker = Tracker(skel, _cloud(walk, 0, 1.0, rng), TrackerConfig(model=ModelConfig(fraction=0.5)))
    names = list(TRACKED_POINT_NAMES)
    idx = [names.index(n) for n in tracker.point_names]
    for f in range(1, walk.motion.frame_count):
        res = tracker.track(_cloud(walk, f, 0.25, rng))
        assert not res.degraded
        pts = tracked_points(walk.body, walk.motion, f)
        truth = np.array([pts[n] for n in names])[idx]
        err = np.linalg.norm(res.points_m - truth, axis=1)
        assert err.mean() < 0.03 and err.max() < 0.08, (f, err.mean(), err.max())
    start = np.array([tracked_points(walk.body, walk.motion, 0)[n] for n in names])[idx]
    end = np.array([tracked_points(walk.body, walk.motion, walk.motion.frame_count - 1)[n] for n in names])[
        idx
    ]
    assert np.max(np.linalg.norm(end - start, axis=1)) > 0.05  # the test really moves


@pytest.mark.parametrize("slack_m", [0.05, 0.002])
def test_joints_stay_attached_under_articulation(walk, slack_m: float) -> None:  # type: ignore[no-untyped-def]
    """Every joint sits where its parent pins it, but a sliding shoulder's (`joints.slack_m`): that
    one is at most its slack away, and with a slack of 2 mm (less than the data ask for) it is held
    at exactly the slack."""
    rng = np.random.default_rng(1)
    skel = initial_skeleton(walk.body, walk.motion, 0)
    slack = {"l_upperarm": slack_m, "r_upperarm": slack_m}
    cfg = TrackerConfig(joints=JointConfig(slack_m=tuple(slack.items())))
    tracker = Tracker(skel, _cloud(walk, 0, 1.0, rng), cfg)
    slid = []
    for f in (2, 4, 6):
        T = tracker.track(_cloud(walk, f, 0.25, rng)).T_world_link
        for i, lk in enumerate(skel.links):
            if lk.parent < 0:
                continue
            attach = T[lk.parent, :3, :3] @ tracker.joint_in_parent[i] + T[lk.parent, :3, 3]
            if lk.name in slack:
                gap = float(np.linalg.norm(T[i, :3, 3] - attach))
                assert gap <= slack_m + 1e-9, (f, lk.name, gap)
                slid.append(gap)
            else:
                np.testing.assert_allclose(T[i, :3, 3], attach, atol=1e-9)
    assert max(slid) > 1e-4  # the shoulders did slide: they are fitted free
    if slack_m < 0.01:
        np.testing.assert_allclose(slid, slack_m, atol=1e-9)  # the data pull them past 2 mm


def test_ablations_run_and_free_links_may_detach(walk) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(2)
    skel = initial_skeleton(walk.body, walk.motion, 0)
    first = _cloud(walk, 0, 1.0, rng)
    cfg = TrackerConfig(
        articulation=False,
        global_fit=GlobalFitConfig(enabled=False),
        matching=MatchingConfig(clustered_kdtree=False),
    )
    tracker = Tracker(skel, first, cfg)
    res = tracker.track(_cloud(walk, 3, 0.25, rng))
    assert not res.degraded and np.all(np.isfinite(res.T_world_link))
    gaps = [
        np.linalg.norm(
            res.T_world_link[i, :3, 3]
            - (
                res.T_world_link[lk.parent, :3, :3] @ tracker.joint_in_parent[i]
                + res.T_world_link[lk.parent, :3, 3]
            )
        )
        for i, lk in enumerate(skel.links)
        if lk.parent >= 0
    ]
    assert max(gaps) > 1e-6  # nothing pins a free link to its parent


def test_too_few_points_holds_pose_and_flags(walk) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(3)
    skel = initial_skeleton(walk.body, walk.motion, 0)
    tracker = Tracker(skel, _cloud(walk, 0, 1.0, rng), TrackerConfig())
    before = tracker.track(_cloud(walk, 1, 0.25, rng)).T_world_link
    sparse = _cloud(walk, 2, 0.005, rng)
    res = tracker.track(sparse)
    assert res.degraded and "input points" in res.reason
    np.testing.assert_array_equal(res.T_world_link, before)
    empty = FusedCloud(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), np.zeros(0, np.uint8))
    assert tracker.track(empty).degraded


def test_missing_cluster_is_fitted_and_flagged(walk) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(4)
    skel = initial_skeleton(walk.body, walk.motion, 0)
    tracker = Tracker(skel, _cloud(walk, 0, 1.0, rng), TrackerConfig())
    res = tracker.track(_cloud(walk, 1, 0.25, rng), missing_clusters=("c03",))
    assert res.degraded and "c03" in res.reason
    assert np.all(np.isfinite(res.T_world_link))


def test_first_cloud_without_normals_is_rejected(walk) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(5)
    c = _cloud(walk, 0, 1.0, rng)
    skel = initial_skeleton(walk.body, walk.motion, 0)
    with pytest.raises(ValueError, match="normals"):
        Tracker(skel, replace(c, normals_world=None))


def test_bounding_ball_and_e_t() -> None:
    rng = np.random.default_rng(6)
    d = rng.standard_normal((5000, 3))
    pts = 0.8 * d / np.linalg.norm(d, axis=1, keepdims=True) + [1.0, 2.0, 3.0]
    c, r = bounding_ball(pts)
    assert r == pytest.approx(0.8, rel=0.02)
    np.testing.assert_allclose(c, [1.0, 2.0, 3.0], atol=0.02)
    truth = rng.standard_normal((20, 3))
    est = truth + np.array([0.03, 0.0, 0.04])  # every joint 5 cm off
    assert normalized_joint_error(est, truth, 1.0) == pytest.approx(0.05)
    assert normalized_joint_error(truth, truth, 1.0) == 0.0


def test_config_rejects_nonsense() -> None:
    with pytest.raises(ValueError, match="prediction"):
        TrackerConfig(prediction="psychic")
    with pytest.raises(ValueError, match=r"model\.fraction"):
        ModelConfig(fraction=0.0)
    with pytest.raises(ValueError, match="min_link_points"):
        ModelConfig(min_link_points=200, max_link_points=100)
    with pytest.raises(ValueError, match=r"matching\.candidates"):
        MatchingConfig(candidates=0)
    with pytest.raises(ValueError, match=r"matching\.coarse_stride"):
        MatchingConfig(coarse_stride=0)
    with pytest.raises(ValueError, match=r"hypotheses\.patience"):
        HypothesisConfig(patience=0)
    with pytest.raises(ValueError, match=r"hypotheses\.tau_m"):
        HypothesisConfig(tau_m=-0.01)
    with pytest.raises(ValueError, match="link_max_iterations"):
        TrackerConfig(link_max_iterations=(("l_hand", 0),))
    with pytest.raises(ValueError, match=r"global_fit\.restarts"):
        GlobalFitConfig(restarts=("rest", "somewhere"))
    with pytest.raises(ValueError, match=r"global_fit\.aim_share"):
        GlobalFitConfig(aim_share=0.0)
    with pytest.raises(ValueError, match=r"global_fit\.threshold"):
        GlobalFitConfig(threshold=0.0)
    with pytest.raises(ValueError, match=r"joints\.slack_m"):
        JointConfig(slack_m=(("l_upperarm", -0.01),))
    with pytest.raises(ValueError, match=r"denoise\.min_neighbours"):
        DenoiseConfig(neighbours=4, min_neighbours=6)
    with pytest.raises(ValueError, match=r"denoise\.radius_m"):
        DenoiseConfig(radius_m=0.0)


def test_the_prediction_follows_the_cloud_not_a_cluster_that_went_missing(walk) -> None:  # type: ignore[no-untyped-def]
    """centroid_shift compares the clusters both clouds have: the body moved 5 cm in x and one of
    four clusters (the side facing +x) is missing from the new cloud; the whole cloud's centroid
    moved a centimetre less, the shift is the body's."""
    rng = np.random.default_rng(8)
    skel = initial_skeleton(walk.body, walk.motion, 0)
    c0 = _cloud(walk, 0, 1.0, rng)
    # Four "clusters" by the side each point faces.
    quad = (np.degrees(np.arctan2(c0.normals_world[:, 1], c0.normals_world[:, 0])) + 45) // 90 % 4
    c0 = replace(c0, cluster=quad.astype(np.uint8))
    tracker = Tracker(skel, c0, TrackerConfig())
    assert tracker.centroid_shift(c0) is None  # the first cloud: nothing to compare with
    moved = replace(c0, points_world=c0.points_world + np.float32([0.05, 0.0, 0.0]))
    keep = moved.cluster != 0
    part = FusedCloud(
        moved.points_world[keep], moved.colors[keep], moved.cluster[keep], moved.normals_world[keep]
    )
    whole = part.points_world.mean(axis=0) - c0.points_world.mean(axis=0)
    assert np.linalg.norm(whole - [0.05, 0.0, 0.0]) > 0.008  # the plain centroid's shift is off
    np.testing.assert_allclose(tracker.centroid_shift(part), [0.05, 0.0, 0.0], atol=1e-6)
    sums, counts = part.cluster_sums()
    np.testing.assert_array_equal(counts, np.bincount(part.cluster, minlength=256))
    ref = np.stack([np.bincount(part.cluster, part.points_world[:, k], 256) for k in range(3)], axis=1)
    np.testing.assert_allclose(sums, ref, rtol=1e-12)


def test_restart_tracks_on_from_the_initial_pose(walk) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(9)
    skel = initial_skeleton(walk.body, walk.motion, 0)
    c0 = _cloud(walk, 0, 1.0, rng)
    tracker = Tracker(skel, c0, TrackerConfig())
    T0 = tracker.poses
    tracker.track(_cloud(walk, 4, 0.3, rng))
    assert not np.allclose(tracker.poses, T0) and tracker.frames == 1
    tracker.restart()
    np.testing.assert_array_equal(tracker.poses, T0)
    assert tracker.frames == 0 and tracker.centroid_shift(c0) is None


def test_config_naming_a_link_the_skeleton_lacks_is_rejected(walk) -> None:  # type: ignore[no-untyped-def]
    skel = initial_skeleton(walk.body, walk.motion, 0)
    cloud = _cloud(walk, 0, 1.0, np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"hypotheses\.links names links the skeleton lacks: l_forarm"):
        Tracker(skel, cloud, TrackerConfig(hypotheses=HypothesisConfig(links=("l_forarm",))))
    with pytest.raises(ValueError, match="link_max_iterations"):
        Tracker(skel, cloud, TrackerConfig(link_max_iterations=(("tail", 3),)))
    with pytest.raises(ValueError, match=r"global_fit\.aim_links names links the skeleton lacks: l_upperam"):
        Tracker(skel, cloud, TrackerConfig(global_fit=GlobalFitConfig(aim_links=("l_upperam",))))


def test_iteration_caps_hold_and_uncapped_links_iterate_longer(walk) -> None:  # type: ignore[no-untyped-def]
    """The hands stop at their cap (5 updates a frame; global fitting never refits them); the
    other links are not capped by it."""
    rng = np.random.default_rng(0)
    skel = initial_skeleton(walk.body, walk.motion, 0)
    tracker = Tracker(skel, _cloud(walk, 0, 1.0, rng), TrackerConfig())
    names = [lk.name for lk in skel.links]
    hands = [names.index("l_hand"), names.index("r_hand")]
    its = np.array(
        [tracker.track(_cloud(walk, f, 0.5, rng)).iterations for f in range(1, walk.motion.frame_count)]
    )
    assert its[:, hands].max() <= 5
    assert its[:, [i for i in range(len(names)) if i not in hands]].max() > 5


def test_carried_links_ride_rigidly_and_bends_stay_within_limits(walk) -> None:  # type: ignore[no-untyped-def]
    """Carried links keep their start pose relative to their parent; a bend limit keeps a link's
    axis within that angle of its parent's axis, whatever the data say."""
    rng = np.random.default_rng(7)
    skel = initial_skeleton(walk.body, walk.motion, 0)
    names = [lk.name for lk in skel.links]
    limit = 5.0
    limits = (("l_shin", limit), ("r_shin", limit))
    cfg = TrackerConfig(carried=("l_hand", "r_hand"), joints=JointConfig(bend_limits_deg=limits))
    tracker = Tracker(skel, _cloud(walk, 0, 1.0, rng), cfg)
    T0 = tracker.poses
    for f in range(1, walk.motion.frame_count):
        T = tracker.track(_cloud(walk, f, 0.25, rng)).T_world_link
        for name in cfg.carried:
            i = names.index(name)
            p = skel.links[i].parent
            np.testing.assert_allclose(np.linalg.inv(T[p]) @ T[i], np.linalg.inv(T0[p]) @ T0[i], atol=1e-6)
        for name in ("l_shin", "r_shin"):
            i = names.index(name)
            bend = np.degrees(np.arccos(np.clip(T[i, :3, 2] @ T[skel.links[i].parent, :3, 2], -1, 1)))
            assert bend <= limit + 1e-6, (f, name, bend)
    # The walk really bends the knees further than the limit, so the limit acted.
    i = names.index("l_shin")
    rest = np.degrees(np.arccos(np.clip(T0[i, :3, 2] @ T0[skel.links[i].parent, :3, 2], -1, 1)))
    assert rest > limit


def test_a_hands_bend_is_limited_from_its_start_not_from_the_forearms_axis(walk) -> None:  # type: ignore[no-untyped-def]
    """The clip's hands are bent off their forearms at the start (27 and 41 degrees in 01_01's first
    frame), past their bend limit (20 degrees): the limit is measured from the start direction
    relative to the forearm (joints.bend_from_start), so the first frame keeps the start pose's
    hands, and no later frame takes a hand further than the limit from there."""
    rng = np.random.default_rng(8)
    skel = initial_skeleton(walk.body, walk.motion, 0)
    names = [lk.name for lk in skel.links]
    tracker = Tracker(skel, _cloud(walk, 0, 1.0, rng))
    T0 = tracker.poses

    def off_start(T: np.ndarray, i: int) -> float:
        p = skel.links[i].parent
        start = T[p, :3, :3] @ (T0[p, :3, :3].T @ T0[i, :3, 2])
        return float(np.degrees(np.arccos(np.clip(T[i, :3, 2] @ start, -1, 1))))

    hands = [names.index(n) for n in ("l_hand", "r_hand")]
    limit = dict(TrackerConfig().joints.bend_limits_deg)["l_hand"]
    for i in hands:
        p = skel.links[i].parent
        assert np.degrees(np.arccos(np.clip(T0[i, :3, 2] @ T0[p, :3, 2], -1, 1))) > limit + 5.0
    T1 = tracker.track(_cloud(walk, 0, 0.25, rng)).T_world_link
    for i in hands:
        assert off_start(T1, i) < 10.0  # against 30+ degrees turned back onto the forearm's cone
    for f in range(1, walk.motion.frame_count):
        T = tracker.track(_cloud(walk, f, 0.25, rng)).T_world_link
        for i in hands:
            assert off_start(T, i) <= limit + 1e-6, (f, names[i])
    with pytest.raises(ValueError, match="bend_from_start names links the skeleton lacks: l_paw"):
        cfg = TrackerConfig(joints=JointConfig(bend_from_start=("l_paw",)))
        Tracker(skel, _cloud(walk, 0, 1.0, rng), cfg)


def _turned_cloud(
    scene, joint: str, axis, deg: float, rng: np.random.Generator
) -> tuple[FusedCloud, np.ndarray]:  # type: ignore[no-untyped-def]
    """Frame 0 of the clip with everything below `joint` turned `deg` about `axis` at it, 25% of the
    points kept; and the joints' true positions."""
    from scipy.spatial.transform import Rotation

    body = scene.body
    rot, jp = scene.motion.rotations[0].copy(), scene.motion.joints[0].copy()
    e = body.joint(joint)
    sub = [e]
    for j in range(len(body.parents)):
        if body.parents[j] in sub:
            sub.append(j)
    axis = np.asarray(axis, float)
    R = Rotation.from_rotvec(np.radians(deg) * axis / np.linalg.norm(axis)).as_matrix()
    rot[sub] = R @ rot[sub]
    jp[sub] = jp[e] + (jp[sub] - jp[e]) @ R.T
    v = skin(body, rot, jp)
    n = vertex_normals(v, body.faces)
    col = (255 * albedo(body.region, body.rest_vertices)).astype(np.uint8)
    k = rng.random(len(v)) < 0.25
    return FusedCloud(
        v[k].astype(np.float32), col[k], np.zeros(k.sum(), np.uint8), n[k].astype(np.float32)
    ), jp


def _bent_arm_cloud(scene, deg: float, rng: np.random.Generator) -> tuple[FusedCloud, np.ndarray]:  # type: ignore[no-untyped-def]
    """Frame 0 of the clip with the right elbow bent `deg` further, 25% of the points kept; and the
    true right wrist."""
    body = scene.body
    jp = scene.motion.joints[0]
    e, w = body.joint("RightForeArm"), body.joint("RightHand")
    d = (jp[w] - jp[e]) / np.linalg.norm(jp[w] - jp[e])
    cloud, moved = _turned_cloud(scene, "RightForeArm", np.cross(d, [1.0, 0.0, 0.0]), deg, rng)
    return cloud, moved[w]


@pytest.mark.parametrize("hypotheses", [("l_forearm", "r_forearm"), ()])
def test_a_forearm_flung_open_is_caught_by_the_straightened_start(walk, hypotheses) -> None:  # type: ignore[no-untyped-def]
    """The elbow folds 90 degrees over six frames (ICP follows), then snaps straight in one frame:
    too far for ICP from the folded pose; the straightened hypothesis, fitted side by side, wins.
    (20 degrees a frame, as before synthesis version 3 bent the wrists as the clip does, ICP alone
    lost the fold on one random subsample of two.) The vertices are noise-free, so they are not
    denoised: on the planes of 3 cm patches of a surface this curved, ICP alone lost the fold at
    30 degrees."""
    rng = np.random.default_rng(11)
    skel = initial_skeleton(walk.body, walk.motion, 0)
    cfg = TrackerConfig(
        hypotheses=HypothesisConfig(links=hypotheses),
        global_fit=GlobalFitConfig(enabled=False),
        denoise=DenoiseConfig(enabled=False),
    )
    tracker = Tracker(skel, _cloud(walk, 0, 1.0, rng), cfg)
    wrist = tracker.point_names.index("RightHand")
    for deg in (15, 30, 45, 60, 75, 90):
        cloud, truth = _bent_arm_cloud(walk, deg, rng)
        res = tracker.track(cloud)
        assert np.linalg.norm(res.points_m[wrist] - truth) < 0.05, deg  # it followed the fold
    cloud, truth = _bent_arm_cloud(walk, 0, rng)
    err = float(np.linalg.norm(tracker.track(cloud).points_m[wrist] - truth))
    if hypotheses:
        assert err < 0.04
    else:
        assert err > 0.10  # the same snap without the hypothesis: stuck folded


def test_a_limbs_spin_is_the_smallest_turn_from_its_start(walk) -> None:  # type: ignore[no-untyped-def]
    """Limbs (twist gain 0) leave every frame with the spin of the smallest turn from their start
    pose relative to their parent: swing-only updates cannot pile up a spin that swings a carried
    hand away. Off by `canonical_twist=False`, the spin drifts."""
    from skelcomp_core.track.icp import align

    rng = np.random.default_rng(5)
    skel = initial_skeleton(walk.body, walk.motion, 0)
    first = _cloud(walk, 0, 1.0, rng)
    clouds = [_cloud(walk, f, 0.25, rng) for f in range(1, walk.motion.frame_count)]
    limbs = [
        i for i, lk in enumerate(skel.links) if lk.name.endswith(("upperarm", "forearm", "thigh", "shin"))
    ]

    def spin_gap(cfg: TrackerConfig) -> float:
        tracker = Tracker(skel, first, cfg)
        assert all(tracker.twist_gain[i] == 0.0 for i in limbs)
        for c in clouds:
            T = tracker.track(c).T_world_link
        worst = 0.0
        for i in limbs:
            Rp, rest = T[skel.links[i].parent, :3, :3], tracker.rel_rest[i]
            rel = Rp.T @ T[i, :3, :3]
            want = align(rest[:, 2], rel[:, 2]) @ rest
            worst = max(worst, float(np.degrees(np.arccos(np.clip((np.trace(want.T @ rel) - 1) / 2, -1, 1)))))
        return worst

    assert spin_gap(TrackerConfig()) < 1e-3
    assert spin_gap(TrackerConfig(joints=JointConfig(canonical_twist=False))) > 0.5


def test_a_start_with_more_pairs_but_a_much_larger_error_does_not_win() -> None:
    """_better: a start's fit wins by the truncated least-squares cost (an unpaired point costs
    tau^2 = 40 mm squared): two fresh 01_01 clips' forearm starts swung onto another body part and
    collected more pairs, farther off (61 at 31 mm against 51 at 19.6 mm; 63 at 26.3 against 53 at
    21.7); a few more pairs at a slightly larger error, or as many at a lower one, do win. tau 0
    keeps the older rule (x1.15 the pairs at <= 1.25x the error)."""
    from types import SimpleNamespace

    from skelcomp_core.track.icp import MultiICPResult

    def res(pairs: list[int], err_mm: list[float]) -> MultiICPResult:
        k = len(pairs)
        return MultiICPResult(
            np.tile(np.eye(4), (k, 1, 1)), np.array(err_mm) / 1e3, np.ones(k, np.int64),
            np.array(pairs), np.ones(k, bool),
        )  # fmt: skip

    me = SimpleNamespace(cfg=TrackerConfig())
    better = Tracker._better
    assert me.cfg.hypotheses.tau_m == 0.04
    assert not better(me, res([51, 61], [19.6, 31.0]), 1, 0)  # 42.6 against 19.6 (x1e3 mm^2)
    assert not better(me, res([53, 63], [21.73, 26.29]), 1, 0)  # 27.5 against 25.0
    assert better(me, res([51, 61], [19.6, 24.0]), 1, 0)  # 19.1 against 19.6
    assert better(me, res([51, 51], [19.6, 18.0]), 1, 0)  # as many, lower error
    assert better(me, res([51, 55], [19.6, 21.0]), 1, 0)  # 17.9 against 19.6
    assert not better(me, res([51, 45], [19.6, 19.0]), 1, 0)  # fewer pairs: 25.8 against 19.6
    old = SimpleNamespace(cfg=TrackerConfig(hypotheses=HypothesisConfig(tau_m=0.0)))
    assert not better(old, res([51, 61], [19.6, 31.0]), 1, 0)  # error above 1.25x
    assert better(old, res([51, 61], [19.6, 24.0]), 1, 0)
    assert not better(old, res([51, 55], [19.6, 21.0]), 1, 0)  # not clearly more, higher error


@pytest.mark.parametrize("swing", [True, False])
def test_a_forearm_folding_fast_is_followed_by_the_swing_start(walk, swing: bool) -> None:  # type: ignore[no-untyped-def]
    """The elbow folds 25 degrees a frame: ICP from the last pose falls behind and loses the forearm;
    the start that keeps it swinging as between the last two frames (`hypotheses.swing`) follows,
    the wrist within 4 cm on every frame (lost: 20+ cm). The first fold, before there is a swing to
    keep, is the hardest: at 30 degrees it was 3.2 cm off on the body of synthesis version 2 (wrists
    bent 59 degrees), and on version 3 (the clip's 41) it is lost (7.5 cm, then 20+); at 25 degrees
    the swing start follows on three random subsamples (2.5 cm at worst)."""
    rng = np.random.default_rng(11)
    skel = initial_skeleton(walk.body, walk.motion, 0)
    cfg = TrackerConfig(global_fit=GlobalFitConfig(enabled=False), hypotheses=HypothesisConfig(swing=swing))
    tracker = Tracker(skel, _cloud(walk, 0, 1.0, rng), cfg)
    wrist = tracker.point_names.index("RightHand")
    errs = []
    for deg in (0, 25, 50, 75, 100):
        cloud, truth = _bent_arm_cloud(walk, deg, rng)
        errs.append(float(np.linalg.norm(tracker.track(cloud).points_m[wrist] - truth)))
    if swing:
        assert max(errs) < 0.04, errs
    else:
        assert errs[-1] > 0.2, errs  # lost without it


@pytest.mark.parametrize("axis", [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0)])
@pytest.mark.parametrize("aim", [True, False])
def test_an_arm_turned_far_in_one_frame_is_found_by_its_stray_points(walk, axis, aim: bool) -> None:  # type: ignore[no-untyped-def]
    """The whole right arm turns 70 degrees at the shoulder in one frame (Boxing's punches): ICP
    from the last pose fits the upper arm to the wrong points, where it passes the moment test,
    and the arm's own points lie unexplained. Aimed at them (`global_fit.aim_links`), the refit
    finds the arm: elbow and wrist within 6 cm (0.7-5.1 cm measured); without it, the elbow
    stays 25-35 cm off."""
    rng = np.random.default_rng(11)
    skel = initial_skeleton(walk.body, walk.motion, 0)
    cfg = TrackerConfig(global_fit=GlobalFitConfig(aim_links=("l_upperarm", "r_upperarm") if aim else ()))
    tracker = Tracker(skel, _cloud(walk, 0, 1.0, rng), cfg)
    cloud, jp = _turned_cloud(walk, "RightArm", axis, 70.0, rng)
    res = tracker.track(cloud)
    err = {
        n: float(np.linalg.norm(res.points_m[tracker.point_names.index(n)] - jp[walk.body.joint(n)]))
        for n in ("RightForeArm", "RightHand")
    }
    if aim:
        assert max(err.values()) < 0.06, err
        assert "r_upperarm" in res.refitted
    else:
        assert err["RightForeArm"] > 0.15, err


@pytest.mark.slow  # tracks 30 frames twice
def test_compiled_tracker_fits_what_the_numpy_reference_fits(capture_30) -> None:  # type: ignore[no-untyped-def]
    """On real noisy frames (the 10-cluster rig, ti noise) the compiled kernels give the numpy
    tracker's poses, frame after frame, with the forearm starts and global fitting in play (a low
    threshold, so that links are refitted)."""
    from skelcomp_core.capture import load_initial_skeleton

    _, cap = capture_30
    skel = load_initial_skeleton(cap.path)
    dense = cap.fuse(0, stride=2, normals=True)
    cfg = TrackerConfig(global_fit=GlobalFitConfig(threshold=0.08))
    fast = Tracker(skel, dense, cfg)
    ref = Tracker(skel, dense, replace(cfg, compiled=False))
    refits = 0
    for f in range(10):
        cloud = cap.fuse(f, stride=4, normals=True)
        a, b = fast.track(cloud), ref.track(cloud)
        np.testing.assert_allclose(a.T_world_link, b.T_world_link, atol=1e-9, err_msg=f"frame {f}")
        np.testing.assert_array_equal(a.iterations, b.iterations)
        np.testing.assert_array_equal(a.labels, b.labels)
        assert a.refitted == b.refitted
        refits += len(a.refitted)
    assert refits > 0  # global fitting refitted links too
