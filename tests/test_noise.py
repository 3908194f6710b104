from __future__ import annotations

import numpy as np
import pytest

from skelcomp_core.synth.noise import NOISE_LEVELS, NoiseConfig, apply_depth_noise, depth_discontinuities


def _plane(z: float, shape: tuple[int, int] = (240, 320)) -> np.ndarray:
    return np.full(shape, z, np.float32)


TEXTURED = np.random.default_rng(5).integers(0, 255, (240, 320)).astype(np.uint8)


@pytest.mark.parametrize("level", ["low", "ti", "high"])
def test_depth_error_grows_with_distance_squared(level: str) -> None:
    """Measured depth std on flat textured planes follows sigma = k z^2 (within 10%)."""
    cfg = NOISE_LEVELS[level]
    for z in (1.5, 2.5, 3.5):
        d = apply_depth_noise(_plane(z), TEXTURED, cfg, np.random.default_rng(1))
        valid = d > 0
        err = d[valid].astype(np.float64) / 1000.0 - z
        expected = cfg.depth_k_per_m * z * z
        # 1 mm quantization adds 1/12 mm^2 of variance.
        expected = np.sqrt(expected**2 + (1e-3) ** 2 / 12)
        assert err.std() == pytest.approx(expected, rel=0.1)
        assert abs(err.mean()) < 0.1 * expected + 5e-4


def test_none_is_clean_and_quantized_to_mm() -> None:
    z = np.linspace(1.0, 4.0, 240 * 320, dtype=np.float32).reshape(240, 320)
    d = apply_depth_noise(z, TEXTURED, NOISE_LEVELS["none"], np.random.default_rng(0))
    assert d.dtype == np.uint16
    assert np.all(d > 0)
    assert np.max(np.abs(d.astype(np.float64) - z * 1000.0)) <= 0.5 + 1e-3


def test_dropouts_hit_discontinuities_and_low_texture() -> None:
    cfg = NOISE_LEVELS["ti"]
    z = _plane(3.0)
    z[:, 160:] = 2.0  # a step: one discontinuity down the middle
    z[:, :20] = 0.0  # background on the left
    gray = TEXTURED.copy()
    gray[120:, 40:140] = 128  # a flat, untextured patch
    d = apply_depth_noise(z, gray, cfg, np.random.default_rng(2))
    lost = (d == 0) & (z > 0)
    edge_band = np.zeros_like(lost)
    edge_band[:, 157:163] = True
    edge_band[:, 20:23] = True
    flat = np.zeros_like(lost)
    flat[123:237, 43:137] = True
    elsewhere = ~edge_band & ~flat & (z > 0)
    assert lost[edge_band].mean() > 0.3
    assert lost[flat].mean() > 0.3
    assert lost[elsewhere].mean() < 0.02
    assert np.all(d[z == 0] == 0)  # background never gains points


def test_discontinuity_detector() -> None:
    z = _plane(3.0, (10, 10))
    z[:, 5:] = 2.9
    e = depth_discontinuities(z, jump_m=0.05)
    assert e[:, 4].all() and e[:, 5].all() and not e[1:-1, 1:3].any()


def test_noise_config_validates() -> None:
    with pytest.raises(ValueError, match="edge_dropout"):
        NoiseConfig("bad", 1e-3, 0.3, 1, 0.05, 1.5, 3.0, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0)
