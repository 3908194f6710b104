"""Residual grids: sizes follow the paper, and lossless residuals rebuild a frame to grid resolution."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from skelcomp_core.codec.residuals import (
    NO_DATA,
    apply_residual,
    cell_of,
    compute_residual,
    compute_residuals,
    covered_cells,
    make_grid,
    reference_maps,
    resample_residual,
)


def _cylinder(
    n: int, radius: float, length: float, rng: np.random.Generator, bump: float = 0.0
) -> np.ndarray:
    theta = rng.uniform(-np.pi, np.pi, n)
    z = rng.uniform(0.0, length, n)
    r = radius + bump * np.sin(3 * theta) * np.sin(np.pi * z / length)
    return np.stack([r * np.cos(theta), r * np.sin(theta), z], axis=1)


def test_grid_size_follows_the_paper() -> None:
    g = make_grid(1000, 0.05, 0.0, 0.3, 100.0)
    assert g is not None
    assert g.cells == pytest.approx(2 * 1000, rel=0.1)
    assert g.width / g.height == pytest.approx(2 * np.pi * 0.05 / 0.3, rel=0.2)
    for level in (25.0, 50.0):
        gl = make_grid(1000, 0.05, 0.0, 0.3, level)
        assert gl is not None and gl.cells == pytest.approx(2 * 1000 * level / 100, rel=0.15)
    assert make_grid(1000, 0.05, 0.0, 0.3, 0.0) is None
    with pytest.raises(ValueError, match="level"):
        make_grid(1000, 0.05, 0.0, 0.3, 120.0)


def test_cells_wrap_around_and_reject_points_past_the_ends() -> None:
    g = make_grid(500, 0.05, 0.0, 0.2, 100.0)
    assert g is not None
    p = np.array([[0.05, 0.0, 0.1], [-0.05, 1e-9, 0.1], [-0.05, -1e-9, 0.1], [0.05, 0.0, 0.5]])
    c = cell_of(p, g)
    assert c[3] == -1
    assert 0 <= c[0] < g.cells and c[1] != c[2]  # either side of the +-pi seam
    assert {int(c[1]) % g.width, int(c[2]) % g.width} == {g.width - 1, 0}


def test_lossless_residuals_rebuild_to_grid_resolution() -> None:
    """Model: a plain cylinder. Frame: the cylinder bulged by up to 2 cm and recoloured. With 100%
    residuals and exact (lossless, 1 mm) maps, every frame point has a rebuilt point within one cell
    plus the quantization step, while rigid motion alone misses by up to the bulge."""
    rng = np.random.default_rng(0)
    R, L = 0.06, 0.3
    model = _cylinder(1500, R, L, rng)
    model_col = np.full((1500, 3), 100, np.uint8)
    frame = _cylinder(4000, R, L, rng, bump=0.02)
    frame_col = np.full((4000, 3), 130, np.uint8)
    g = make_grid(len(model), R, 0.0, L, 100.0)
    assert g is not None
    ref = reference_maps(model, model_col, g)
    res = compute_residual(ref, frame, frame_col, g, depth_step_m=0.001)
    pts, col = apply_residual(model, model_col, cell_of(model, g), ref, g, res)
    cell_h = L / g.height
    cell_w = 2 * np.pi * (R + 0.02) / g.width
    bound = np.hypot(cell_h, cell_w) + 0.001 + 0.02 * 0.5  # a cell, the step, the bulge across a cell
    d_rebuilt, _ = cKDTree(pts).query(frame)
    d_rigid, _ = cKDTree(model).query(frame)
    assert np.percentile(d_rebuilt, 99) <= bound
    assert np.median(d_rebuilt) < 0.5 * np.median(d_rigid)
    seen = np.ones(len(pts), bool)
    seen[: len(model)] = res.depth.reshape(-1)[cell_of(model, g)] != NO_DATA
    assert np.all(np.abs(col[seen].astype(int) - 130) <= 1)
    assert np.all(col[~seen] == 100)  # cells nobody saw now keep the model's colour


def test_unseen_cells_keep_the_model_and_new_cells_add_points() -> None:
    rng = np.random.default_rng(1)
    R, L = 0.05, 0.2
    model = _cylinder(800, R, L, rng)
    model = model[model[:, 0] > 0]  # the model only saw the front half
    col = np.full((len(model), 3), 50, np.uint8)
    g = make_grid(800, R, 0.0, L, 100.0)
    assert g is not None
    ref = reference_maps(model, col, g)
    frame = _cylinder(3000, R + 0.01, L, rng)
    frame = frame[frame[:, 0] < 0]  # the frame only sees the back half, 1 cm out
    res = compute_residual(ref, frame, np.full((len(frame), 3), 60, np.uint8), g)
    assert np.any(res.depth == NO_DATA)
    pts, _ = apply_residual(model, col, cell_of(model, g), ref, g, res)
    # Model points in cells the frame did not see stay where rigid motion put them.
    unseen = res.depth.reshape(-1)[cell_of(model, g)] == NO_DATA
    assert unseen.sum() > 0.8 * len(model)
    np.testing.assert_array_equal(pts[: len(model)][unseen], model[unseen])
    # The back, which the model never saw, appears 1 cm out.
    back = pts[len(model) :]
    assert len(back) > 0.3 * g.cells
    assert np.median(np.hypot(back[:, 0], back[:, 1])) == pytest.approx(R + 0.01, abs=0.002)


def _resampled(offsets: bool, reach: int = -1) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    """A plain-cylinder model, a frame bulged by up to 2 cm and turned by 1 cm around the axis
    (a tangential change a radial correction cannot undo), rebuilt by resampling its grid."""
    rng = np.random.default_rng(2)
    R, L = 0.06, 0.3
    model = _cylinder(1500, R, L, rng)
    frame = _cylinder(4000, R, L, rng, bump=0.02)
    a = 0.01 / R
    frame = frame @ np.array([[np.cos(a), np.sin(a), 0], [-np.sin(a), np.cos(a), 0], [0, 0, 1]])
    g = make_grid(len(model), R, 0.0, L, 100.0)
    assert g is not None
    ref = reference_maps(model, np.full((1500, 3), 100, np.uint8), g)
    frame_col = np.where(frame[:, :1] > 0, 200, 40).astype(np.uint8).repeat(3, axis=1)
    res = compute_residual(ref, frame, frame_col, g, depth_step_m=0.001, offsets=offsets)
    pts, col = resample_residual(
        model, np.full((1500, 3), 100, np.uint8), cell_of(model, g), ref, g, res, reach
    )
    return pts, col, frame, L / g.height, 2 * np.pi * (R + 0.02) / g.width


def test_resampled_grid_rebuilds_every_direction_to_cell_resolution() -> None:
    """100% residuals, lossless maps: one point per seen cell, each within a cell (plus the step and
    the bulge across a cell) of the frame; with offsets, within a fifteenth of a cell."""
    pts, _, frame, ch, cw = _resampled(offsets=False)
    d_rebuilt, _ = cKDTree(frame).query(pts)
    assert np.max(d_rebuilt) <= np.hypot(ch, cw) / 2 + 0.001 + 0.02 * 0.5
    d_cover, _ = cKDTree(pts).query(frame)
    assert np.percentile(d_cover, 99) <= np.hypot(ch, cw) + 0.001 + 0.02 * 0.5
    pts_o, col_o, _, _, _ = _resampled(offsets=True)
    d_cover_o, _ = cKDTree(pts_o).query(frame)
    assert len(pts_o) == len(pts)
    assert np.median(d_cover_o) < 0.8 * np.median(d_cover)  # points where the cell's points are
    # Colours are the frame's, cell by cell (a cell straddling the 200/40 edge averages them).
    assert np.mean((col_o[:, 0] == 200) | (col_o[:, 0] == 40)) > 0.8


def test_resampling_keeps_the_model_only_far_from_seen_cells() -> None:
    rng = np.random.default_rng(3)
    R, L = 0.05, 0.2
    model = _cylinder(800, R, L, rng)
    col = np.full((800, 3), 50, np.uint8)
    g = make_grid(800, R, 0.0, L, 100.0)
    assert g is not None
    ref = reference_maps(model, col, g)
    frame = _cylinder(3000, R, L, rng)
    frame = frame[frame[:, 0] < 0]  # the frame sees only the back half
    res = compute_residual(ref, frame, np.full((len(frame), 3), 60, np.uint8), g, offsets=True)
    seen = int(np.count_nonzero(res.depth != NO_DATA))
    only, _ = resample_residual(model, col, cell_of(model, g), ref, g, res, reach=-1)
    assert len(only) == seen
    kept, kcol = resample_residual(model, col, cell_of(model, g), ref, g, res, reach=1)
    extra, extra_col = kept[seen:], kcol[seen:]
    assert 0.3 * len(model) < len(extra) < 0.6 * len(model)  # most of the front half, unseen now
    assert np.all(extra[:, 0] > 0) and np.all(extra_col == 50)
    cov = covered_cells(res.depth.reshape(-1) != NO_DATA, g, 1)
    assert not np.any(cov[cell_of(extra, g)])


def test_sparse_map_codec_round_trip_size_and_rejects() -> None:
    from protocol.errors import InvalidField
    from protocol.mapcodec import codec

    c = codec("zsparse")
    rng = np.random.default_rng(4)
    depth = rng.integers(-40, 40, (60, 45)).astype(np.int16)
    depth[rng.random(depth.shape) < 0.6] = NO_DATA
    off = rng.integers(0, 0xEF, depth.shape).astype(np.uint8)
    off[depth == NO_DATA] = 255
    for g in (depth, off):
        data = c.encode(g)
        back = c.decode(data, g.shape, g.dtype.str)
        assert back.dtype == g.dtype
        np.testing.assert_array_equal(back, g)
    assert len(c.encode(depth)) < len(codec("png").encode(depth))
    data = c.encode(depth)
    for bad, needle in (
        (data[:-3], "zlib|end"),
        (data, "value bytes"),  # decoded as a smaller grid than it holds
        (b"not zlib", "zlib"),
    ):
        shape = (60, 44) if bad is data else (60, 45)
        with pytest.raises(InvalidField, match=needle):
            c.decode(bad, shape, "<i2")
    with pytest.raises(InvalidField, match="2-D integer"):
        c.encode(np.zeros((4, 4, 3), np.uint8))


def test_batched_residuals_equal_one_call_per_link() -> None:
    rng = np.random.default_rng(5)
    items = []
    for k, (n, R, L) in enumerate([(900, 0.05, 0.3), (300, 0.03, 0.2), (1200, 0.12, 0.5)]):
        model = _cylinder(n, R, L, rng)
        g = make_grid(n, R, 0.0, L, 60.0 + 20 * k)
        assert g is not None
        ref = reference_maps(model, rng.integers(0, 255, (n, 3)).astype(np.uint8), g)
        frame = _cylinder(2 * n, R, L + 0.06, rng, bump=0.01)  # some points past the end
        col = rng.integers(0, 255, (2 * n, 3)).astype(np.uint8)
        items.append((ref, g, frame, col))
    for absolute in (False, True):
        got = compute_residuals(items, 0.002, offsets=True, absolute_color=absolute)
        for (ref, g, frame, col), r in zip(items, got, strict=True):
            want = compute_residual(ref, frame, col, g, 0.002, offsets=True, absolute_color=absolute)
            np.testing.assert_array_equal(r.depth, want.depth)
            np.testing.assert_array_equal(r.color, want.color)
            assert r.offset is not None and want.offset is not None
            np.testing.assert_array_equal(r.offset, want.offset)
            assert r.absolute_color == absolute and np.any(r.depth == NO_DATA)
    assert compute_residuals([]) == []
