"""The compiled tree-depth ICP equals `multi_icp` with a `NeighbourCache`, step for step."""

from __future__ import annotations

from functools import partial

import numpy as np
import numpy.typing as npt
import pytest

from skelcomp_core.track.articp import _give_up
from skelcomp_core.track.icp import ICPConfig, multi_icp
from skelcomp_core.track.levelicp import Rivals, fit_level, make_targets, place
from skelcomp_core.track.nckdtree import (
    ClusterConfig,
    NCKDTree,
    NeighbourCache,
    PlainKDTree,
    cell_coordinates,
    cell_ids,
    colour_cells,
    compatibility_table,
)

F64 = npt.NDArray[np.float64]


def _rot(rng: np.random.Generator, deg: float) -> F64:
    a = rng.normal(size=3)
    a /= np.linalg.norm(a)
    th = np.radians(deg)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    out: F64 = np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K
    return out


def _limbs(rng: np.random.Generator, n_links: int, per_link: int) -> tuple[F64, F64, npt.NDArray[np.uint8]]:
    """Noisy partial cylinders (limbs) with outward normals and two-tone colours, one per link."""
    pts, nrm, col = [], [], []
    for i in range(n_links):
        th = rng.uniform(0, np.radians(260), per_link)
        z = rng.uniform(0, 0.35, per_link)
        r = 0.05 + 0.01 * i
        p = np.stack([r * np.cos(th), r * np.sin(th), z], axis=1)
        n = np.stack([np.cos(th), np.sin(th), np.zeros_like(th)], axis=1)
        R = _rot(rng, 180 * rng.random())
        pts.append(p @ R.T + [0.4 * i, 0.0, 1.0])
        nrm.append(n @ R.T)
        c = np.where((z > 0.17)[:, None], [200, 40, 40], [40, 60, 190]) + rng.integers(-10, 10, (per_link, 3))
        col.append(np.clip(c, 0, 255).astype(np.uint8))
    return np.concatenate(pts), np.concatenate(nrm), np.concatenate(col)


@pytest.mark.parametrize(
    ("plane", "clustered", "refresh"),
    [(True, True, 0.01), (True, True, 0.0), (False, True, 0.01), (True, False, 0.01)],
)
def test_fit_level_equals_multi_icp_with_the_neighbour_cache(
    plane: bool, clustered: bool, refresh: float
) -> None:
    rng = np.random.default_rng(3)
    cfg = ClusterConfig()
    q, qn, qc = _limbs(rng, 4, 1500)
    q += rng.normal(scale=0.004, size=q.shape)
    # Model points: a sample of each limb, moved off by a small rigid motion (each its own group),
    # plus a second start of limb 1 further off (a rival that gives up), all sorted by group.
    groups, src, nrm, col = [], [], [], []
    for g, (i, deg, shift) in enumerate(
        [(0, 4, 0.02), (1, 6, 0.015), (2, 3, 0.01), (3, 5, 0.02), (1, 25, 0.05)]
    ):
        pick = rng.choice(np.arange(1500 * i, 1500 * (i + 1)), 300, replace=False)
        R = _rot(rng, deg)
        c = q[pick].mean(axis=0)
        # Noise of their own: never an exact copy, whose pairs would all end up 1e-16 apart.
        noise = rng.normal(scale=0.003, size=(300, 3))
        src.append((q[pick] + noise - c) @ R.T + c + rng.normal(scale=shift, size=3))
        nrm.append(qn[pick] @ R.T)
        col.append(qc[pick])
        groups.append(np.full(300, g))
    src_a, nrm_a, col_a, grp = (
        np.concatenate(src),
        np.concatenate(nrm),
        np.concatenate(col),
        np.concatenate(groups),
    )
    pivots = np.array([s.mean(axis=0) + np.array([0.0, 0.0, -0.15]) for s in src])
    articulated = np.array([False, True, True, True, True])
    available = rng.random(len(q)) > 0.05
    icp_cfg = ICPConfig(
        max_iterations=20, max_corr_dist_m=0.08, trim_fraction=0.1, min_pairs=12, convergence_m=5e-4,
        point_to_plane=plane, point_weight=0.3, relaxation=1.3,
    )  # fmt: skip
    rivals = Rivals(True, np.array([-1, -1, -1, -1, 1]), np.array([20, 20, 5, 20, 20]), 4, 1.15)
    tree: NCKDTree | PlainKDTree = NCKDTree(q, qn, qc, cfg) if clustered else PlainKDTree(q)
    cache = NeighbourCache(tree, 8, icp_cfg.max_corr_dist_m, 0.02, refresh)
    cache.bind(src_a, cell_coordinates(nrm_a, col_a, cfg) if clustered else None, available)
    give_up = partial(_give_up, rival=rivals.rival, cap=rivals.cap, patience=4, gain=1.15)
    ref = multi_icp(src_a, grp, q, cache.query, icp_cfg, pivots, articulated, qn, give_up)

    cells = cell_ids(qn, qc, cfg) if clustered else None
    targets = make_targets(q, qn, cells, compatibility_table(cfg) if clustered else None)
    src_cells = cell_ids(nrm_a, col_a, cfg) if clustered else np.zeros(len(src_a), np.int64)
    res, rebinds = fit_level(
        src_a, grp, src_cells, targets, available, icp_cfg, pivots, articulated, rivals, 8, 0.02, refresh
    )
    np.testing.assert_array_equal(res.iterations, ref.iterations)
    np.testing.assert_array_equal(res.pairs, ref.pairs)
    np.testing.assert_array_equal(res.converged, ref.converged)
    np.testing.assert_allclose(res.T, ref.T, atol=1e-9)
    np.testing.assert_allclose(res.error_m, ref.error_m, atol=1e-12)
    assert rebinds == cache.rebinds > 0
    assert res.iterations[2] <= 5 and res.iterations.max() > 5  # the cap held, others ran longer
    assert res.error_m[:4].max() < 0.02  # the limbs were found: errors at the noise level, not the offsets
    if plane and clustered and refresh > 0:
        # Coarse to fine (every 4th point first, then all; TrackerConfig.matching.coarse_stride): the same
        # limbs found, at the same errors, within the fits' noise of the one-phase poses.
        res4, _ = fit_level(
            src_a, grp, src_cells, targets, available, icp_cfg, pivots, articulated, rivals, 8, 0.02,
            refresh, 4, 2e-3,
        )  # fmt: skip
        moved = np.einsum("nij,nj->ni", res.T[grp, :3, :3], src_a) + res.T[grp, :3, 3]
        moved4 = np.einsum("nij,nj->ni", res4.T[grp, :3, :3], src_a) + res4.T[grp, :3, 3]
        d = np.linalg.norm(moved4 - moved, axis=1)
        assert d[grp < 3].max() < 3e-3 and d[grp == 3].max() < 0.01  # limb 3: the noisiest fit
        assert np.isfinite(res4.error_m).all() and res4.iterations[2] <= 5
        np.testing.assert_allclose(res4.error_m[:4], res.error_m[:4], rtol=0.03)


def test_place_turns_points_and_normals_into_their_start_pose_cells() -> None:
    rng = np.random.default_rng(1)
    cfg = ClusterConfig()
    p, n, c = _limbs(rng, 2, 200)
    T = np.tile(np.eye(4), (2, 1, 1))
    T[:, :3, :3] = [_rot(rng, 40), _rot(rng, 120)]
    T[:, :3, 3] = rng.normal(size=(2, 3))
    rows = rng.choice(len(p), 150, replace=False)
    grp = np.sort(rng.integers(0, 2, 150))
    src, cells = place(p, n, colour_cells(c, cfg), rows, grp, T, cfg)
    R, t = T[grp, :3, :3], T[grp, :3, 3]
    np.testing.assert_allclose(src, np.einsum("nij,nj->ni", R, p[rows]) + t, atol=1e-12)
    np.testing.assert_array_equal(cells, cell_ids(np.einsum("nij,nj->ni", R, n[rows]), c[rows], cfg))
    _, none = place(p, n, colour_cells(c, cfg), rows, grp, T, None)
    assert not none.any()


def test_fit_level_rejects_unsorted_groups_and_a_wrong_mask() -> None:
    q = np.random.default_rng(0).random((50, 3))
    targets = make_targets(q, None, None, None)
    cfg = ICPConfig(min_pairs=3)
    with pytest.raises(ValueError, match="sorted"):
        fit_level(q[:4], np.array([1, 0, 0, 1]), np.zeros(4, np.int64), targets, np.ones(50, bool), cfg,
                  np.zeros((2, 3)), np.zeros(2, bool), None, 4, 0.02, 0.0)  # fmt: skip
    with pytest.raises(ValueError, match="available"):
        fit_level(q[:4], np.zeros(4, np.int64), np.zeros(4, np.int64), targets, np.ones(49, bool), cfg,
                  np.zeros((1, 3)), np.zeros(1, bool), None, 4, 0.02, 0.0)  # fmt: skip
