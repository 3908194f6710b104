"""Residual grids: sizes follow the paper, and lossless residuals rebuild a frame to grid resolution."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from skelcomp_core.residuals import (
    NO_DATA,
    apply_residual,
    cell_of,
    compute_residual,
    make_grid,
    reference_maps,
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
