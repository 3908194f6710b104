"""Procedural clothing textures and simple shading for synthetic captures.

Textures are functions of the rest-pose surface position, so a pattern sticks to the cloth as the body
moves; every pixel evaluates its own texel (no per-vertex colour blur).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from skelcomp_core.synth.body import Region

F64 = npt.NDArray[np.float64]

LIGHT_DIR = np.array([0.35, -0.45, 0.82]) / np.linalg.norm([0.35, -0.45, 0.82])


def _hash3(ix: npt.NDArray[np.int64], iy: npt.NDArray[np.int64], iz: npt.NDArray[np.int64], seed: int) -> F64:
    """A deterministic integer hash of lattice points, mapped to [-1, 1)."""
    h = (ix * 73856093) ^ (iy * 19349663) ^ (iz * 83492791) ^ (seed * 2654435761)
    h = (h ^ (h >> 13)) * 1274126177
    h = h ^ (h >> 16)
    return (h & 0xFFFF).astype(np.float64) / 32768.0 - 1.0


def value_noise(p: F64, cell_m: float, seed: int = 0) -> F64:
    """(N,) smooth 3-D value noise in [-1, 1] with features about `cell_m` across."""
    q = np.asarray(p, dtype=np.float64) / cell_m
    i = np.floor(q).astype(np.int64)
    f = q - i
    f = f * f * (3.0 - 2.0 * f)
    out = np.zeros(len(q))
    for dx in (0, 1):
        wx = f[:, 0] if dx else 1.0 - f[:, 0]
        for dy in (0, 1):
            wy = f[:, 1] if dy else 1.0 - f[:, 1]
            for dz in (0, 1):
                wz = f[:, 2] if dz else 1.0 - f[:, 2]
                out += wx * wy * wz * _hash3(i[:, 0] + dx, i[:, 1] + dy, i[:, 2] + dz, seed)
    return out


def albedo(region: npt.NDArray[np.uint8], rest_pos: F64) -> F64:
    """(N, 3) RGB albedo in [0, 1] for surface points given their region and rest position (metres)."""
    n = len(region)
    rgb = np.zeros((n, 3))
    fine = value_noise(rest_pos, 0.012, seed=1)
    coarse = value_noise(rest_pos, 0.05, seed=2)

    def paint(r: Region, base: tuple[float, float, float], amp: float) -> npt.NDArray[np.bool_]:
        m: npt.NDArray[np.bool_] = region == r
        rgb[m] = np.asarray(base) * (1.0 + amp * fine[m, None] + 0.5 * amp * coarse[m, None])
        return m

    # Skin is nearly uniform: the low-texture surface on which real stereo fails.
    paint(Region.SKIN, (0.86, 0.66, 0.54), 0.02)
    paint(Region.HAIR, (0.25, 0.16, 0.09), 0.35)
    paint(Region.SHOES, (0.12, 0.12, 0.13), 0.3)
    paint(Region.TROUSERS, (0.17, 0.25, 0.48), 0.25)  # denim
    m = paint(Region.SHIRT, (0.85, 0.85, 0.82), 0.08)
    stripe = np.sin(2 * np.pi * rest_pos[m, 2] / 0.06) > 0.3
    rgb[np.flatnonzero(m)[stripe]] *= np.array([0.95, 0.25, 0.2])  # red stripes on white
    m = paint(Region.GARMENT, (0.12, 0.42, 0.25), 0.1)
    if m.any():
        ang = np.arctan2(rest_pos[m, 1], rest_pos[m, 0])
        check = ((np.floor(ang / (2 * np.pi) * 24) + np.floor(rest_pos[m, 2] / 0.06)) % 2) == 0
        rgb[np.flatnonzero(m)[check]] *= np.array([0.35, 0.45, 1.6])  # green/navy tartan
    return np.clip(rgb, 0.0, 1.0)


def shade(albedo_rgb: F64, normals: F64, view_dirs: F64 | None = None) -> npt.NDArray[np.uint8]:
    """Lambertian shading under one fixed key light plus ambient; returns (N, 3) uint8 RGB."""
    ndl = np.abs(normals @ LIGHT_DIR)  # two-sided, as thin cloth is lit from both sides
    light = 0.55 + 0.45 * ndl
    out: npt.NDArray[np.uint8] = np.clip(albedo_rgb * light[:, None] * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return out
