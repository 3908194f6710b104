"""Render a skinned, moving body through a camera rig into noisy RGB-D frames.

Pure: the scene goes in, per-cluster depth and colour images come out. File formats, worker pools and
progress bars live in services.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from skelcomp_core.camera import Camera, transform_points
from skelcomp_core.synth.body import BodyMesh, BodyMotion, skin, vertex_normals
from skelcomp_core.synth.garment import Skirt, skirt_offsets
from skelcomp_core.synth.noise import (
    NoiseConfig,
    apply_color_noise,
    apply_depth_noise,
    perturb_extrinsics,
    white_balance_gains,
)
from skelcomp_core.synth.raster import rasterize
from skelcomp_core.synth.texture import albedo, shade

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
U8 = npt.NDArray[np.uint8]
U16 = npt.NDArray[np.uint16]


@dataclass(frozen=True)
class Scene:
    """Everything needed to render any frame of a synthetic capture."""

    body: BodyMesh
    motion: BodyMotion
    cameras: tuple[Camera, ...]  # true camera poses
    noise: NoiseConfig
    fps: float
    seed: int
    skirt: Skirt | None = None

    def rng(self, *key: int) -> np.random.Generator:
        """A generator that depends only on the seed and the key, so frames render in any order."""
        return np.random.default_rng([self.seed, *key])

    def calibrated_cameras(self) -> list[Camera]:
        """The calibration written to the capture: the true poses plus the noise model's error."""
        out = []
        for i, cam in enumerate(self.cameras):
            T = perturb_extrinsics(cam.T_world_camera, self.noise, self.rng(1_000_000, i))
            out.append(Camera(cam.name, cam.intrinsics, T))
        return out

    def white_balance(self, cluster: int) -> F64:
        return white_balance_gains(self.noise, self.rng(2_000_000, cluster))


def posed_vertices(scene: Scene, frame: int) -> F64:
    """(V, 3) world vertices of the body (and garment) at one frame."""
    v = skin(scene.body, scene.motion.rotations[frame], scene.motion.joints[frame])
    if scene.skirt is not None:
        v[scene.skirt.first_vertex :] += skirt_offsets(scene.skirt, scene.motion, scene.fps, frame)
    return v


def render_clean(body: BodyMesh, vertices_world: F64, normals_world: F64, cam: Camera) -> tuple[F32, U8]:
    """Noise-free (H, W) float32 depth in metres (0 = empty) and (H, W, 3) uint8 RGB of one view."""
    intr = cam.intrinsics
    v_cam = transform_points(cam.T_camera_world, vertices_world)
    r = rasterize(v_cam, body.faces, intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height)
    mask = r.face_id >= 0
    color = np.zeros((intr.height, intr.width, 3), np.uint8)
    if mask.any():
        fid = r.face_id[mask]
        w = r.bary[mask].astype(np.float64)  # (N, 3)
        tri = body.faces[fid]  # (N, 3)
        rest = np.einsum("nk,nkd->nd", w, body.rest_vertices[tri])
        nrm = np.einsum("nk,nkd->nd", w, normals_world[tri])
        nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
        region = body.region[tri[:, 0]]
        color[mask] = shade(albedo(region, rest), nrm)
    return r.depth_m, color


def render_surface(scene: Scene, frame: int) -> tuple[list[U16], list[U8]]:
    """The same views without any noise: per-cluster depth (uint16 mm) and colour (uint8 RGB) of the
    body as it was, seen from the true camera poses (`scene.cameras`, not the calibration a capture
    records). Fused with those poses, this is the surface a perfect capture would have measured."""
    v = posed_vertices(scene, frame)
    n = vertex_normals(v, scene.body.faces)
    depths: list[U16] = []
    colors: list[U8] = []
    for cam in scene.cameras:
        depth_m, color = render_clean(scene.body, v, n, cam)
        depths.append(np.rint(np.clip(depth_m, 0.0, 65.535) * 1000.0).astype(np.uint16))
        colors.append(color)
    return depths, colors


def render_frame(scene: Scene, frame: int) -> tuple[list[U16], list[U8]]:
    """Noisy per-cluster depth (uint16 mm) and colour (uint8 RGB) images of one frame."""
    v = posed_vertices(scene, frame)
    n = vertex_normals(v, scene.body.faces)
    depths: list[U16] = []
    colors: list[U8] = []
    for i, cam in enumerate(scene.cameras):
        depth_m, color = render_clean(scene.body, v, n, cam)
        rng = scene.rng(frame, i)
        gray = np.asarray(cv2.cvtColor(color, cv2.COLOR_RGB2GRAY), dtype=np.uint8)
        d = apply_depth_noise(depth_m, gray, scene.noise, rng)
        c = apply_color_noise(color, depth_m > 0, scene.white_balance(i), scene.noise, rng)
        depths.append(d)
        colors.append(c)
    return depths, colors
