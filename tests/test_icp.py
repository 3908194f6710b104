from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt
import pytest

from skelcomp_core.camera import transform_points
from skelcomp_core.track.icp import (
    GroupCorrespondenceFn,
    ICPConfig,
    MultiICPResult,
    icp,
    kabsch,
    kabsch_about,
    multi_icp,
    rigid_transform,
)
from skelcomp_core.track.nckdtree import NCKDTree, PlainKDTree, estimate_normals

F64 = npt.NDArray[np.float64]


def _rot(axis: F64 | list[float], deg: float) -> F64:
    """Rodrigues rotation matrix about a (3,) axis."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    th = np.radians(deg)
    R: F64 = np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K
    return R


def _angle_deg(R: F64) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def _cylinder(rng: np.random.Generator, n: int, radius: float = 0.06, length: float = 0.35) -> F64:
    """A 240-degree partial cylinder along z (a limb seen from one side), metres."""
    th = rng.uniform(0, np.radians(240), n)
    z = rng.uniform(0, length, n)
    return np.stack([radius * np.cos(th), radius * np.sin(th), z], axis=1)


def test_kabsch_recovers_exact_motion() -> None:
    rng = np.random.default_rng(0)
    p = rng.normal(size=(50, 3))
    R_true = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90 degrees about z
    t_true = np.array([0.3, -0.2, 1.5])
    q = p @ R_true.T + t_true
    R, t = kabsch(p, q)
    np.testing.assert_allclose(R, R_true, atol=1e-12)
    np.testing.assert_allclose(t, t_true, atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)


def test_kabsch_weights_ignore_zero_weight_outliers() -> None:
    rng = np.random.default_rng(1)
    p = rng.normal(size=(40, 3))
    R_true, t_true = _rot([1, 2, 3], 37), np.array([0.1, 0.2, 0.3])
    q = p @ R_true.T + t_true
    q[:10] += rng.normal(scale=0.5, size=(10, 3))  # corrupted pairs
    w = np.ones(40)
    w[:10] = 0.0
    R, t = kabsch(p, q, w)
    np.testing.assert_allclose(R, R_true, atol=1e-12)
    np.testing.assert_allclose(t, t_true, atol=1e-12)
    # Uniform scaling of the weights changes nothing; the unweighted fit is pulled off.
    R2, t2 = kabsch(p, q, 7.0 * w)
    np.testing.assert_allclose(R2, R, atol=1e-12)
    np.testing.assert_allclose(t2, t, atol=1e-12)
    assert not np.allclose(kabsch(p, q)[0], R_true, atol=1e-3)


def test_kabsch_returns_rotation_not_reflection() -> None:
    rng = np.random.default_rng(2)
    p = rng.normal(size=(30, 3))
    q = p * np.array([1.0, 1.0, -1.0])  # a mirror image: best orthogonal fit would be a reflection
    R, _ = kabsch(p, q)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_kabsch_about_keeps_pivot_fixed() -> None:
    rng = np.random.default_rng(3)
    pivot = np.array([0.2, -0.1, 1.0])
    p = pivot + rng.normal(scale=0.2, size=(60, 3))
    R_true = _rot([0.3, -1, 0.5], 25)
    q = (p - pivot) @ R_true.T + pivot
    R = kabsch_about(p, q, pivot)
    np.testing.assert_allclose(R, R_true, atol=1e-12)
    t = pivot - R @ pivot
    np.testing.assert_allclose(R @ pivot + t, pivot, atol=1e-15)
    # With a translated target the constrained fit still only rotates about the pivot.
    R2 = kabsch_about(p, q + np.array([0.05, 0, 0]), pivot)
    assert np.linalg.det(R2) == pytest.approx(1.0)


def test_icp_error_non_increasing_with_fixed_target() -> None:
    rng = np.random.default_rng(4)
    target = _cylinder(rng, 3000)
    source = transform_points(rigid_transform(_rot([1, 1, 0], 15), np.array([0.03, -0.02, 0.04])), target)
    source = source[rng.random(len(source)) < 0.5]
    cfg = ICPConfig(max_iterations=40, max_corr_dist_m=np.inf, trim_fraction=0.0, convergence_m=0.0)
    res = icp(source, target, PlainKDTree(target).query, cfg)
    assert len(res.errors) > 5
    assert np.all(np.diff(res.errors) <= 1e-12)
    # Theorem 3.1: the same holds with the clustered tree when each source point's cells stay fixed.
    tn = estimate_normals(target)
    tc = np.tile(np.array([[200, 40, 40]], np.uint8), (len(target), 1))
    tree = NCKDTree(target, tn, tc)
    sn, sc = estimate_normals(source), tc[: len(source)]
    res_nc = icp(source, target, lambda x: tree.query(x, sn, sc), cfg)
    assert np.all(np.diff(res_nc.errors) <= 1e-12)


@pytest.mark.parametrize("clustered", [False, True])
def test_icp_recovers_motion_of_noisy_partial_cylinder(clustered: bool) -> None:
    rng = np.random.default_rng(0)
    source = _cylinder(rng, 4000)
    R_true = _rot([1, 0.5, 0.2], 10)
    t_true = np.array([0.02, -0.015, 0.015])  # |t| = 2.9 cm
    assert np.linalg.norm(t_true) == pytest.approx(0.03, abs=1e-3)
    target = source @ R_true.T + t_true + rng.normal(scale=0.002, size=source.shape)
    target = target[rng.random(len(target)) < 0.25]  # 75% of the target points dropped
    # No trimming: on a near-symmetric limb, dropping the worst pairs (those at the ends, which pin
    # the sliding and rolling) lets trimmed ICP settle on a slid pose (~2 deg / 2 cm off here).
    cfg = ICPConfig(max_iterations=100, trim_fraction=0.0)
    if clustered:
        colors = np.tile(np.array([[180, 120, 90]], np.uint8), (len(target), 1))
        # Normals point away from the cylinder axis; the source gets its own, unmoved, normals.
        tree = NCKDTree(target, estimate_normals(target), colors)
        sn = estimate_normals(source)
        sc = np.tile(colors[:1], (len(source), 1))
        res = icp(source, target, lambda x: tree.query(x, sn, sc), cfg)
    else:
        res = icp(source, target, PlainKDTree(target).query, cfg)
    assert res.converged
    assert _angle_deg(res.T[:3, :3] @ R_true.T) < 1.0
    # Compare where the transform sends the cylinder's centre rather than t (t depends on the origin).
    centre = source.mean(axis=0)
    assert np.linalg.norm(transform_points(res.T, centre[None])[0] - (R_true @ centre + t_true)) < 0.005
    assert res.error_m < 0.007  # 2 mm noise plus ~9 mm spacing of the thinned target


def test_articulated_icp_keeps_joint_attached() -> None:
    rng = np.random.default_rng(6)
    link = _cylinder(rng, 3000)  # the joint sits at the base of the limb
    joint = np.array([0.0, 0.0, 0.0])
    R_true = _rot([1, 0, 0.3], 12)
    target = (link - joint) @ R_true.T + joint + rng.normal(scale=0.001, size=link.shape)
    target = target[rng.random(len(target)) < 0.25]
    res = icp(link, target, PlainKDTree(target).query, ICPConfig(max_iterations=50), pivot=joint)
    np.testing.assert_allclose(transform_points(res.T, joint[None])[0], joint, atol=1e-9)
    assert _angle_deg(res.T[:3, :3] @ R_true.T) < 1.0
    # A joint moved by the parent: T_init carries it there, the pivot is its new position.
    T_parent = rigid_transform(_rot([0, 0, 1], 20), np.array([0.1, 0.2, 0.0]))
    new_joint = transform_points(T_parent, joint[None])[0]
    target2 = transform_points(T_parent, target)
    res2 = icp(link, target2, PlainKDTree(target2).query, pivot=new_joint, T_init=T_parent)
    np.testing.assert_allclose(transform_points(res2.T, joint[None])[0], new_joint, atol=1e-9)


def test_too_few_pairs_returns_identity_unconverged() -> None:
    rng = np.random.default_rng(7)
    source = rng.normal(size=(100, 3))
    target = source[:5] + 0.01  # only five possible pairs, min_pairs is 10
    res = icp(source, target, PlainKDTree(target).query, ICPConfig(max_corr_dist_m=0.05))
    assert not res.converged
    np.testing.assert_array_equal(res.T, np.eye(4))
    assert res.iterations == 0 and res.errors == () and res.error_m == np.inf

    def nothing(x: F64) -> tuple[F64, npt.NDArray[np.int64]]:
        return np.full(len(x), np.inf), np.full(len(x), -1, dtype=np.int64)

    res = icp(source, target, nothing)
    assert not res.converged and np.array_equal(res.T, np.eye(4))


def test_multi_icp_matches_separate_icp_runs() -> None:
    """Batched ICP over three independent limbs (one free, two about joints) gives what three
    separate `icp` calls give: same transforms, errors, iteration and pair counts."""
    rng = np.random.default_rng(8)
    cfg = ICPConfig(max_iterations=30, max_corr_dist_m=0.08, trim_fraction=0.1)
    offsets = [np.array([0.0, 0.0, 0.0]), np.array([0.5, 0.0, 0.0]), np.array([0.0, 0.6, 0.0])]
    motions = [_rot([1, 0, 0.3], 10), _rot([0, 1, 0.2], -8), _rot([0.3, 0.2, 1], 15)]
    sources, targets = [], []
    for off, R in zip(offsets, motions, strict=True):
        link = _cylinder(rng, 400) + off
        tgt = (link - off) @ R.T + off + np.array([0.01, 0.0, 0.0]) + rng.normal(scale=0.002, size=link.shape)
        sources.append(link)
        targets.append(tgt[rng.random(len(tgt)) < 0.5])
    pivots = np.stack(offsets)
    articulated = np.array([False, True, True])
    target = np.concatenate(targets)
    tree = PlainKDTree(target)
    source = np.concatenate(sources)
    group = np.repeat(np.arange(3), [len(s) for s in sources])

    def find(x: F64, rows: npt.NDArray[np.int64] | None) -> tuple[F64, npt.NDArray[np.int64]]:
        return tree.query(x, max_dist_m=cfg.max_corr_dist_m)

    res = multi_icp(source, group, target, find, cfg, pivots, articulated)
    for k in range(3):
        one = icp(sources[k], target, tree.query, cfg, pivot=pivots[k] if articulated[k] else None)
        np.testing.assert_allclose(res.T[k], one.T, atol=1e-9)
        assert res.error_m[k] == pytest.approx(one.error_m, rel=1e-9)
        assert res.iterations[k] == one.iterations and res.pairs[k] == one.pairs
        assert bool(res.converged[k]) == one.converged
        assert one.iterations > 2  # a real multi-step problem, not a one-shot fit
    # The articulated groups kept their joints fixed.
    for k in (1, 2):
        np.testing.assert_allclose(transform_points(res.T[k], pivots[k][None])[0], pivots[k], atol=1e-9)


def _swing_twist_reference(R: F64, axis: F64, gain: float) -> F64:
    """Swing-twist by quaternions (scipy): the textbook decomposition limit_twist must match."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(R).as_quat()
    a = axis / np.linalg.norm(axis)
    qt = np.array([*((q[:3] @ a) * a), q[3]])
    qt /= np.linalg.norm(qt) * (1.0 if qt[3] >= 0 else -1.0)  # the twist angle in [-pi, pi]
    twist = Rotation.from_quat(qt)
    swing = Rotation.from_quat(q) * twist.inv()
    angle = 2.0 * np.arctan2(float(qt[:3] @ a), qt[3])
    out: F64 = (swing * Rotation.from_rotvec(a * angle * gain)).as_matrix()
    return out


@pytest.mark.parametrize("gain", [0.0, 0.5, 1.0])
def test_limit_twist_matches_the_quaternion_swing_twist(gain: float) -> None:
    from skelcomp_core.track.icp import limit_twist

    rng = np.random.default_rng(3)
    for _ in range(50):
        axis = rng.normal(size=3)
        R = _rot(rng.normal(size=3), float(rng.uniform(-150, 150)))
        out = limit_twist(R, axis, gain)
        np.testing.assert_allclose(out, _swing_twist_reference(R, axis, gain), atol=1e-9)
        a = axis / np.linalg.norm(axis)
        np.testing.assert_allclose(out @ a, R @ a, atol=1e-9)  # the swing is kept whatever the gain


def test_plane_steps_match_a_least_squares_gauss_newton_step() -> None:
    """One _plane_steps update is the least-squares solution of the linearised blended error,
    stacked row by row (plane row + sqrt(w) point rows), for a free and an articulated group."""
    from scipy.spatial.transform import Rotation

    from skelcomp_core.track.icp import _plane_steps

    rng = np.random.default_rng(1)
    p = rng.normal(size=(60, 3))
    q = p + 0.05 * rng.normal(size=p.shape)
    n = rng.normal(size=p.shape)
    n /= np.linalg.norm(n, axis=1)[:, None]
    slot = np.repeat([0, 1], 30)
    centre = np.array([p[:30].mean(axis=0), [0.3, 0.1, 0.2]])
    articulated = np.array([False, True])
    w = 0.3
    R, t, step = _plane_steps(p, q, n, np.array([30, 30]), centre, articulated, w)
    for k in range(2):
        d, r, nk = p[slot == k] - centre[k], (p - q)[slot == k], n[slot == k]
        rows, e = [], []
        for di, ri, ni in zip(d, r, nk, strict=True):
            rows.append(np.r_[np.cross(di, ni), ni])
            e.append(ri @ ni)
            skew = np.array([[0, -di[2], di[1]], [di[2], 0, -di[0]], [-di[1], di[0], 0]])
            rows.extend(np.sqrt(w) * np.hstack([-skew, np.eye(3)]))
            e.extend(np.sqrt(w) * ri)
        J, ev = np.array(rows), np.array(e)
        x = -np.linalg.lstsq(J[:, :3] if articulated[k] else J, ev, rcond=None)[0]
        v = np.zeros(3) if articulated[k] else x[3:]
        Rk = Rotation.from_rotvec(x[:3]).as_matrix()
        np.testing.assert_allclose(R[k], Rk, atol=1e-12)
        np.testing.assert_allclose(t[k], centre[k] + v - Rk @ centre[k], atol=1e-12)
        moved = p[slot == k] @ R[k].T + t[k] - p[slot == k]
        assert step[k] == pytest.approx(np.sqrt(np.mean(np.sum(moved**2, axis=1))), rel=1e-9)


@dataclass(frozen=True)
class _TwoLimbs:
    """Two noisy partial cylinders moved from their model poses, with nearest-neighbour pairs: a
    free limb (group 0) and one articulated about its joint (group 1)."""

    source: F64
    group: npt.NDArray[np.int64]
    target: F64
    target_n: F64
    pivots: F64
    articulated: npt.NDArray[np.bool_]
    find: GroupCorrespondenceFn
    true_axes: F64  # (2, 3)
    true_mids: F64  # (2, 3) where each limb's model points should end up, on average


def _two_limbs(seed: int) -> _TwoLimbs:
    rng = np.random.default_rng(seed)
    offsets = [np.zeros(3), np.array([0.5, 0.0, 0.0])]
    motions = [_rot([1, 0, 0.3], 8), _rot([0, 1, 0.2], -10)]
    shift = np.array([0.015, -0.01, 0.0])
    sources, targets, normals, mids = [], [], [], []
    for k, (off, R) in enumerate(zip(offsets, motions, strict=True)):
        dense = _cylinder(rng, 3000)
        nrm = dense * np.array([1.0, 1.0, 0.0])
        nrm /= np.linalg.norm(nrm, axis=1)[:, None]
        moved = dense @ R.T + off + (shift if k == 0 else 0.0)
        targets.append(moved + rng.normal(scale=0.002, size=moved.shape))
        normals.append(nrm @ R.T)
        sources.append(_cylinder(rng, 300) + off)
        mids.append((sources[k] - off) @ R.T + off + (shift if k == 0 else 0.0))
    target = np.concatenate(targets)
    tree = PlainKDTree(target)

    def find(x: F64, rows: npt.NDArray[np.int64] | None) -> tuple[F64, npt.NDArray[np.int64]]:
        return tree.query(x, max_dist_m=0.08)

    z = np.array([0.0, 0.0, 1.0])
    return _TwoLimbs(
        np.concatenate(sources), np.repeat([0, 1], 300), target, np.concatenate(normals), np.stack(offsets),
        np.array([False, True]), find, np.stack([R @ z for R in motions]),
        np.stack([m.mean(axis=0) for m in mids]),
    )  # fmt: skip


def _axis_error_deg(limbs: _TwoLimbs, res: MultiICPResult, k: int) -> float:
    axis = res.T[k][:3, :3] @ np.array([0.0, 0.0, 1.0])
    return float(np.degrees(np.arccos(np.clip(axis @ limbs.true_axes[k], -1, 1))))


def _placed(limbs: _TwoLimbs, res: MultiICPResult, k: int) -> float:
    """How far limb k's model points land from where they should, on average (metres)."""
    src = limbs.source[limbs.group == k]
    return float(np.linalg.norm(transform_points(res.T[k], src).mean(axis=0) - limbs.true_mids[k]))


_BASE = ICPConfig(max_iterations=60, max_corr_dist_m=0.08, trim_fraction=0.1, convergence_m=1e-3)
_PLANE = replace(_BASE, point_to_plane=True, point_weight=0.3)


def _run(limbs: _TwoLimbs, cfg: ICPConfig) -> MultiICPResult:
    return multi_icp(
        limbs.source,
        limbs.group,
        limbs.target,
        limbs.find,
        cfg,
        limbs.pivots,
        limbs.articulated,
        limbs.target_n,
    )


@pytest.mark.parametrize("seed", [5, 6, 7])
def test_point_to_plane_finds_the_axis_better_in_fewer_steps(seed: int) -> None:
    """Noisy partial cylinders, nearest-neighbour pairs, the tracker's loose stop (1 mm): point-to-
    plane steps stop sooner and leave the limb axis closer to the truth (within 0.5 degrees) than
    Kabsch steps; both place the limb within 1 cm (a cylinder may slide along itself), and the
    articulated group keeps its joint fixed."""
    limbs = _two_limbs(seed)
    point = _run(limbs, _BASE)  # normals unused
    plane = _run(limbs, _PLANE)
    axis_err = {"point": 0.0, "plane": 0.0}
    for k in range(2):
        for name, res in (("point", point), ("plane", plane)):
            err = _axis_error_deg(limbs, res, k)
            axis_err[name] += err
            assert name == "point" or err < 0.5
            assert _placed(limbs, res, k) < 0.01
    assert axis_err["plane"] < axis_err["point"]
    assert plane.iterations.sum() < point.iterations.sum()
    np.testing.assert_allclose(
        transform_points(plane.T[1], limbs.pivots[1][None])[0], limbs.pivots[1], atol=1e-9
    )


@pytest.mark.parametrize("seed", [5, 6, 7])
def test_over_relaxed_plane_steps_get_there_in_fewer_updates(seed: int) -> None:
    """Steps of 1.3x the Gauss-Newton step (the tracker's setting) stop after fewer updates than
    plain ones, with the axes within 0.5 degrees and the limbs within 1 cm, the joint fixed."""
    limbs = _two_limbs(seed)
    plain = _run(limbs, _PLANE)
    relaxed = _run(limbs, replace(_PLANE, relaxation=1.3))
    assert relaxed.converged.all() and plain.converged.all()
    assert relaxed.iterations.sum() < plain.iterations.sum()
    for k in range(2):
        assert _axis_error_deg(limbs, relaxed, k) < 0.5
        assert _placed(limbs, relaxed, k) < 0.01
    np.testing.assert_allclose(
        transform_points(relaxed.T[1], limbs.pivots[1][None])[0], limbs.pivots[1], atol=1e-9
    )


def test_relaxation_is_checked() -> None:
    with pytest.raises(ValueError, match="relaxation"):
        ICPConfig(relaxation=2.0)
    with pytest.raises(ValueError, match="relaxation"):
        ICPConfig(relaxation=0.9)


def test_give_up_stops_a_group_where_it_is() -> None:
    """A group that give_up names stops at once: its update count is where it gave up, and the
    other groups run on unaffected (same result as without it)."""
    rng = np.random.default_rng(9)
    cfg = ICPConfig(max_iterations=30, max_corr_dist_m=0.08, trim_fraction=0.1, convergence_m=1e-6)
    links = [_cylinder(rng, 300), _cylinder(rng, 300) + np.array([0.5, 0.0, 0.0])]
    target = np.concatenate([(s - s.mean(0)) @ _rot([1, 0, 0], 12).T + s.mean(0) for s in links])
    tree = PlainKDTree(target)
    source = np.concatenate(links)
    group = np.repeat([0, 1], 300)
    pivots = np.stack([s.mean(0) for s in links])
    free = np.array([False, False])

    def find(x: F64, rows: npt.NDArray[np.int64] | None) -> tuple[F64, npt.NDArray[np.int64]]:
        return tree.query(x, max_dist_m=cfg.max_corr_dist_m)

    full = multi_icp(source, group, target, find, cfg, pivots, free)
    assert full.iterations.min() > 3
    cut = multi_icp(
        source, group, target, find, cfg, pivots, free, give_up=lambda u, p, e: (u >= 3) & (np.arange(2) == 1)
    )
    assert cut.iterations[1] == 3 and not cut.converged[1]
    np.testing.assert_allclose(cut.T[0], full.T[0], atol=1e-12)
    assert cut.iterations[0] == full.iterations[0]


def test_group_inliers_keep_each_groups_best_share() -> None:
    """Per group, the pairs kept are exactly its best ceil(0.9 n) matched pairs within range, against
    a per-group full sort (unmatched and out-of-range pairs never count)."""
    from skelcomp_core.track.icp import _group_inliers

    rng = np.random.default_rng(3)
    counts = [0, 1, 7, 40, 333]
    group = np.repeat(np.arange(len(counts)), counts)
    dist = rng.uniform(0.0, 0.12, group.size)
    idx = np.where(rng.random(group.size) < 0.1, -1, rng.integers(0, 50, group.size))
    cfg = ICPConfig(max_corr_dist_m=0.1, trim_fraction=0.1)
    kept = _group_inliers(dist, idx, group, len(counts), cfg)
    assert np.all(np.diff(kept) > 0)
    expected = []
    for u in range(len(counts)):
        ok = np.flatnonzero((group == u) & (idx >= 0) & (dist <= 0.1))
        best = ok[np.argsort(dist[ok])][: int(np.ceil(0.9 * ok.size))]
        expected.extend(best.tolist())
    np.testing.assert_array_equal(kept, np.sort(expected))
