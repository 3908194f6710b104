"""Points moved onto their neighbours' plane: a noisy shell gets thinner, keeps its shape and its sides."""

from __future__ import annotations

import numpy as np
import pytest

from skelcomp_core.track.denoise import project_to_planes, project_to_planes_numpy


def _noisy_cylinder(sigma_m: float, n: int = 6000) -> tuple[np.ndarray, np.ndarray]:
    """Points of a 0.15 m cylinder (a torso), 0.6 m tall, 1 cm apart on average, with radial noise;
    and their outward normals."""
    rng = np.random.default_rng(3)
    a = rng.uniform(0, 2 * np.pi, n)
    z = rng.uniform(0, 0.6, n)
    radial = np.stack([np.cos(a), np.sin(a), np.zeros(n)], axis=1)
    r = 0.15 + rng.normal(0, sigma_m, n)
    return (radial * r[:, None] + np.stack([0 * a, 0 * a, z], axis=1)).astype(np.float32), radial


def test_a_noisy_shell_gets_thin_and_keeps_its_radius_and_sides() -> None:
    pts, radial = _noisy_cylinder(0.01)
    flipped = radial * np.where(np.arange(len(radial)) % 2, 1, -1)[:, None]  # normals facing either way
    out, nrm = project_to_planes(pts, flipped.astype(np.float32))
    inner = (pts[:, 2] > 0.05) & (pts[:, 2] < 0.55)  # away from the open ends
    r_in = np.linalg.norm(pts[inner, :2], axis=1)
    r_out = np.linalg.norm(out[inner, :2].astype(np.float64), axis=1)
    assert 0.009 < r_in.std() < 0.011
    assert r_out.std() < 0.6 * r_in.std(), (r_in.std(), r_out.std())  # 1 cm -> 5 mm
    assert abs(np.median(r_out) - 0.15) < 0.003  # no shrinking: the plane of a 3 cm patch
    # Each normal is its plane's, facing the way the given one did.
    cos = np.einsum("ni,ni->n", nrm[inner].astype(np.float64), flipped[inner])
    assert np.median(cos) > np.cos(np.radians(20)) and (cos > 0).all()  # 14 degrees
    assert np.allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-5)


def test_the_compiled_planes_are_the_numpy_references() -> None:
    pts, radial = _noisy_cylinder(0.01, 3000)
    nrm = radial.astype(np.float32)
    for k, r in ((24, 0.03), (8, 0.02), (40, 0.05)):
        a, an = project_to_planes(pts, nrm, k, r)
        b, bn = project_to_planes_numpy(pts, nrm, k, r)
        assert np.abs(a - b).max() < 1e-6 and np.abs(an - bn).max() < 1e-5, (k, r)
        assert np.abs(a - pts).max() > 0.005  # they did move


def test_isolated_points_stay_and_small_clouds_pass_through() -> None:
    pts = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], np.float32)
    nrm = np.array([[0.0, 0.0, 1.0]] * 3, np.float32)
    out, n = project_to_planes(pts, nrm)
    assert np.array_equal(out, pts) and np.array_equal(n, nrm)
    many = np.vstack([pts, np.random.default_rng(0).normal(0, 0.001, (10, 3)).astype(np.float32) + 5.0])
    for fn in (project_to_planes, project_to_planes_numpy):
        out, n = fn(many, np.tile(nrm[:1], (13, 1)))
        assert np.array_equal(out[:3], pts)  # more than radius_m from anything: unchanged
        assert not np.array_equal(out[3:], many[3:])
        assert out.dtype == np.float32 and n.shape == (13, 3)
    for fn in (project_to_planes, project_to_planes_numpy):
        with pytest.raises(ValueError, match="both be"):
            fn(pts, nrm[:2])
