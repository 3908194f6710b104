"""The virtual TI camera rig: camera clusters on a ring around the capture volume."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from skelcomp_core.camera import Camera, Intrinsics, look_at


@dataclass(frozen=True)
class RigConfig:
    """A ring of clusters looking at the subject.

    Radii alternate over [radius_min_m, radius_max_m] and heights over [height_min_m, height_max_m], so
    neighbouring views differ in distance and elevation as in a real TI room, and every pair of
    neighbours overlaps (36 degrees apart for 10 clusters, each with a ~63 degree field of view).
    """

    clusters: int = 10
    width: int = 640
    height: int = 480
    focal_px: float = 525.0
    radius_min_m: float = 2.6
    radius_max_m: float = 3.4
    height_min_m: float = 0.7
    height_max_m: float = 2.3
    target_height_m: float = 0.95

    def __post_init__(self) -> None:
        if not 1 <= self.clusters <= 64:
            raise ValueError(f"clusters must be in 1..64, got {self.clusters}")
        if not (16 <= self.width <= 4096 and 16 <= self.height <= 4096):
            raise ValueError(f"image size must be within 16..4096 px, got {self.width}x{self.height}")
        if self.focal_px <= 0:
            raise ValueError(f"focal length must be positive, got {self.focal_px}")
        if not 0 < self.radius_min_m <= self.radius_max_m:
            raise ValueError("need 0 < radius_min_m <= radius_max_m")


def make_ring_rig(cfg: RigConfig) -> list[Camera]:
    """Cameras evenly spaced in azimuth; focal length scales with the image width (525 px at 640)."""
    f = cfg.focal_px * cfg.width / 640.0
    intr = Intrinsics(f, f, (cfg.width - 1) / 2.0, (cfg.height - 1) / 2.0, cfg.width, cfg.height)
    target = np.array([0.0, 0.0, cfg.target_height_m])
    cams = []
    for i in range(cfg.clusters):
        az = 2.0 * np.pi * i / cfg.clusters + 0.1
        # Deterministic spread of radii and heights: a fixed low-discrepancy pattern, not noise.
        a = (i * 0.618034) % 1.0
        b = (i * 0.381966 + 0.5) % 1.0
        r = cfg.radius_min_m + a * (cfg.radius_max_m - cfg.radius_min_m)
        h = cfg.height_min_m + b * (cfg.height_max_m - cfg.height_min_m)
        eye = np.array([r * np.cos(az), r * np.sin(az), h])
        cams.append(Camera(f"c{i:02d}", intr, look_at(eye, target)))
    return cams
