"""The skeleton from triangulated 2-D keypoints (skelcomp_core.track.keypoints), without the model:
the keypoints here are projections of known points."""

from __future__ import annotations

import numpy as np
import pytest

from skelcomp_core.camera import Camera, Intrinsics, look_at
from skelcomp_core.track import keypoints
from skelcomp_core.track.init import LINK_NAMES, template_skeleton
from skelcomp_core.track.keypoints import (
    LANDMARKS,
    N_LANDMARKS,
    SWAPPED,
    WRIST_TO_PINKY,
    KeypointError,
    Landmarks,
    Silhouettes,
    projection_matrices,
    reprojection_px,
    skeleton_from_landmarks,
    triangulate,
)


def _ring(n: int = 6) -> list[Camera]:
    intr = Intrinsics(525.0, 525.0, 319.5, 239.5, 640, 480)
    cams = []
    for k in range(n):
        a = 2 * np.pi * k / n
        eye = np.array([3.0 * np.cos(a), 3.0 * np.sin(a), 1.5])
        cams.append(Camera(f"c{k}", intr, look_at(eye, np.array([0.0, 0.0, 1.0]))))
    return cams


def _project(P: np.ndarray, X: np.ndarray) -> np.ndarray:
    x = np.einsum("vij,kj->vki", P, np.c_[X, np.ones(len(X))])
    return np.asarray(x[..., :2] / x[..., 2:])


def test_triangulation_recovers_points_and_outvotes_a_wrong_view() -> None:
    rng = np.random.default_rng(1)
    P = projection_matrices(_ring(6))
    X = rng.uniform([-0.4, -0.4, 0.1], [0.4, 0.4, 1.8], (N_LANDMARKS, 3))
    uv = _project(P, X) + rng.normal(0.0, 0.5, (6, N_LANDMARKS, 2))
    vis = np.ones((6, N_LANDMARKS))
    vis[3] = 0.0  # view 3 found nobody
    uv[2, 5] += 80.0  # view 2 mislabels landmark 5
    vis[:, 10] = 0.0
    vis[0, 10] = 1.0  # landmark 10 is seen by one view only
    vis[1, 11] = 0.2  # below the visibility threshold: not used
    lm = triangulate(P, uv, vis)
    seen = np.arange(N_LANDMARKS) != 10
    err = np.linalg.norm(lm.points_m - X, axis=1)
    assert np.all(err[seen] < 0.01), err[seen].max()  # 0.5 px of noise is about 3 mm at 3 m
    assert lm.views[10] == 0
    assert lm.views[5] == 4  # six views, less the empty one, less the wrong one
    assert lm.views[11] == 4 and lm.views[0] == 5
    assert np.all(reprojection_px(P[[0, 1]], X[0], uv[[0, 1], 0]) < 3.0)


def test_a_view_that_swaps_left_and_right_is_turned_back() -> None:
    """A model that takes a back for a front swaps every left and right label of that view: with
    four views it is outvoted, and turned back, so all four agree on every landmark."""
    rng = np.random.default_rng(2)
    P = projection_matrices(_ring(4))
    X = rng.uniform([-0.4, -0.4, 0.1], [0.4, 0.4, 1.8], (N_LANDMARKS, 3))
    uv = _project(P, X) + rng.normal(0.0, 0.3, (4, N_LANDMARKS, 2))
    uv[1] = uv[1, SWAPPED]
    lm = triangulate(P, uv, np.ones((4, N_LANDMARKS)))
    assert np.all(lm.views == 4)
    assert np.all(np.linalg.norm(lm.points_m - X, axis=1) < 0.01)


def test_silhouettes_rule_out_a_point_some_view_sees_on_the_background() -> None:
    """Two views agree on a wrong point for landmark 5, two on the right one: a tie that the depth
    images break, since the wrong point projects onto background in some view."""
    cams = _ring(4)
    P = projection_matrices(cams)
    X = np.tile([0.0, 0.0, 1.0], (N_LANDMARKS, 1)) + np.linspace(-0.2, 0.2, N_LANDMARKS)[:, None]
    wrong = X[5] + [0.6, 0.3, 0.0]
    uv = _project(P, X)
    uv[[0, 1], 5] = _project(P[[0, 1]], wrong[None])[:, 0]
    vv, uu = np.mgrid[0:480, 0:640]
    depths = []
    for v in range(4):  # the person: discs about the true landmarks' projections
        near = np.zeros((480, 640), bool)
        for p in _project(P[v : v + 1], X)[0]:
            near |= (uu - p[0]) ** 2 + (vv - p[1]) ** 2 < 30**2
        depths.append(np.where(near, 3000, 0).astype(np.uint16))
    lm = triangulate(P, uv, np.ones((4, N_LANDMARKS)), silhouettes=Silhouettes.of(depths))
    assert np.linalg.norm(lm.points_m[5] - X[5]) < 0.005 and lm.views[5] == 2
    # A view with no depth image rules nothing out.
    sil = Silhouettes.of([None, *depths[1:]])
    assert not sil.outside(np.array([[5.0, 5.0, 5.0, 5.0]]), np.array([[5.0, 5.0, 5.0, 5.0]]))[0, 0]
    assert sil.outside(np.array([[5.0, 5.0, 5.0, 5.0]]), np.array([[5.0, 5.0, 5.0, 5.0]]))[0, 1]


def _landmarks_of(height: float) -> Landmarks:
    """Landmarks where the template puts the joints they mark (ears and nose about the head)."""
    sk = template_skeleton(height, np.zeros(3), arms="a")
    at = {lk.joint_name: lk.joint_m for lk in sk.links} | {lk.end_name: lk.end_m for lk in sk.links}
    pts = np.zeros((N_LANDMARKS, 3))
    for side, s in (("l", "Left"), ("r", "Right")):
        for name, joint in (("shoulder", "Arm"), ("elbow", "ForeArm"), ("wrist", "Hand"),
                            ("hip", "UpLeg"), ("knee", "Leg"), ("ankle", "Foot")):  # fmt: skip
            pts[LANDMARKS[f"{side}_{name}"]] = at[s + joint]
        for f in ("index", "pinky"):
            pts[LANDMARKS[f"{side}_{f}"]] = at[f"{side}_hand_tip"]
        pts[LANDMARKS[f"{side}_foot_index"]] = at[f"{side}_toe_tip"]
        pts[LANDMARKS[f"{side}_ear"]] = at["Neck"] + [0.07 if side == "l" else -0.07, 0.0, 0.1 * height]
    pts[LANDMARKS["nose"]] = at["Neck"] + [0.0, -0.1, 0.1 * height]
    return Landmarks(pts, np.full(N_LANDMARKS, 5, np.int64))


def test_a_skeleton_from_landmarks_has_the_template_links_at_the_height_the_legs_show() -> None:
    sk, height = skeleton_from_landmarks(_landmarks_of(1.8))
    tmpl = template_skeleton(1.8, np.zeros(3), arms="a")
    assert sk.names == LINK_NAMES
    assert [lk.parent for lk in sk.links] == [lk.parent for lk in tmpl.links]
    names = [(lk.joint_name, lk.end_name) for lk in tmpl.links]
    assert [(lk.joint_name, lk.end_name) for lk in sk.links] == names
    # The thighs give the height exactly; the shins' landmarks sit 0.95% of it short of the rig.
    assert height == pytest.approx(1.8, rel=0.03)
    # The rig's joints are placed off the landmarks by a few cm (the offsets measured against it).
    for a, b in zip(sk.links, tmpl.links, strict=True):
        assert np.linalg.norm(a.joint_m - b.joint_m) < 0.1 * 1.8, a.name
        assert a.length_m == pytest.approx(b.length_m, rel=0.25), a.name


def test_no_hips_no_skeleton_in_one_line() -> None:
    lm = _landmarks_of(1.7)
    views = lm.views.copy()
    views[LANDMARKS["l_hip"]] = 0
    with pytest.raises(KeypointError, match=r"^the 2-D keypoints do not show the l_hip$"):
        skeleton_from_landmarks(Landmarks(lm.points_m, views))
    views[:] = 0
    with pytest.raises(KeypointError, match="l_shoulder, r_shoulder, l_hip, r_hip"):
        skeleton_from_landmarks(Landmarks(lm.points_m, views))


def test_an_unseen_forearm_goes_on_straight_from_the_upper_arm() -> None:
    lm = _landmarks_of(1.7)
    views = lm.views.copy()
    views[[LANDMARKS["l_wrist"], LANDMARKS["l_index"], LANDMARKS["l_pinky"]]] = 0
    sk, _ = skeleton_from_landmarks(Landmarks(lm.points_m, views))
    up, fore = sk.links[sk.index("l_upperarm")], sk.links[sk.index("l_forearm")]
    np.testing.assert_allclose(fore.axis, up.axis, atol=1e-9)
    assert all(np.isfinite(lk.joint_m).all() and lk.length_m > 0 for lk in sk.links)


def test_the_wrist_moves_towards_the_little_finger_square_to_the_forearm(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """BlazePose's wrist is on the thumb's side of the rig's: the joint goes WRIST_TO_PINKY of the
    height towards the pinky, square to the forearm; with the pinky unseen it stays. (The links'
    lengths are left as the joints measure them, so that the ends are the joints.)"""
    monkeypatch.setattr(keypoints, "_lengths", lambda links, height: links)
    lm = _landmarks_of(1.7)
    pts = lm.points_m.copy()
    tip = pts[LANDMARKS["l_index"]].copy()
    across = np.cross(pts[LANDMARKS["l_wrist"]] - pts[LANDMARKS["l_elbow"]], [0.0, 1.0, 0.0])
    across /= np.linalg.norm(across)
    pts[LANDMARKS["l_index"]] = tip - 0.03 * across
    pts[LANDMARKS["l_pinky"]] = tip + 0.03 * across
    plain, height = skeleton_from_landmarks(
        Landmarks(pts, np.where(np.arange(N_LANDMARKS) == LANDMARKS["l_pinky"], 0, lm.views))
    )
    moved, h2 = skeleton_from_landmarks(Landmarks(pts, lm.views))
    assert h2 == height
    a = plain.links[plain.index("l_forearm")]
    b = moved.links[moved.index("l_forearm")]
    np.testing.assert_allclose(b.joint_m, a.joint_m)  # the elbow stays
    square = across - a.axis * (across @ a.axis)
    expected = WRIST_TO_PINKY * height * square / np.linalg.norm(square)
    np.testing.assert_allclose(b.end_m - a.end_m, expected, atol=1e-9)
    # The right wrist, whose landmarks did not change, is where it was.
    np.testing.assert_allclose(
        moved.links[moved.index("r_forearm")].end_m, plain.links[plain.index("r_forearm")].end_m
    )


def test_a_bent_elbow_moves_into_its_bend_and_a_straight_one_stays(monkeypatch: pytest.MonkeyPatch) -> None:
    """A flexed joint's landmark is off the bones' centre of rotation by more the more it bends: the
    elbow goes 0.005 of the height times (1 - cos bend) towards the forearm's side, square to the
    upper arm, in the plane of the bend. The template's nearly straight right arm and legs move
    under a millimetre."""
    monkeypatch.setattr(keypoints, "_lengths", lambda links, height: links)
    lm = _landmarks_of(1.7)
    pts = lm.points_m.copy()
    elbow, wrist = pts[LANDMARKS["l_elbow"]], pts[LANDMARKS["l_wrist"]]
    forward = np.array([0.0, -1.0, 0.0])  # the left forearm bent 90 degrees, forwards
    pts[LANDMARKS["l_wrist"]] = elbow + np.linalg.norm(wrist - elbow) * forward
    pts[[LANDMARKS["l_index"], LANDMARKS["l_pinky"]]] = pts[LANDMARKS["l_wrist"]] + 0.15 * forward
    bent = Landmarks(pts, lm.views)
    moved, height = skeleton_from_landmarks(bent)
    monkeypatch.setattr(keypoints, "_BEND_SHIFT", {"elbow": 0.0, "knee": 0.0})
    plain, _ = skeleton_from_landmarks(bent)
    up, fore = plain.links[plain.index("l_upperarm")], plain.links[plain.index("l_forearm")]
    assert np.degrees(np.arccos(up.axis @ fore.axis)) > 60.0
    across = fore.axis - up.axis * (up.axis @ fore.axis)
    expected = 0.005 * height * (1.0 - up.axis @ fore.axis) * across / np.linalg.norm(across)
    shift = moved.links[moved.index("l_forearm")].joint_m - fore.joint_m
    np.testing.assert_allclose(shift, expected, atol=1e-9)
    assert 0.004 < np.linalg.norm(shift) < 0.02
    for name in ("r_forearm", "r_shin", "l_shin"):
        d = moved.links[moved.index(name)].joint_m - plain.links[plain.index(name)].joint_m
        assert np.linalg.norm(d) < 1e-3, name
    for name in ("l_upperarm", "l_hand", "pelvis"):
        a, b = moved.links[moved.index(name)], plain.links[plain.index(name)]
        np.testing.assert_allclose(a.joint_m, b.joint_m)


@pytest.mark.parametrize("seed", [3, 4, 5])
def test_all_landmarks_at_once_match_one_at_a_time(seed: int) -> None:
    """`_triangulate_all` batches every landmark's pairs and DLTs; `_triangulate_one`, landmark by
    landmark, is its reference: the same points, inlier counts and score, with views that see
    nobody, landmarks below the visibility threshold or seen once, mislabels and silhouettes."""
    rng = np.random.default_rng(seed)
    cams = _ring(7)
    P = projection_matrices(cams)
    X = rng.uniform([-0.4, -0.4, 0.1], [0.4, 0.4, 1.8], (N_LANDMARKS, 3))
    uv = _project(P, X) + rng.normal(0.0, 2.0, (7, N_LANDMARKS, 2))
    uv[rng.random((7, N_LANDMARKS)) < 0.15] += rng.normal(0.0, 60.0, 2)  # mislabels
    vis = rng.uniform(0.0, 1.0, (7, N_LANDMARKS))
    vis[2] = 0.0
    vis[:, 4] = 0.0
    vis[1, 4] = 0.9  # seen by one view
    vv, uu = np.mgrid[0:480, 0:640]
    depths: list[np.ndarray | None] = []
    for v in range(7):
        near = np.zeros((480, 640), bool)
        for p in _project(P[v : v + 1], X)[0]:
            near |= (uu - p[0]) ** 2 + (vv - p[1]) ** 2 < 25**2
        depths.append(np.where(near, 3000, 0).astype(np.uint16))
    depths[5] = None
    for sil in (None, Silhouettes.of(depths)):
        pts, views, score = keypoints._triangulate_all(P, uv, vis, 0.5, 12.0, sil)
        ref_score = 0.0
        for k in range(N_LANDMARKS):
            seen = np.flatnonzero(vis[:, k] > 0.5)
            p, n, cost = keypoints._triangulate_one(P, uv[:, k], seen, 12.0, sil)
            assert views[k] == n, k
            assert np.allclose(pts[k], p, atol=1e-9), (k, pts[k], p)
            ref_score += n - (cost / 12.0 if np.isfinite(cost) else 0.0) / max(len(seen), 1)
        assert score == pytest.approx(ref_score, abs=1e-9)
        assert views[4] == 0 and 0 < views.sum() < 6 * N_LANDMARKS


def test_a_swap_reuses_the_pairs_without_its_view_and_finds_the_same_landmarks(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """`triangulate` tries each view's labels swapped, re-solving only the pairs with that view
    (`_pair_points`); every pass solved whole (`_triangulate_all` from scratch, as before) gives
    bit for bit the same landmarks, a swap kept included."""
    rng = np.random.default_rng(9)
    P = projection_matrices(_ring(7))
    X = rng.uniform([-0.4, -0.4, 0.1], [0.4, 0.4, 1.8], (N_LANDMARKS, 3))
    uv = _project(P, X) + rng.normal(0.0, 1.0, (7, N_LANDMARKS, 2))
    uv[2] = uv[2, SWAPPED]  # a view that took the back for the front
    uv[rng.random((7, N_LANDMARKS)) < 0.1] += 70.0
    vis = rng.uniform(0.3, 1.0, (7, N_LANDMARKS))
    vis[5] = 0.0

    def whole(uv: np.ndarray, vis: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
        uv, vis = uv.copy(), vis.copy()
        pts, views, score = keypoints._triangulate_all(P, uv, vis, 0.5, 12.0, None)
        kept = 0
        for v in range(len(P)):
            if not np.any(vis[v] > 0.5):
                continue
            uv_s, vis_s = uv.copy(), vis.copy()
            uv_s[v], vis_s[v] = uv[v, SWAPPED], vis[v, SWAPPED]
            p_s, views_s, score_s = keypoints._triangulate_all(P, uv_s, vis_s, 0.5, 12.0, None)
            if score_s > score + 0.5:
                uv, vis, pts, views, score, kept = uv_s, vis_s, p_s, views_s, score_s, kept + 1
        return pts, views, kept

    ref_pts, ref_views, kept = whole(uv, vis)
    passes: list[tuple[np.ndarray, np.ndarray]] = []
    solve = keypoints._triangulate_all

    def spy(P: np.ndarray, uv: np.ndarray, *args: object) -> tuple[np.ndarray, np.ndarray, float]:
        passes.append((uv.copy(), np.array(args[-1])))  # each pass's labels and the pairs' points
        return solve(P, uv, *args)  # type: ignore[arg-type]

    monkeypatch.setattr(keypoints, "_triangulate_all", spy)
    lm = triangulate(P, uv, vis)
    ia, ib = np.triu_indices(len(P), 1)
    assert len(passes) == 7  # the first, and a swap of each view that sees someone
    for uv_pass, X_pass in passes:  # the reused points are those the labels give, bit for bit
        np.testing.assert_array_equal(X_pass, keypoints._pair_points(P, uv_pass, ia, ib))
    assert kept >= 1  # the swapped view was turned back
    np.testing.assert_array_equal(lm.points_m, ref_pts)
    np.testing.assert_array_equal(lm.views, ref_views)
    assert np.median(np.linalg.norm(lm.points_m - X, axis=1)) < 0.01
