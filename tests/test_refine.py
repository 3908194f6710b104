"""track/refine.py: later frames' estimates carried back to the first frame by the tracked motion."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from skelcomp_core.skeleton import Skeleton
from skelcomp_core.track.init import InitResult, template_skeleton
from skelcomp_core.track.refine import carried_back, refine, refined


def _start() -> Skeleton:
    return template_skeleton(1.75, np.array([0.1, -0.2, 0.0]), heading_rad=0.3)


def _posed(skel: Skeleton, rng: np.random.Generator) -> np.ndarray:
    """(L, 4, 4) T_world_link of an articulated motion: every link turned about its own joint by a
    random rotation on top of its parent's motion, and the whole body moved."""
    T0 = np.stack([lk.frame() for lk in skel.links])
    M = np.zeros_like(T0)  # per link: frame 0's world to this frame's
    base = np.eye(4)
    base[:3, :3] = Rotation.from_rotvec(rng.normal(0, 0.4, 3)).as_matrix()
    base[:3, 3] = rng.normal(0, 0.3, 3)
    for i, lk in enumerate(skel.links):
        parent = base if lk.parent < 0 else M[lk.parent]
        turn = np.eye(4)
        turn[:3, :3] = Rotation.from_rotvec(rng.normal(0, 0.5, 3)).as_matrix()
        j = lk.joint_m
        about = np.eye(4)
        about[:3, 3] = j - turn[:3, :3] @ j  # rotate about the joint, where frame 0 has it
        M[i] = parent @ about @ turn
    return M @ T0


def _estimate_at(skel: Skeleton, T: np.ndarray, offsets: np.ndarray) -> Skeleton:
    """What an estimate at pose T would say: `skel` with each joint and end moved by its link's
    offsets (L, 2, 3), in the start frame, then carried to pose T link by link."""
    T0 = np.stack([lk.frame() for lk in skel.links])
    links = []
    for i, lk in enumerate(skel.links):
        M = T[i] @ np.linalg.inv(T0[i])
        j = M[:3, :3] @ (lk.joint_m + offsets[i, 0]) + M[:3, 3]
        e = M[:3, :3] @ (lk.end_m + offsets[i, 1]) + M[:3, 3]
        links.append(
            replace(
                lk, joint_m=j, axis=(e - j) / np.linalg.norm(e - j), length_m=float(np.linalg.norm(e - j))
            )
        )
    return Skeleton(tuple(links))


def test_an_estimate_at_the_start_pose_comes_back_unchanged() -> None:
    s = _start()
    T0 = np.stack([lk.frame() for lk in s.links])
    out, used = refine(s, [s], [T0])
    assert used == 1
    for a, b in zip(out.links, s.links, strict=True):
        np.testing.assert_allclose(a.joint_m, b.joint_m, atol=1e-12)
        np.testing.assert_allclose(a.end_m, b.end_m, atol=1e-12)
        assert a.radius_m == b.radius_m and a.name == b.name and a.parent == b.parent


def test_estimates_at_other_poses_are_carried_back_exactly() -> None:
    rng = np.random.default_rng(1)
    s = _start()
    bias = rng.normal(0, 0.02, (len(s.links), 2, 3))  # the same estimate error at every frame
    poses = [_posed(s, rng) for _ in range(4)]
    for T in poses:
        j, e = carried_back(_estimate_at(s, T, bias), np.stack([lk.frame() for lk in s.links]), T)
        np.testing.assert_allclose(j, np.stack([lk.joint_m for lk in s.links]) + bias[:, 0], atol=1e-9)
        np.testing.assert_allclose(e, np.stack([lk.end_m for lk in s.links]) + bias[:, 1], atol=1e-9)


def test_the_median_of_noisy_estimates_halves_their_error() -> None:
    """Nine frames' estimates, each off by its own 2 cm noise per point, at nine poses: the refined
    skeleton's joints and ends are within about 2 cm / sqrt(9) of the start's, where one estimate
    alone is 2 cm off (rms)."""
    rng = np.random.default_rng(2)
    s = _start()
    poses = [_posed(s, rng) for _ in range(9)]
    ests = [_estimate_at(s, T, rng.normal(0, 0.02, (len(s.links), 2, 3))) for T in poses]
    out, used = refine(s, ests, poses)
    assert used == 9
    truth = np.stack([np.stack([lk.joint_m, lk.end_m]) for lk in s.links])
    got = np.stack([np.stack([lk.joint_m, lk.end_m]) for lk in out.links])
    one = np.stack(carried_back(ests[0], np.stack([lk.frame() for lk in s.links]), poses[0]), axis=1)
    rms = float(np.sqrt(np.mean(np.sum((got - truth) ** 2, axis=-1))))
    rms_one = float(np.sqrt(np.mean(np.sum((one - truth) ** 2, axis=-1))))
    assert rms_one > 0.025  # 2 cm per axis, about 3.5 cm in 3-D
    assert rms < 0.55 * rms_one
    assert out.names == s.names


def test_an_estimate_tracked_astray_is_left_out() -> None:
    """A frame whose tracked poses went wrong (here: the whole body 30 cm off, as when a capture
    jumps out of its calibration pose) carries its estimate back far from the start's: it is left
    out, and the median of the others stands."""
    rng = np.random.default_rng(3)
    s = _start()
    poses = [_posed(s, rng) for _ in range(4)]
    ests = [_estimate_at(s, T, np.zeros((len(s.links), 2, 3))) for T in poses]
    astray = poses[2].copy()
    astray[:, :3, 3] += [0.3, 0.0, 0.0]  # the tracker believes the body is 30 cm from where it is
    out, used = refine(s, ests, [poses[0], poses[1], astray, poses[3]])
    assert used == 3
    for a, b in zip(out.links, s.links, strict=True):
        np.testing.assert_allclose(a.joint_m, b.joint_m, atol=1e-9)
    lost, none = refine(s, ests[2:3], [astray])
    assert none == 0 and lost is s


def test_a_link_tracked_astray_is_left_out_of_its_own_median() -> None:
    """Three of five frames lost the right hand on the way (its tracked pose 25 cm off, the rest of
    the body right, as after the CMU clips' T-pose): the frames still count for every other link,
    and the hand is the median of the two that kept it, not of the three that did not."""
    rng = np.random.default_rng(4)
    s = _start()
    poses = [_posed(s, rng) for _ in range(5)]
    ests = [_estimate_at(s, T, np.zeros((len(s.links), 2, 3))) for T in poses]
    hand = s.index("r_hand")
    T0 = np.stack([lk.frame() for lk in s.links])
    D = np.eye(4)
    D[:3, 3] = [0.0, 0.25, 0.0]  # what the lost frames carry the hand back by, in the start frame
    tracked = [T.copy() for T in poses]
    for T in tracked[2:]:
        T[hand] = T[hand] @ np.linalg.inv(T0[hand]) @ np.linalg.inv(D) @ T0[hand]
    out, used = refine(s, ests, tracked)
    assert used == 5
    for a, b in zip(out.links, s.links, strict=True):
        np.testing.assert_allclose(a.joint_m, b.joint_m, atol=1e-9)
        np.testing.assert_allclose(a.end_m, b.end_m, atol=1e-9)
    # Without the per-link rule the three lost frames would carry the hand's median 25 cm off.
    lost, _ = refine(s, ests, tracked, max_link_disagreement_m=1.0)
    off = lost.links[hand].joint_m - s.links[hand].joint_m
    assert np.linalg.norm(off) == pytest.approx(0.25, abs=1e-6)


def test_refined_keeps_one_method_and_the_first_estimate_where_none_agrees() -> None:
    """`refined` (what `skelcomp init` and the encoder call): an estimate by another method is left
    out; where only the first frame's own is left, it comes back unchanged (frames_used 1)."""
    rng = np.random.default_rng(4)
    s = _start()
    T0 = np.stack([lk.frame() for lk in s.links])
    poses = [T0] + [_posed(s, rng) for _ in range(3)]
    skels = [s] + [_estimate_at(s, T, rng.normal(0, 0.01, (len(s.links), 2, 3))) for T in poses[1:]]

    def result(sk: Skeleton, method: str) -> InitResult:
        return InitResult(sk, 0.8, 1.75, 0.0, {}, method)

    first = result(s, "keypoints")
    out = refined(first, [first, result(skels[1], "keypoints"), result(skels[2], "geometry")], poses[:3])
    assert out.frames_used == 2 and out.method == "keypoints" and out.skeleton is not s
    assert refined(first, [first, result(skels[3], "geometry")], [T0, poses[3]]) is first
    assert refined(first, [], []) is first


def test_a_mismatched_input_is_refused() -> None:
    s = _start()
    T0 = np.stack([lk.frame() for lk in s.links])
    with pytest.raises(ValueError, match="1 estimates for 2 poses"):
        refine(s, [s], [T0, T0])
    with pytest.raises(ValueError, match="need >= 1"):
        refine(s, [], [])
    other = Skeleton(tuple(replace(lk, name=f"x{i}") for i, lk in enumerate(s.links)))
    with pytest.raises(ValueError, match="links differ"):
        refine(s, [other], [T0])
