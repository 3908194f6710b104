"""A stereo-like RGB-D noise model for synthetic TI captures.

Stereo depth error grows with the square of the distance: with disparity error sigma_d (px), focal
length f (px) and baseline B (m), sigma_z = z^2 * sigma_d / (f * B). We write it as sigma_z = k * z^2.
Structured-light and stereo RGB-D sensors measured in the literature sit at k = 1.2e-3 to 2.9e-3 m^-1
(Khoshelham & Elberink 2012: about 1.5 cm at 3 m, 4 cm at 5 m for the Kinect), so `ti` uses
k = 1.5e-3 (1.35 cm at 3 m), a third of it spatially correlated over a few pixels, as block matching
produces. Depth is then quantized to 1 mm (the uint16 mm format).

Stereo also loses pixels: along depth discontinuities (occluded/half-occluded bands and foreground
fattening, a band of a few pixels at silhouettes and self-occlusions) and where the image has too
little texture to match. Both are drawn as blobs (smooth random fields thresholded), not salt noise.
Each cluster's calibration is off by a few millimetres and a few tenths of a degree, so overlapping
views of the same surface do not quite agree. Colour gets sensor noise and a per-camera white balance.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
U8 = npt.NDArray[np.uint8]


@dataclass(frozen=True)
class NoiseConfig:
    """One noise level. All probabilities are per pixel inside the affected area."""

    name: str
    depth_k_per_m: float  # sigma_z = depth_k_per_m * z^2 (metres)
    depth_correlated: float  # fraction of the depth variance that is spatially smooth
    edge_band_px: int  # width of the dropout band along depth discontinuities
    edge_jump_m: float  # a neighbour this much further away makes a discontinuity
    edge_dropout: float  # chance a pixel in the band is lost
    lowtex_std: float  # local grey-level std (0..255) below which matching fails
    lowtex_dropout: float  # chance a low-texture pixel is lost
    speckle: float  # fraction of pixels lost to random small holes anywhere
    calib_trans_mm: float  # per-cluster extrinsic translation error (std, each axis)
    calib_rot_deg: float  # per-cluster extrinsic rotation error (std of the angle)
    color_sigma: float  # per-channel colour noise std (0..255)
    white_balance: float  # std of the per-camera, per-channel gain

    def __post_init__(self) -> None:
        for k in ("edge_dropout", "lowtex_dropout", "speckle", "depth_correlated"):
            if not 0.0 <= getattr(self, k) <= 1.0:
                raise ValueError(f"noise {self.name}: {k} must be within [0, 1]")
        if self.depth_k_per_m < 0 or self.color_sigma < 0:
            raise ValueError(f"noise {self.name}: noise magnitudes must be non-negative")


NOISE_LEVELS: dict[str, NoiseConfig] = {
    "none": NoiseConfig("none", 0.0, 0.0, 0, 0.05, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    "low": NoiseConfig("low", 0.5e-3, 0.33, 1, 0.05, 0.35, 2.0, 0.25, 0.002, 1.0, 0.05, 1.5, 0.02),
    "ti": NoiseConfig("ti", 1.5e-3, 0.33, 2, 0.05, 0.6, 3.0, 0.5, 0.005, 3.0, 0.15, 3.0, 0.05),
    "high": NoiseConfig("high", 3.0e-3, 0.33, 3, 0.04, 0.8, 4.0, 0.7, 0.01, 6.0, 0.3, 5.0, 0.08),
}


def _smooth_field(shape: tuple[int, int], sigma_px: float, rng: np.random.Generator) -> F32:
    """Unit-variance Gaussian random field with correlation length ~sigma_px."""
    white = rng.standard_normal(shape).astype(np.float32)
    if sigma_px <= 0:
        return white
    f = np.asarray(cv2.GaussianBlur(white, (0, 0), sigma_px), dtype=np.float32)
    std = float(f.std())
    out: F32 = f / std if std > 0 else f
    return out


def _blobs(
    shape: tuple[int, int], p: float, sigma_px: float, rng: np.random.Generator
) -> npt.NDArray[np.bool_]:
    """A boolean mask covering about a fraction p of the image in blobs ~sigma_px across."""
    if p <= 0:
        return np.zeros(shape, bool)
    if p >= 1:
        return np.ones(shape, bool)
    field = _smooth_field(shape, sigma_px, rng)
    thr = float(np.quantile(field, 1.0 - p))
    mask: npt.NDArray[np.bool_] = field > thr
    return mask


def depth_discontinuities(depth_m: F32, jump_m: float) -> npt.NDArray[np.bool_]:
    """Pixels next to a neighbour that is empty or more than jump_m further away or nearer."""
    valid = depth_m > 0
    pad = np.pad(depth_m, 1, mode="edge")  # the image border is not a discontinuity
    edge = np.zeros(depth_m.shape, bool)
    for dy, dx in ((0, 1), (1, 0), (2, 1), (1, 2)):
        nb = pad[dy : dy + depth_m.shape[0], dx : dx + depth_m.shape[1]]
        edge |= (nb == 0) | (np.abs(nb - depth_m) > jump_m)
    out: npt.NDArray[np.bool_] = edge & valid
    return out


def apply_depth_noise(
    depth_m: F32, gray: U8, cfg: NoiseConfig, rng: np.random.Generator
) -> npt.NDArray[np.uint16]:
    """Noisy (H, W) uint16 millimetre depth from a clean (H, W) float32 metre depth (0 = empty).

    `gray` is the (H, W) grey image of the same view, used to find low-texture areas.
    """
    valid = depth_m > 0
    z = depth_m.astype(np.float32)
    if cfg.depth_k_per_m > 0:
        sigma = np.float32(cfg.depth_k_per_m) * z * z
        c = np.float32(cfg.depth_correlated)
        n = np.sqrt(1 - c) * rng.standard_normal(z.shape).astype(np.float32)
        n += np.sqrt(c) * _smooth_field(z.shape, 2.0, rng)
        z = z + sigma * n
    drop = np.zeros(z.shape, bool)
    if cfg.edge_dropout > 0 and cfg.edge_band_px > 0:
        edge = depth_discontinuities(depth_m, cfg.edge_jump_m)
        k = 2 * cfg.edge_band_px + 1
        band = cv2.dilate(edge.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
        drop |= band & _blobs(z.shape, cfg.edge_dropout, 1.0, rng)
    if cfg.lowtex_dropout > 0:
        g = gray.astype(np.float32)
        mean = cv2.blur(g, (7, 7))
        var = np.maximum(cv2.blur(g * g, (7, 7)) - mean * mean, 0)
        low = np.sqrt(var) < cfg.lowtex_std
        drop |= low & _blobs(z.shape, cfg.lowtex_dropout, 3.0, rng)
    if cfg.speckle > 0:
        drop |= _blobs(z.shape, cfg.speckle, 0.7, rng)
    mm = np.rint(z * 1000.0)
    mm[~valid | drop | (mm <= 0)] = 0
    out: npt.NDArray[np.uint16] = np.clip(mm, 0, 65535).astype(np.uint16)
    return out


def white_balance_gains(cfg: NoiseConfig, rng: np.random.Generator) -> F64:
    """(3,) per-channel gains of one camera."""
    gains: F64 = 1.0 + cfg.white_balance * rng.standard_normal(3)
    return gains


def apply_color_noise(
    color: U8, mask: npt.NDArray[np.bool_], gains: F64, cfg: NoiseConfig, rng: np.random.Generator
) -> U8:
    """(H, W, 3) uint8 colour with white balance and sensor noise inside `mask`; background stays 0."""
    out = np.zeros_like(color)
    px = color[mask].astype(np.float32) * gains.astype(np.float32)
    if cfg.color_sigma > 0:
        px += np.float32(cfg.color_sigma) * rng.standard_normal(px.shape).astype(np.float32)
    out[mask] = np.clip(np.rint(px), 0, 255).astype(np.uint8)
    return out


def perturb_extrinsics(T_world_camera: F64, cfg: NoiseConfig, rng: np.random.Generator) -> F64:
    """A calibration with the model's error: what the capture claims, not where the camera was."""
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    angle = np.deg2rad(cfg.calib_rot_deg) * rng.standard_normal()
    dR = Rotation.from_rotvec(axis * angle).as_matrix()
    out = T_world_camera.copy()
    out[:3, :3] = dR @ T_world_camera[:3, :3]
    out[:3, 3] = T_world_camera[:3, 3] + 1e-3 * cfg.calib_trans_mm * rng.standard_normal(3)
    return out
