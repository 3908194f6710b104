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

from skelcomp_core.jit import kernel, readonly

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

    def cluster_sums(self) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int64]]:
        """(256, 3) float64 sum of the points of each cluster index and (256,) their counts."""
        return _cluster_sums(self.points_world, self.cluster)


@kernel
def _cluster_sums(
    p: F32, cluster: npt.NDArray[np.uint8]
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int64]]:
    sums = np.zeros((256, 3))
    counts = np.zeros(256, np.int64)
    for m in range(p.shape[0]):
        c = cluster[m]
        for j in range(3):
            sums[c, j] += p[m, j]
        counts[c] += 1
    return sums, counts


class Fuser:
    """Fuses the depth/color images of all clusters into one colored world-space cloud.

    Rays are precomputed per cluster. Each cluster's valid pixels are back-projected, coloured,
    given normals and moved into the world frame in one compiled pass (`_fuse_cluster`); with
    `compiled=False` the numpy reference (`PixelRays.backproject` / `normals`) does it, the same
    points to float32 rounding.
    """

    def __init__(self, cameras: list[Camera], compiled: bool = True) -> None:
        if not cameras:
            raise ValueError("Fuser needs at least one camera")
        self.cameras = cameras
        self.compiled = compiled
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
        return self._fuse(depths_mm, colors_rgb, stride, normals, 0)[0]

    def fuse_pair(
        self,
        depths_mm: list[npt.NDArray[np.uint16] | None],
        colors_rgb: list[npt.NDArray[np.uint8] | None],
        stride: int,
        dense_stride: int,
    ) -> tuple[FusedCloud, FusedCloud]:
        """`fuse(..., stride, normals=True)` and `fuse(..., dense_stride)` of the same images: what a
        tracker and a residual encoder each read. In one pass over the images when dense_stride
        divides stride."""
        if self.compiled and dense_stride >= 1 and stride % dense_stride == 0:
            cloud, dense = self._fuse(depths_mm, colors_rgb, stride, True, dense_stride)
            assert dense is not None
            return cloud, dense
        return self.fuse(depths_mm, colors_rgb, stride, True), self.fuse(depths_mm, colors_rgb, dense_stride)

    def _fuse(
        self,
        depths_mm: list[npt.NDArray[np.uint16] | None],
        colors_rgb: list[npt.NDArray[np.uint8] | None],
        stride: int,
        normals: bool,
        dense: int,
    ) -> tuple[FusedCloud, FusedCloud | None]:
        if len(depths_mm) != len(self.cameras) or len(colors_rgb) != len(self.cameras):
            raise ValueError(f"expected {len(self.cameras)} clusters, got {len(depths_mm)} depth images")
        if stride < 1:
            raise ValueError(f"stride must be >= 1, got {stride}")
        parts: list[tuple[int, F32, npt.NDArray[np.uint8], F32]] = []
        dense_parts: list[tuple[int, F32, npt.NDArray[np.uint8], F32]] = []
        for i, (d, c) in enumerate(zip(depths_mm, colors_rgb, strict=True)):
            if d is None or c is None:
                continue
            rays = self._rays[i]
            if d.shape != rays.x_over_z.shape or c.shape != (*d.shape, 3):
                raise ValueError(
                    f"cluster {self.cameras[i].name}: images {d.shape} / {c.shape}, calibration says "
                    f"{rays.x_over_z.shape}"
                )
            if self.compiled:
                # Read-only views: images decoded from packets are, and one compiled kernel serves both.
                pts, col, nrm, dpts, dcol = _fuse_cluster(
                    readonly(np.asarray(d)), readonly(np.asarray(c)), rays.x_over_z, rays.y_over_z,
                    self._R[i], self._t[i], stride, normals, max(1, stride // 2 + 1), np.float32(0.05), dense,
                )  # fmt: skip
                if dense:
                    dense_parts.append((i, dpts, dcol, dpts[:0]))
            else:
                p_cam, flat = rays.backproject(d, stride)
                pts = p_cam @ self._R[i].T + self._t[i]
                col = c.reshape(-1, 3)[flat]
                nrm = (
                    rays.normals(d, flat, step=max(1, stride // 2 + 1)) @ self._R[i].T if normals else pts[:0]
                )
            parts.append((i, pts, col, nrm))
        return _cloud(parts, normals), (_cloud(dense_parts, False) if dense else None)


def _cloud(parts: list[tuple[int, F32, npt.NDArray[np.uint8], F32]], normals: bool) -> FusedCloud:
    """One FusedCloud of (cluster index, points, colours, normals) parts."""
    if not parts:
        empty = np.zeros((0, 3), np.float32)
        return FusedCloud(
            empty, np.zeros((0, 3), np.uint8), np.zeros(0, np.uint8), empty if normals else None
        )
    return FusedCloud(
        np.concatenate([p[1] for p in parts]).astype(np.float32, copy=False),
        np.concatenate([p[2] for p in parts]),
        np.concatenate([np.full(len(p[1]), p[0], dtype=np.uint8) for p in parts]),
        np.concatenate([p[3] for p in parts]).astype(np.float32, copy=False) if normals else None,
    )


@kernel
def _fuse_cluster(
    depth: npt.NDArray[np.uint16],
    color: npt.NDArray[np.uint8],
    xoz: F32,
    yoz: F32,
    R: F32,
    t: F32,
    stride: int,
    normals: bool,
    step: int,
    max_jump: np.float32,
    dense: int,
) -> tuple[F32, npt.NDArray[np.uint8], F32, F32, npt.NDArray[np.uint8]]:
    """One cluster's valid pixels at `stride`, back-projected into the world (N, 3), their colours
    and, with `normals`, their unit world normals facing the camera (PixelRays.normals: central
    differences `step` pixels apart, one-sided next to a hole or a depth jump, else facing the
    camera); all in float32 as the numpy reference computes them. With `dense` (a divisor of
    `stride`; 0: none) also the points and colours at that stride, from the same pass."""
    h, w = depth.shape
    walk = dense if dense > 0 else stride
    n = nd = 0
    for v in range(0, h, walk):
        for u in range(0, w, walk):
            if depth[v, u] != 0:
                nd += 1
                if v % stride == 0 and u % stride == 0:
                    n += 1
    pts = np.empty((n, 3), np.float32)
    col = np.empty((n, 3), np.uint8)
    nrm = np.empty((n if normals else 0, 3), np.float32)
    dpts = np.empty((nd if dense > 0 else 0, 3), np.float32)
    dcol = np.empty((nd if dense > 0 else 0, 3), np.uint8)
    mm = np.float32(1e-3)
    k = kd = 0
    for v in range(0, h, walk):
        for u in range(0, w, walk):
            if depth[v, u] == 0:
                continue
            z = np.float32(depth[v, u]) * mm
            x, y = xoz[v, u] * z, yoz[v, u] * z
            wx = R[0, 0] * x + R[0, 1] * y + R[0, 2] * z + t[0]
            wy = R[1, 0] * x + R[1, 1] * y + R[1, 2] * z + t[1]
            wz = R[2, 0] * x + R[2, 1] * y + R[2, 2] * z + t[2]
            if dense > 0:
                dpts[kd, 0], dpts[kd, 1], dpts[kd, 2] = wx, wy, wz
                dcol[kd, 0], dcol[kd, 1], dcol[kd, 2] = color[v, u, 0], color[v, u, 1], color[v, u, 2]
                kd += 1
            if v % stride != 0 or u % stride != 0:
                continue
            pts[k, 0], pts[k, 1], pts[k, 2] = wx, wy, wz
            col[k, 0], col[k, 1], col[k, 2] = color[v, u, 0], color[v, u, 1], color[v, u, 2]
            if normals:
                # Tangents along u and v from the neighbours `step` pixels away on either side.
                ux, uy, uz = _tangent(depth, xoz, yoz, v, u, 0, step, x, y, z, max_jump)
                vx, vy, vz = _tangent(depth, xoz, yoz, v, u, 1, step, x, y, z, max_jump)
                nx, ny, nz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
                norm = np.sqrt(nx * nx + ny * ny + nz * nz)
                if norm < 1e-12:
                    nx, ny, nz = -x, -y, -z
                    norm = np.sqrt(nx * nx + ny * ny + nz * nz)
                norm = max(norm, np.float32(1e-12))
                nx, ny, nz = nx / norm, ny / norm, nz / norm
                if nx * x + ny * y + nz * z > 0:
                    nx, ny, nz = -nx, -ny, -nz
                for j in range(3):
                    nrm[k, j] = R[j, 0] * nx + R[j, 1] * ny + R[j, 2] * nz
            k += 1
    return pts, col, nrm, dpts, dcol


@kernel
def _tangent(
    depth: npt.NDArray[np.uint16], xoz: F32, yoz: F32, v: int, u: int, axis: int, step: int,
    x: np.float32, y: np.float32, z: np.float32, max_jump: np.float32,
) -> tuple[np.float32, np.float32, np.float32]:  # fmt: skip
    """The surface tangent at pixel (v, u) along u (axis 0) or v (axis 1): the central difference of
    the neighbours `step` pixels away, one-sided where one of them is empty or across a depth jump,
    zero where both are."""
    h, w = depth.shape
    mm = np.float32(1e-3)
    va, ua = (v, min(u + step, w - 1)) if axis == 0 else (min(v + step, h - 1), u)
    vb, ub = (v, max(u - step, 0)) if axis == 0 else (max(v - step, 0), u)
    za = np.float32(depth[va, ua]) * mm
    zb = np.float32(depth[vb, ub]) * mm
    ok_a = za > 0 and abs(za - z) < max_jump and (va != v or ua != u)
    ok_b = zb > 0 and abs(zb - z) < max_jump and (vb != v or ub != u)
    ax, ay = xoz[va, ua] * za, yoz[va, ua] * za
    bx, by = xoz[vb, ub] * zb, yoz[vb, ub] * zb
    if ok_a and ok_b:
        return ax - bx, ay - by, za - zb
    if ok_a:
        return ax - x, ay - y, za - z
    if ok_b:
        return x - bx, y - by, z - zb
    zero = np.float32(0.0)
    return zero, zero, zero


def warm_up() -> None:
    """Compile (or load) this module's kernel on a tiny image, with and without normals."""
    d = np.full((6, 8), 1000, np.uint16)
    c = np.zeros((6, 8, 3), np.uint8)
    intr = Intrinsics(5.0, 5.0, 4.0, 3.0, 8, 6)
    fuser = Fuser([Camera("warm", intr, np.eye(4))])
    for normals in (False, True):
        fuser.fuse([d], [c], 2, normals).cluster_sums()
    fuser.fuse_pair([d], [c], 4, 2)
