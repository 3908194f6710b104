from __future__ import annotations

import colorsys
import math

import numpy as np
import numpy.typing as npt
import pytest
from scipy.spatial import cKDTree

from skelcomp_core.track.nckdtree import (
    ClusterConfig,
    NCKDTree,
    NeighbourCache,
    PlainKDTree,
    cell_coordinates,
    cell_ids,
    colour_cells,
    colour_count,
    estimate_normals,
    flat_cell_id,
    rgb_to_hs,
)

F64 = npt.NDArray[np.float64]
U8 = npt.NDArray[np.uint8]


def _ref_cell(n: F64, rgb: U8, cfg: ClusterConfig) -> tuple[int, int, int, int]:
    """Independent scalar re-implementation of the binning documented in nckdtree."""
    x, y, z = (float(v) for v in n / np.linalg.norm(n))
    lat = math.asin(max(-1.0, min(1.0, z)))
    lat_bin = min(int((lat + math.pi / 2) / math.pi * cfg.normal_lat_bins), cfg.normal_lat_bins - 1)
    lon_bin = int((math.atan2(y, x) + math.pi) / (2 * math.pi) * cfg.normal_lon_bins) % cfg.normal_lon_bins
    h, s, _ = colorsys.rgb_to_hsv(*(float(c) / 255.0 for c in rgb))
    if s < cfg.min_saturation:
        return lat_bin, lon_bin, 0, 0
    k = cfg.sat_bins - 1
    sat_bin = 1 + min(int((s - cfg.min_saturation) / (1 - cfg.min_saturation) * k), k - 1)
    return lat_bin, lon_bin, int(h * cfg.hue_bins) % cfg.hue_bins, sat_bin


def _ref_allowed(a: tuple[int, int, int, int], b: tuple[int, int, int, int], cfg: ClusterConfig) -> bool:
    r = cfg.neighbour_rings

    def circ(i: int, j: int, n: int) -> int:
        d = abs(i - j) % n
        return min(d, n - d)

    hue_ok = a[3] == 0 or b[3] == 0 or circ(a[2], b[2], cfg.hue_bins) <= r
    return (
        abs(a[0] - b[0]) <= r
        and circ(a[1], b[1], cfg.normal_lon_bins) <= r
        and hue_ok
        and abs(a[3] - b[3]) <= r
    )


def _random_cloud(rng: np.random.Generator, n: int, cfg: ClusterConfig) -> tuple[F64, F64, U8]:
    pts = rng.uniform(-1.0, 1.0, (n, 3))
    nrm = rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    col = rng.integers(0, 256, (n, 3)).astype(np.uint8)
    grey = rng.random(n) < 0.2  # plenty of near-grey points too
    col[grey] = np.clip(col[grey, :1].astype(int) + rng.integers(-8, 9, (int(grey.sum()), 3)), 0, 255)
    # Drop points sitting on an exact bin edge, where two float implementations may round differently.
    hue, sat = rgb_to_hs(col)
    k = cfg.sat_bins - 1
    sat_pos = (sat - cfg.min_saturation) / (1 - cfg.min_saturation) * k
    edge = (np.abs(hue * cfg.hue_bins - np.round(hue * cfg.hue_bins)) < 1e-9) | (
        np.abs(sat_pos - np.round(sat_pos)) < 1e-9
    )
    return pts[~edge], nrm[~edge], col[~edge]


def _brute_force(
    tp: F64, tn: F64, tc: U8, qp: F64, qn: F64, qc: U8, cfg: ClusterConfig, max_dist: float = np.inf
) -> tuple[F64, npt.NDArray[np.int64]]:
    tcells = [_ref_cell(tn[i], tc[i], cfg) for i in range(len(tp))]
    qcells = [_ref_cell(qn[i], qc[i], cfg) for i in range(len(qp))]
    allowed = np.array([[_ref_allowed(a, b, cfg) for b in tcells] for a in qcells], dtype=bool)
    d = np.linalg.norm(qp[:, None, :] - tp[None, :, :], axis=2)
    d[~allowed] = np.inf
    j = np.argmin(d, axis=1)
    dist = d[np.arange(len(qp)), j]
    idx = np.where(dist <= max_dist, j, -1)
    return np.where(idx >= 0, dist, np.inf), idx.astype(np.int64)


def test_rgb_to_hs_matches_colorsys() -> None:
    rng = np.random.default_rng(1)
    col = rng.integers(0, 256, (500, 3)).astype(np.uint8)
    col[:4] = [[0, 0, 0], [255, 255, 255], [128, 128, 128], [255, 0, 0]]
    hue, sat = rgb_to_hs(col)
    ref = np.array([colorsys.rgb_to_hsv(*(c / 255.0)) for c in col.astype(float)])
    np.testing.assert_allclose(sat, ref[:, 1], atol=1e-12)
    dh = np.abs(hue - ref[:, 0])
    np.testing.assert_allclose(np.minimum(dh, 1 - dh), 0, atol=1e-12)
    assert np.all((hue >= 0) & (hue < 1))


def test_cell_coordinates_match_reference() -> None:
    cfg = ClusterConfig()
    tp, tn, tc = _random_cloud(np.random.default_rng(2), 2000, cfg)
    tree = NCKDTree(tp, tn, tc, cfg)
    ref = np.array([_ref_cell(tn[i], tc[i], cfg) for i in range(len(tp))])
    np.testing.assert_array_equal(tree.cells, ref)
    assert tree.n_nonempty_cells > 100  # the random cloud really exercises many cells


@pytest.mark.parametrize(
    "cfg",
    [ClusterConfig(), ClusterConfig(neighbour_rings=0), ClusterConfig(neighbour_rings=2, sat_bins=3)],
)
def test_query_equals_restricted_brute_force(cfg: ClusterConfig) -> None:
    rng = np.random.default_rng(3)
    tp, tn, tc = _random_cloud(rng, 2000, cfg)
    qp, qn, qc = _random_cloud(rng, 400, cfg)
    tree = NCKDTree(tp, tn, tc, cfg)
    dist, idx = tree.query(qp, qn, qc)
    ref_d, ref_i = _brute_force(tp, tn, tc, qp, qn, qc, cfg)
    np.testing.assert_array_equal(idx, ref_i)
    np.testing.assert_allclose(dist, ref_d, rtol=1e-12)
    # Restricting cells can only lengthen the nearest distance compared with the plain tree.
    plain_d, _ = PlainKDTree(tp).query(qp)
    assert np.all(dist >= plain_d - 1e-12)


def _normal(lat_deg: float, lon_deg: float) -> F64:
    la, lo = np.radians(lat_deg), np.radians(lon_deg)
    return np.array([np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)])


def test_longitude_wraps_around() -> None:
    cfg = ClusterConfig()  # 8 longitude bins of 45 degrees; bin 0 starts at -180
    red = np.array([[255, 0, 0]], np.uint8)
    # Target normal just below +180 degrees (last bin), query just above -180 (first bin).
    tree = NCKDTree(np.zeros((1, 3)), _normal(10, 179)[None], red, cfg)
    assert tree.cells[0, 1] == cfg.normal_lon_bins - 1
    d, i = tree.query(np.array([[0.5, 0.0, 0.0]]), _normal(10, -179)[None], red)
    assert i[0] == 0 and d[0] == pytest.approx(0.5)
    # Two bins away (around -90 + ...) is not a neighbour.
    d, i = tree.query(np.array([[0.5, 0.0, 0.0]]), _normal(10, -100)[None], red)
    assert i[0] == -1 and d[0] == np.inf


def test_grey_points_ignore_hue() -> None:
    cfg = ClusterConfig()
    n = np.tile(_normal(0, 0), (3, 1))
    pts = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]])
    cols = np.array([[120, 120, 125], [255, 0, 0], [0, 0, 255]], np.uint8)  # grey, red, blue
    tree = NCKDTree(pts, n, cols, cfg)
    assert tree.cells[0, 2] == 0 and tree.cells[0, 3] == 0
    q = np.array([[2.1, 0, 0], [2.1, 0, 0], [1.05, 0, 0]])
    qcol = np.array([[60, 60, 60], [255, 0, 0], [0, 255, 0]], np.uint8)  # grey, red, green
    _, idx = tree.query(q, np.tile(_normal(0, 0), (3, 1)), qcol)
    # Grey matches any hue (blue is nearest); red skips blue (hue bin 4 vs 0) for the red point;
    # green (hue bin 2, two bins from both red and blue) skips the much nearer red and takes grey.
    np.testing.assert_array_equal(idx, [2, 1, 0])


def test_max_dist_is_inclusive_and_marks_misses() -> None:
    cfg = ClusterConfig()
    rng = np.random.default_rng(4)
    tp, tn, tc = _random_cloud(rng, 1000, cfg)
    qp, qn, qc = _random_cloud(rng, 300, cfg)
    tree = NCKDTree(tp, tn, tc, cfg)
    dist, idx = tree.query(qp, qn, qc, max_dist_m=0.3)
    ref_d, ref_i = _brute_force(tp, tn, tc, qp, qn, qc, cfg, max_dist=0.3)
    np.testing.assert_array_equal(idx, ref_i)
    np.testing.assert_allclose(dist, ref_d)
    assert np.any(idx == -1) and np.any(idx >= 0)
    assert np.all(np.isinf(dist[idx == -1])) and np.all(dist[idx >= 0] <= 0.3)
    # A neighbour at exactly max_dist counts.
    t1 = NCKDTree(np.zeros((1, 3)), _normal(0, 0)[None], tc[:1], cfg)
    d, i = t1.query(np.array([[0.25, 0.0, 0.0]]), _normal(0, 0)[None], tc[:1], max_dist_m=0.25)
    assert i[0] == 0 and d[0] == 0.25


def test_empty_query_and_empty_target() -> None:
    cfg = ClusterConfig()
    tp, tn, tc = _random_cloud(np.random.default_rng(5), 100, cfg)
    tree = NCKDTree(tp, tn, tc, cfg)
    d, i = tree.query(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3), np.uint8))
    assert d.shape == (0,) and i.shape == (0,) and i.dtype == np.int64
    empty = NCKDTree(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3), np.uint8), cfg)
    d, i = empty.query(tp[:5], tn[:5], tc[:5])
    assert np.all(i == -1) and np.all(np.isinf(d))
    d, i = PlainKDTree(np.zeros((0, 3))).query(tp[:5])
    assert np.all(i == -1) and np.all(np.isinf(d))


def test_plain_tree_equals_ckdtree() -> None:
    rng = np.random.default_rng(6)
    tp = rng.uniform(-1, 1, (2000, 3))
    qp = rng.uniform(-1.2, 1.2, (500, 3))
    plain = NCKDTree.plain(tp)
    assert isinstance(plain, PlainKDTree)
    d, i = plain.query(qp, None, None)
    ref_d, ref_i = cKDTree(tp).query(qp)
    np.testing.assert_array_equal(i, ref_i)
    np.testing.assert_allclose(d, ref_d)
    d, i = plain.query(qp, max_dist_m=0.05)
    np.testing.assert_array_equal(i, np.where(ref_d <= 0.05, ref_i, -1))


def test_estimate_normals_sphere_and_viewpoints() -> None:
    rng = np.random.default_rng(7)
    u = rng.normal(size=(3000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    pts = 0.5 * u + np.array([1.0, 2.0, 3.0])
    n = estimate_normals(pts, k=12)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-12)
    assert np.min(np.einsum("ij,ij->i", n, u)) > 0.95  # outward from the centroid
    # Viewpoints inside the sphere flip every normal inwards.
    n_in = estimate_normals(pts, k=12, viewpoints=np.tile([1.0, 2.0, 3.0], (3000, 1)))
    np.testing.assert_allclose(n_in, -n, atol=1e-12)


def test_fast_query_with_one_candidate_equals_exact_cell_search() -> None:
    """With k = 1 almost every point needs the exact fallback; the answers must not change."""
    rng = np.random.default_rng(11)
    pts = rng.random((1500, 3))
    nrm = rng.standard_normal((1500, 3))
    col = rng.integers(0, 256, (1500, 3), dtype=np.uint8)
    tree = NCKDTree(pts, nrm, col)
    q = rng.random((400, 3))
    qn = rng.standard_normal((400, 3))
    qc = rng.integers(0, 256, (400, 3), dtype=np.uint8)
    d_fast, i_fast = tree.query(q, qn, qc, 0.2, candidates=1)
    d_ref, i_ref = tree.query_cells(q, qn, qc, 0.2)
    np.testing.assert_array_equal(i_fast, i_ref)
    np.testing.assert_allclose(d_fast, d_ref)
    # Without the fallback, answers are a subset: found ones are right, the rest are misses.
    _, i_inexact = tree.query(q, qn, qc, 0.2, candidates=1, exact=False)
    found = i_inexact >= 0
    np.testing.assert_array_equal(i_inexact[found], i_ref[found])
    assert found.sum() < (i_ref >= 0).sum()


@pytest.mark.parametrize("clustered", [True, False])
def test_neighbour_cache_equals_tree_query_as_points_move(clustered: bool) -> None:
    """The cache answers exactly what a fresh k-candidate query would, while the query points drift
    step by step (as in ICP) until most have left their cached neighbourhood."""
    cfg = ClusterConfig()
    rng = np.random.default_rng(9)
    tp, tn, tc = _random_cloud(rng, 3000, cfg)
    qp, qn, qc = _random_cloud(rng, 300, cfg)
    qp = qp * 0.5  # inside the target cloud, so most queries have neighbours
    tree: NCKDTree | PlainKDTree = NCKDTree(tp, tn, tc, cfg) if clustered else PlainKDTree(tp)
    k, max_d = 6, 0.15
    qcells = NCKDTree(qp, qn, qc, cfg).cells if clustered else None
    cache = NeighbourCache(tree, k, max_d, margin_m=0.02)
    cache.bind(qp, qcells)
    x = qp.copy()
    drift = rng.normal(scale=0.01, size=qp.shape)
    for step in range(12):
        rows = np.flatnonzero(rng.random(len(x)) < 0.8)  # some rows stop iterating, as in ICP
        x[rows] += drift[rows]
        d, j = cache.query(x[rows], rows)
        if clustered:
            assert isinstance(tree, NCKDTree)
            ref_d, ref_j = tree.query(x[rows], qn[rows], qc[rows], max_d, k, exact=False)
        else:
            ref_d, ref_j = tree.query(x[rows], max_dist_m=max_d)
        np.testing.assert_array_equal(j, ref_j, err_msg=f"step {step}")
        np.testing.assert_allclose(d, ref_d, rtol=1e-12)
    assert cache.rebinds > 0  # the drift really forced re-binding
    assert cache.rebinds < 12 * len(x)  # and the cache really answered most queries


def test_neighbour_cache_refresh_keeps_answers_until_points_move_far() -> None:
    """With refresh_m, rows moved less than it are never searched again: each answer is a cached,
    allowed target at the distance reported, and mostly the tree's own; once every row has moved
    farther, the answers are exactly the tree's again."""
    cfg = ClusterConfig()
    rng = np.random.default_rng(4)
    tp, tn, tc = _random_cloud(rng, 3000, cfg)
    qp, qn, qc = _random_cloud(rng, 300, cfg)
    qp = qp * 0.5
    tree = NCKDTree(tp, tn, tc, cfg)
    k, max_d = 6, 0.15
    qcells = NCKDTree(qp, qn, qc, cfg).cells
    cache = NeighbourCache(tree, k, max_d, margin_m=0.02, refresh_m=0.01)
    cache.bind(qp, qcells)
    unit = rng.normal(size=qp.shape)
    unit /= np.linalg.norm(unit, axis=1)[:, None]
    x = qp + 0.004 * unit  # within refresh_m
    d, j = cache.query(x)
    assert cache.rebinds == 0
    hit = j >= 0
    np.testing.assert_allclose(d[hit], np.linalg.norm(x[hit] - tp[j[hit]], axis=1), rtol=1e-12)
    assert np.all(d[hit] <= max_d) and np.all(np.isinf(d[~hit]))
    ref_d, ref_j = tree.query(x, qn, qc, max_d, k, exact=False)
    assert np.mean(j == ref_j) > 0.9
    x = qp + 0.03 * unit  # every row past refresh_m
    d, j = cache.query(x)
    ref_d, ref_j = tree.query(x, qn, qc, max_d, k, exact=False)
    assert cache.rebinds > 0
    np.testing.assert_array_equal(j, ref_j)
    np.testing.assert_allclose(d, ref_d, rtol=1e-12)
    with pytest.raises(ValueError, match="refresh_m"):
        NeighbourCache(tree, k, max_d, margin_m=0.02, refresh_m=-1.0)


@pytest.mark.parametrize(
    "cfg", [ClusterConfig(), ClusterConfig(normal_lat_bins=3, normal_lon_bins=5, hue_bins=7, sat_bins=3)]
)
def test_compiled_cell_ids_equal_cell_coordinates(cfg: ClusterConfig) -> None:
    """The compiled ids bin by comparisons instead of asin/atan2: the same cells, axis-aligned and
    unnormalized normals included; and the flat id is normal cell x colour cells + colour cell."""
    rng = np.random.default_rng(2)
    n = rng.normal(size=(50000, 3)) * rng.uniform(0.1, 3.0, (50000, 1))
    n[:8] = [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1], [-1, -0.0, 0], [-2, 0.0, 0]]
    c = rng.integers(0, 256, (50000, 3), dtype=np.uint8)
    c[:100] = c[:100, :1]  # greys
    ref = flat_cell_id(cell_coordinates(n, c, cfg), cfg)
    np.testing.assert_array_equal(cell_ids(n, c, cfg), ref)
    np.testing.assert_array_equal(ref % colour_count(cfg), colour_cells(c, cfg))
    with pytest.raises(ValueError, match="non-zero"):
        cell_ids(np.zeros((1, 3)), c[:1], cfg)
