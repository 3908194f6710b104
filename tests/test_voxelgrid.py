"""The compiled voxel grid's k nearest neighbours are cKDTree's."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from skelcomp_core.track.voxelgrid import build_grid, knn


def _surface(rng: np.random.Generator, n: int) -> np.ndarray:
    """Points on a noisy ellipsoid shell (a body-like surface, 0.4 x 0.6 x 1.8 m)."""
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    out: np.ndarray = v * [0.2, 0.3, 0.9] + rng.normal(scale=0.005, size=(n, 3)) + [0.1, -0.4, 1.0]
    return out


@pytest.mark.parametrize(("k", "bound", "voxel"), [(8, 0.1, 0.03), (1, 0.05, 0.04), (12, 0.3, 0.02)])
def test_knn_equals_ckdtree(k: int, bound: float, voxel: float) -> None:
    rng = np.random.default_rng(k)
    pts = _surface(rng, 5000)
    # Queries near the surface, off it, and far outside the grid (nothing within the bound).
    q = np.vstack(
        [
            pts[rng.choice(len(pts), 2000)] + rng.normal(scale=0.02, size=(2000, 3)),
            rng.uniform(-1.5, 3.0, (500, 3)),
        ]
    )
    d, i = knn(build_grid(pts, voxel), q, k, bound)
    ref_d, ref_i = cKDTree(pts).query(q, k=k, distance_upper_bound=np.nextafter(bound, np.inf))
    ref_d, ref_i = ref_d.reshape(len(q), k), ref_i.reshape(len(q), k)
    np.testing.assert_array_equal(i, np.where(ref_i < len(pts), ref_i, -1))
    np.testing.assert_array_equal(np.isinf(d), np.isinf(ref_d))
    finite = np.isfinite(d)
    np.testing.assert_allclose(d[finite], ref_d[finite], rtol=1e-12)
    assert 0 < finite.mean() < 1  # some queries find fewer than k, or none


def test_bound_is_inclusive_and_small_clouds_pad_with_misses() -> None:
    pts = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]])
    d, i = knn(build_grid(pts), np.array([[0.0, 0.0, 0.0]]), 3, 0.1)
    np.testing.assert_array_equal(i, [[0, 1, -1]])
    np.testing.assert_allclose(d[0, :2], [0.0, 0.1])
    assert np.isinf(d[0, 2])
    d, i = knn(build_grid(np.zeros((0, 3))), np.zeros((2, 3)), 2, 0.1)
    assert np.all(i == -1) and np.all(np.isinf(d))


def test_a_wide_cloud_gets_larger_voxels_not_a_huge_grid() -> None:
    pts = np.array([[0.0, 0.0, 0.0], [50.0, 50.0, 50.0], [0.01, 0.0, 0.0]])
    g = build_grid(pts, 0.03)
    assert int(np.prod(g.dims)) <= 2_000_000 and g.voxel_m > 0.03
    _, i = knn(g, pts[:1], 2, 1.0)
    np.testing.assert_array_equal(i, [[0, 2]])


def test_bad_input_is_rejected() -> None:
    with pytest.raises(ValueError, match="finite"):
        build_grid(np.array([[0.0, np.nan, 0.0]]))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        build_grid(np.zeros((4, 2)))
    g = build_grid(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="bound"):
        knn(g, np.zeros((1, 3)), 2, np.inf)
