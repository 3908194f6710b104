"""Benchmark skelcomp_core.synth.raster on the mannequin mesh: one 640x480 view from 3 m, N repeats.

Usage: python benchmarks/bench_raster.py [path/to/wooden.npz] [N]
Prints one JSON object: {"median_ms", "p90_ms", "covered_pixels", "faces"}.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

# Allow `python benchmarks/bench_raster.py` from a checkout without installing the package.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from skelcomp_core.synth.raster import rasterize

DEFAULT_MESH = Path("/tmp/probe/lib/python3.11/site-packages/mannequin/assets/wooden.npz")
WIDTH, HEIGHT = 640, 480
FX = FY = 525.0
CX, CY = (WIDTH - 1) / 2.0, (HEIGHT - 1) / 2.0
DISTANCE_M = 3.0


def mesh_in_camera(vertices_world: np.ndarray, yaw_rad: float = 0.3) -> np.ndarray:
    """(V, 3) Y-up world metres -> OpenCV camera frame, camera DISTANCE_M in front of the body.

    The body is yawed a little so the view is not perfectly frontal, centred on its bounding-box
    centre, flipped from Y-up to y-down and pushed DISTANCE_M along +z.
    """
    centre = 0.5 * (vertices_world.min(axis=0) + vertices_world.max(axis=0))
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    yaw = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    # World Y-up/Z-toward-viewer -> camera y-down/z-forward is a rotation of pi about x.
    world_to_cam = np.diag([1.0, -1.0, -1.0]) @ yaw
    cam: np.ndarray = (vertices_world.astype(np.float64) - centre) @ world_to_cam.T
    cam[:, 2] += DISTANCE_M
    return cam


def main(argv: list[str]) -> None:
    path = Path(argv[1]) if len(argv) > 1 else DEFAULT_MESH
    repeats = int(argv[2]) if len(argv) > 2 else 20
    with np.load(path) as data:
        vertices = np.asarray(data["vertices"])
        faces = np.asarray(data["faces"])
    cam = mesh_in_camera(vertices)
    rasterize(cam, faces, FX, FY, CX, CY, WIDTH, HEIGHT)  # warm-up (page faults, caches)
    times_ms = []
    raster = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        raster = rasterize(cam, faces, FX, FY, CX, CY, WIDTH, HEIGHT)
        times_ms.append((time.perf_counter() - t0) * 1e3)
    assert raster is not None
    result = {
        "median_ms": round(float(np.median(times_ms)), 3),
        "p90_ms": round(float(np.percentile(times_ms, 90)), 3),
        "covered_pixels": int((raster.face_id >= 0).sum()),
        "faces": int(faces.shape[0]),
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main(sys.argv)
