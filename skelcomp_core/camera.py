"""Pinhole RGB-D cameras: projection, back-projection and multi-cluster fusion.

Conventions (used everywhere in skelcomp):
- world frame: Z up, metres, floor at z = 0;
- camera frame: OpenCV (x right, y down, z forward), metres;
- pixel (u, v) centres sit at integer coordinates, u = fx * x / z + cx;
- depth images are uint16 millimetres along the optical axis, 0 = no measurement.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")

    @property
    def K(self) -> F64:
        """(3, 3) camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def to_dict(self) -> dict[str, float | int]:
        return {
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "width": self.width,
            "height": self.height,
        }

    @staticmethod
    def from_dict(d: dict[str, Any]) -> Intrinsics:
        return Intrinsics(
            float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]), int(d["width"]), int(d["height"])
        )


@dataclass(frozen=True)
class Camera:
    """One calibrated camera cluster: intrinsics and the pose of the camera in the world."""

    name: str
    intrinsics: Intrinsics
    T_world_camera: F64 = field(repr=False)

    def __post_init__(self) -> None:
        T = np.asarray(self.T_world_camera, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"camera {self.name}: T_world_camera must be a finite 4x4 matrix")
        R = T[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) <= 0:
            raise ValueError(f"camera {self.name}: T_world_camera rotation is not a proper rotation")
        object.__setattr__(self, "T_world_camera", T)

    @property
    def T_camera_world(self) -> F64:
        return invert_transform(self.T_world_camera)


def invert_transform(T: F64) -> F64:
    """Inverse of a (4, 4) rigid transform."""
    R = T[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def transform_points(T: F64, points: npt.NDArray[np.floating[Any]]) -> F64:
    """Apply a (4, 4) transform to (N, 3) points."""
    return np.asarray(points, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]


def look_at(eye: F64, target: F64, up: F64 | None = None) -> F64:
    """T_world_camera for an OpenCV camera at `eye` looking at `target` (world, metres)."""
    up = np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - np.asarray(eye, dtype=np.float64)
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to up")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def project(points_cam: F64, intr: Intrinsics) -> tuple[F64, F64]:
    """Project (N, 3) camera-frame points; returns (N, 2) pixel coordinates (u, v) and (N,) depth z."""
    p = np.asarray(points_cam, dtype=np.float64)
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([intr.fx * p[:, 0] / z + intr.cx, intr.fy * p[:, 1] / z + intr.cy], axis=1)
    return uv, z


class PixelRays:
    """Per-pixel (x/z, y/z) factors for one intrinsics, computed once so back-projection is a multiply."""

    def __init__(self, intr: Intrinsics) -> None:
        self.intrinsics = intr
        u = (np.arange(intr.width, dtype=np.float32) - np.float32(intr.cx)) / np.float32(intr.fx)
        v = (np.arange(intr.height, dtype=np.float32) - np.float32(intr.cy)) / np.float32(intr.fy)
        self.x_over_z: F32 = np.ascontiguousarray(np.broadcast_to(u[None, :], (intr.height, intr.width)))
        self.y_over_z: F32 = np.ascontiguousarray(np.broadcast_to(v[:, None], (intr.height, intr.width)))

    def backproject(
        self, depth_mm: npt.NDArray[np.uint16], stride: int = 1
    ) -> tuple[F32, npt.NDArray[np.intp]]:
        """Back-project valid pixels of a (H, W) uint16 depth image.

        Returns (N, 3) float32 camera-frame points in metres and the (N,) flat pixel indices they came
        from (into the full-resolution image). `stride` > 1 keeps every stride-th row and column, a
        cheap uniform downsample.
        """
        d = depth_mm
        if d.shape != self.x_over_z.shape:
            raise ValueError(f"depth image is {d.shape}, calibration says {self.x_over_z.shape}")
        # (A boolean mask first: np.flatnonzero of the mask is several times faster than of the
        # uint16 image itself.)
        if stride > 1:
            # Only the kept rows and columns are looked at; their flat indices, in ascending order.
            sub = d[::stride, ::stride] != 0
            k = np.flatnonzero(sub)
            r, c = np.divmod(k, sub.shape[1])
            flat = (r * stride) * d.shape[1] + c * stride
        else:
            flat = np.flatnonzero(d != 0)
        z = d.reshape(-1)[flat].astype(np.float32) * np.float32(1e-3)
        pts = np.empty((flat.size, 3), dtype=np.float32)
        pts[:, 0] = self.x_over_z.reshape(-1)[flat] * z
        pts[:, 1] = self.y_over_z.reshape(-1)[flat] * z
        pts[:, 2] = z
        return pts, flat

    def normals(
        self,
        depth_mm: npt.NDArray[np.uint16],
        flat: npt.NDArray[np.intp],
        step: int = 2,
        max_jump_m: float = 0.05,
    ) -> F32:
        """(N, 3) unit camera-frame normals at pixels `flat`, from the depth image's neighbours.

        Central differences `step` pixels apart, falling back to one side where a neighbour is empty
        or across a depth jump; where neither side works the normal faces the camera. Normals point
        towards the camera. This is O(N) in the sampled points and needs no neighbour search.
        """
        h, w = depth_mm.shape
        v, u = np.divmod(flat, w)
        dflat = depth_mm.reshape(-1)
        z = dflat[flat].astype(np.float32) * np.float32(1e-3)
        X = self.x_over_z.reshape(-1)
        Y = self.y_over_z.reshape(-1)
        centre = np.stack([X[flat] * z, Y[flat] * z, z], axis=1)

        def neighbour(dv: int, du: int) -> tuple[F32, npt.NDArray[np.bool_]]:
            f = np.clip(v + dv, 0, h - 1) * w + np.clip(u + du, 0, w - 1)
            zn = dflat[f].astype(np.float32) * np.float32(1e-3)
            ok = (zn > 0) & (np.abs(zn - z) < max_jump_m) & (f != flat)
            return np.stack([X[f] * zn, Y[f] * zn, zn], axis=1), ok

        def tangent(a: tuple[F32, npt.NDArray[np.bool_]], b: tuple[F32, npt.NDArray[np.bool_]]) -> F32:
            (pa, oka), (pb, okb) = a, b
            t = np.zeros_like(centre)
            both = oka & okb
            t[both] = pa[both] - pb[both]
            only_a = oka & ~okb
            t[only_a] = pa[only_a] - centre[only_a]
            only_b = okb & ~oka
            t[only_b] = centre[only_b] - pb[only_b]
            return t

        tu = tangent(neighbour(0, step), neighbour(0, -step))
        tv = tangent(neighbour(step, 0), neighbour(-step, 0))
        n = np.cross(tu, tv)
        norm = np.linalg.norm(n, axis=1)
        bad = norm < 1e-12
        n[bad] = -centre[bad]
        norm[bad] = np.linalg.norm(n[bad], axis=1)
        n /= np.maximum(norm, 1e-12)[:, None]
        n[np.sum(n * centre, axis=1) > 0] *= -1
        out: F32 = n.astype(np.float32, copy=False)
        return out


@dataclass(frozen=True)
class FusedCloud:
    """One time step's points from all clusters, in the world frame."""

    points_world: F32  # (N, 3) float32, metres
    colors: npt.NDArray[np.uint8]  # (N, 3) uint8 RGB
    cluster: npt.NDArray[np.uint8]  # (N,) index of the cluster each point came from
    normals_world: F32 | None = None  # (N, 3) unit normals facing their camera, when asked for

    def __len__(self) -> int:
        return int(self.points_world.shape[0])


class Fuser:
    """Fuses the depth/color images of all clusters into one colored world-space cloud.

    Rays are precomputed per cluster, so fusing a 10-cluster 640x480 frame is a handful of vectorized
    multiplies per cluster.
    """

    def __init__(self, cameras: list[Camera]) -> None:
        if not cameras:
            raise ValueError("Fuser needs at least one camera")
        self.cameras = cameras
        self._rays = [PixelRays(c.intrinsics) for c in cameras]
        self._R = [c.T_world_camera[:3, :3].astype(np.float32) for c in cameras]
        self._t = [c.T_world_camera[:3, 3].astype(np.float32) for c in cameras]

    def fuse(
        self,
        depths_mm: list[npt.NDArray[np.uint16] | None],
        colors_rgb: list[npt.NDArray[np.uint8] | None],
        stride: int = 1,
        normals: bool = False,
    ) -> FusedCloud:
        """Fuse per-cluster images; a cluster given as None (missing this time step) is skipped.

        `stride` keeps every stride-th pixel row and column; `normals` also estimates per-point
        normals from each depth image (see PixelRays.normals).
        """
        if len(depths_mm) != len(self.cameras) or len(colors_rgb) != len(self.cameras):
            raise ValueError(f"expected {len(self.cameras)} clusters, got {len(depths_mm)} depth images")
        pts_all: list[F32] = []
        col_all: list[npt.NDArray[np.uint8]] = []
        cid_all: list[npt.NDArray[np.uint8]] = []
        nrm_all: list[F32] = []
        for i, (d, c) in enumerate(zip(depths_mm, colors_rgb, strict=True)):
            if d is None or c is None:
                continue
            pts, flat = self._rays[i].backproject(d, stride)
            pts_all.append(pts @ self._R[i].T + self._t[i])
            col_all.append(c.reshape(-1, 3)[flat])
            cid_all.append(np.full(flat.size, i, dtype=np.uint8))
            if normals:
                nrm_all.append(self._rays[i].normals(d, flat, step=max(1, stride // 2 + 1)) @ self._R[i].T)
        if not pts_all:
            empty = np.zeros((0, 3), np.float32)
            return FusedCloud(
                empty, np.zeros((0, 3), np.uint8), np.zeros(0, np.uint8), empty if normals else None
            )
        return FusedCloud(
            np.concatenate(pts_all).astype(np.float32, copy=False),
            np.concatenate(col_all),
            np.concatenate(cid_all),
            np.concatenate(nrm_all).astype(np.float32, copy=False) if normals else None,
        )
