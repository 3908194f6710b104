"""Quality metrics (render-PSNR, D1 PSNR, Y-PSNR) on hand-made cases."""

from __future__ import annotations

import numpy as np
import pytest

from skelcomp_core.metrics import d1_psnr, d1_y_psnr, render_psnr, y_psnr


def test_quality_metrics_on_hand_made_cases() -> None:
    g = np.stack(np.meshgrid(*[np.arange(0.0, 1.0, 0.1)] * 3, indexing="ij"), -1).reshape(-1, 3)
    col = np.full((len(g), 3), 100, np.uint8)
    assert d1_psnr(g, g, 1.0) == float("inf")
    assert y_psnr(g, col, g, col) == float("inf")
    assert render_psnr(g, col, g, col) == float("inf")
    # Every point 1 cm off (much less than the 10 cm spacing): D1 MSE = 1e-4 m^2.
    shifted = g + np.array([0.01, 0.0, 0.0])
    assert d1_psnr(g, shifted, 1.0) == pytest.approx(10 * np.log10(3 * 1.0 / 1e-4), abs=1e-6)
    # Luma off by 10 everywhere: PSNR = 20 log10(255 / 10).
    assert y_psnr(g, col, g, col + 10) == pytest.approx(20 * np.log10(255 / 10), abs=1e-6)
    assert render_psnr(g, col, shifted, col) < render_psnr(g, col, g + np.array([0.001, 0.0, 0.0]), col)


def test_d1_and_y_from_one_search_equal_the_separate_ones() -> None:
    rng = np.random.default_rng(3)
    a = rng.uniform(-1, 1, (500, 3))
    b = a[:400] + rng.normal(0, 0.01, (400, 3))
    ca = rng.integers(0, 256, (500, 3)).astype(np.uint8)
    cb = np.clip(ca[:400].astype(int) + rng.integers(-20, 21, (400, 3)), 0, 255).astype(np.uint8)
    d1, y = d1_y_psnr(a, ca, b, cb, 2.0)
    assert d1 == pytest.approx(d1_psnr(a, b, 2.0), abs=1e-12)
    assert y == pytest.approx(y_psnr(a, ca, b, cb), abs=1e-12)
    assert 30.0 < d1 < 80.0 and 10.0 < y < 40.0
    with pytest.raises(ValueError, match="non-empty"):
        d1_y_psnr(a, ca, b[:0], cb[:0], 2.0)
