"""The skelcomp capture format: reader and writer.

This is the one module of skelcomp_core that touches files: a capture is plain numpy `.npy` arrays
plus JSON, so OpenCV, numpy or any JSON reader can open it, and replay can memory-map it.

    DIR/
      capture.json                 fps, frame_count, clusters (name, intrinsics, T_world_camera), ...
      clusters/<name>/depth_mm.npy   (F, H, W) uint16 millimetres, 0 = no measurement
      clusters/<name>/color_rgb.npy  (F, H, W, 3) uint8 RGB
      truth/initial_skeleton.json  the skeleton at frame 0 (what a tracker is given at start)
      truth/joints.npy             (F, J, 3) float32 world joint positions, metres
      truth/truth.json             joint names and link names of the arrays in truth/
      truth/link_poses.npy         (F, L, 4, 4) float32 T_world_link per frame
      preview.png                  optional montage

Frames are stored uncompressed and contiguous per cluster, so reading a frame is a memory-mapped
slice (no decoding): replaying 10 clusters at 15 fps is a memcpy of ~230 MB/s at most, served from
the page cache. Ground truth sits in `truth/`, which `Capture` never opens: a tracker cannot read the
future by accident. `capture.json` is written last, so an interrupted write leaves no valid capture.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from skelcomp_core.camera import Camera, FusedCloud, Fuser, Intrinsics
from skelcomp_core.skeleton import Skeleton

FORMAT_NAME = "skelcomp-capture"
FORMAT_VERSION = 1

U8 = npt.NDArray[np.uint8]
U16 = npt.NDArray[np.uint16]
F32 = npt.NDArray[np.float32]


class CaptureError(ValueError):
    """A capture directory is missing, incomplete or inconsistent."""


@dataclass(frozen=True)
class Frame:
    """All clusters' images of one time step (read-only memory-mapped views)."""

    index: int
    timestamp_s: float
    depth_mm: list[U16]  # per cluster (H, W)
    color_rgb: list[U8]  # per cluster (H, W, 3)


@dataclass(frozen=True)
class GroundTruth:
    joint_names: tuple[str, ...]
    joints_m: F32  # (F, J, 3)
    link_names: tuple[str, ...]
    link_poses: F32  # (F, L, 4, 4) T_world_link


def _read_json(path: Path) -> dict[str, Any]:
    try:
        with path.open() as f:
            data = json.load(f)
    except FileNotFoundError:
        raise CaptureError(f"{path} not found") from None
    except (OSError, json.JSONDecodeError) as e:
        raise CaptureError(f"{path}: cannot read JSON ({e})") from None
    if not isinstance(data, dict):
        raise CaptureError(f"{path}: expected a JSON object")
    return data


def _load_npy(path: Path, dtype: type, ndim: int) -> npt.NDArray[Any]:
    try:
        a = np.load(path, mmap_mode="r", allow_pickle=False)
    except FileNotFoundError:
        raise CaptureError(f"{path} not found") from None
    except (OSError, ValueError) as e:
        raise CaptureError(f"{path}: not a valid .npy array ({e})") from None
    if a.dtype != dtype or a.ndim != ndim:
        raise CaptureError(f"{path}: expected {ndim}-D {np.dtype(dtype)}, found {a.ndim}-D {a.dtype}")
    out: npt.NDArray[Any] = a
    return out


class Capture:
    """A capture on disk. Frames are memory-mapped; nothing is read until it is used."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        if not self.path.is_dir():
            raise CaptureError(f"{self.path} is not a capture directory")
        meta_path = self.path / "capture.json"
        if not meta_path.exists():
            raise CaptureError(f"{self.path} has no capture.json (not a capture, or an interrupted write)")
        meta = _read_json(meta_path)
        if meta.get("format") != FORMAT_NAME:
            raise CaptureError(f"{meta_path}: not a {FORMAT_NAME} file")
        if meta.get("version") != FORMAT_VERSION:
            raise CaptureError(
                f"{meta_path}: format version {meta.get('version')}, expected {FORMAT_VERSION}"
            )
        try:
            self.fps = float(meta["fps"])
            self.frame_count = int(meta["frame_count"])
            self.cameras = [
                Camera(str(c["name"]), Intrinsics.from_dict(c["intrinsics"]), np.asarray(c["T_world_camera"]))
                for c in meta["clusters"]
            ]
        except (KeyError, TypeError, ValueError) as e:
            raise CaptureError(f"{meta_path}: bad field ({e})") from None
        if self.fps <= 0 or self.frame_count <= 0 or not self.cameras:
            raise CaptureError(f"{meta_path}: fps, frame_count and clusters must be positive")
        self.meta = meta
        self._depth: list[U16] = []
        self._color: list[U8] = []
        for cam in self.cameras:
            d = _load_npy(self.path / "clusters" / cam.name / "depth_mm.npy", np.uint16, 3)
            c = _load_npy(self.path / "clusters" / cam.name / "color_rgb.npy", np.uint8, 4)
            hw = (cam.intrinsics.height, cam.intrinsics.width)
            if d.shape != (self.frame_count, *hw) or c.shape != (self.frame_count, *hw, 3):
                raise CaptureError(
                    f"cluster {cam.name}: arrays are {d.shape} and {c.shape}, "
                    f"expected ({self.frame_count}, {hw[0]}, {hw[1]}[, 3])"
                )
            self._depth.append(d)
            self._color.append(c)
        self._fuser: Fuser | None = None

    @property
    def cluster_names(self) -> list[str]:
        return [c.name for c in self.cameras]

    def __len__(self) -> int:
        return self.frame_count

    def frame(self, i: int) -> Frame:
        if not 0 <= i < self.frame_count:
            raise IndexError(f"frame {i} out of range 0..{self.frame_count - 1}")
        return Frame(i, i / self.fps, [d[i] for d in self._depth], [c[i] for c in self._color])

    def __iter__(self) -> Iterator[Frame]:
        for i in range(self.frame_count):
            yield self.frame(i)

    @property
    def fuser(self) -> Fuser:
        if self._fuser is None:
            self._fuser = Fuser(self.cameras)
        return self._fuser

    def fuse(self, frame: Frame | int, stride: int = 1, normals: bool = False) -> FusedCloud:
        """One world-space coloured cloud from all clusters of a frame (back-projected calibration)."""
        f = self.frame(frame) if isinstance(frame, int) else frame
        depths: list[U16 | None] = list(f.depth_mm)
        colors: list[U8 | None] = list(f.color_rgb)
        return self.fuser.fuse(depths, colors, stride, normals)

    def prefetch(self, frames: int | None = None) -> None:
        """Ask the kernel to read the first `frames` frames of every cluster (None: all) into the page
        cache. A replay started on a cold cache would otherwise read each frame when it is due, and
        run late (skipping frames) for its first seconds. Blocks while the reads are queued, so a
        caller that must not wait runs it in a thread; a no-op where the OS has no posix_fadvise."""
        if not hasattr(os, "posix_fadvise"):
            return
        n = self.frame_count if frames is None else min(frames, self.frame_count)
        for a in (*self._depth, *self._color):
            if not isinstance(a, np.memmap) or a.filename is None:
                continue
            try:
                fd = os.open(a.filename, os.O_RDONLY)
            except OSError:
                continue
            try:
                os.posix_fadvise(fd, a.offset, n * a[0].nbytes, os.POSIX_FADV_WILLNEED)
            except OSError:
                pass
            finally:
                os.close(fd)

    def raw_bytes_per_frame(self) -> int:
        """Bytes of all clusters' depth and colour maps of one frame (the paper's 'raw' size)."""
        return sum(c.intrinsics.width * c.intrinsics.height * (2 + 3) for c in self.cameras)


def load_initial_skeleton(path: str | os.PathLike[str]) -> Skeleton:
    """The synthesizer's frame-0 skeleton of a capture (its ground truth, truth/initial_skeleton.json)."""
    return load_skeleton(Path(path) / "truth" / "initial_skeleton.json")


def has_truth_skeleton(path: str | os.PathLike[str]) -> bool:
    """Does the capture carry the synthesizer's frame-0 skeleton (a real recording does not)?"""
    return (Path(path) / "truth" / "initial_skeleton.json").is_file()


def load_skeleton(path: str | os.PathLike[str]) -> Skeleton:
    """A skeleton JSON file (the format of truth/initial_skeleton.json and `skelcomp init --out`)."""
    p = Path(path)
    try:
        return Skeleton.from_dict(_read_json(p))
    except (KeyError, TypeError, ValueError) as e:
        if isinstance(e, CaptureError):
            raise
        raise CaptureError(f"{p}: bad skeleton ({e})") from None


def load_ground_truth(path: str | os.PathLike[str]) -> GroundTruth:
    """Per-frame ground truth of a synthesized capture (for scoring only)."""
    root = Path(path) / "truth"
    meta = _read_json(root / "truth.json")
    joints = np.asarray(_load_npy(root / "joints.npy", np.float32, 3))
    poses = np.asarray(_load_npy(root / "link_poses.npy", np.float32, 4))
    names = tuple(meta.get("joint_names", ()))
    links = tuple(meta.get("link_names", ()))
    if joints.shape[1:] != (len(names), 3) or poses.shape[1:] != (len(links), 4, 4):
        raise CaptureError(f"{root}: truth arrays do not match truth.json")
    return GroundTruth(names, joints, links, poses)


class CaptureWriter:
    """Writes a capture frame by frame into pre-allocated memory-mapped arrays.

    Frames may be written in any order (workers render in parallel). `close()` writes capture.json,
    the marker of a complete capture; until then the directory is not a valid capture.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        cameras: list[Camera],
        fps: float,
        frame_count: int,
        extra: dict[str, Any] | None = None,
        overwrite: bool = False,
    ) -> None:
        self.path = Path(path)
        if self.path.exists():
            if not overwrite:
                raise CaptureError(f"{self.path} already exists (use --force to replace it)")
            is_capture = (self.path / "capture.json").exists() or (self.path / "clusters").exists()
            if not self.path.is_dir() or (any(self.path.iterdir()) and not is_capture):
                raise CaptureError(f"{self.path} exists and is not a capture; refusing to replace it")
            shutil.rmtree(self.path)
        self.cameras, self.fps, self.frame_count = cameras, float(fps), int(frame_count)
        self.extra = dict(extra or {})
        self._depth: list[np.memmap[Any, np.dtype[np.uint16]]] = []
        self._color: list[np.memmap[Any, np.dtype[np.uint8]]] = []
        self._written = np.zeros(frame_count, bool)
        for cam in cameras:
            d = self.path / "clusters" / cam.name
            d.mkdir(parents=True, exist_ok=True)
            h, w = cam.intrinsics.height, cam.intrinsics.width
            self._depth.append(
                np.lib.format.open_memmap(d / "depth_mm.npy", "w+", np.uint16, (frame_count, h, w))
            )
            self._color.append(
                np.lib.format.open_memmap(d / "color_rgb.npy", "w+", np.uint8, (frame_count, h, w, 3))
            )

    def write_frame(self, i: int, depths_mm: list[U16], colors_rgb: list[U8]) -> None:
        if len(depths_mm) != len(self.cameras) or len(colors_rgb) != len(self.cameras):
            raise ValueError("one depth and one colour image per cluster")
        for k in range(len(self.cameras)):
            self._depth[k][i] = depths_mm[k]
            self._color[k][i] = colors_rgb[k]
        self._written[i] = True

    def write_truth(self, skeleton: Skeleton, joint_names: list[str], joints_m: F32, poses: F32) -> None:
        root = self.path / "truth"
        root.mkdir(parents=True, exist_ok=True)
        (root / "initial_skeleton.json").write_text(json.dumps(skeleton.to_dict(), indent=1))
        np.save(root / "joints.npy", np.asarray(joints_m, np.float32))
        np.save(root / "link_poses.npy", np.asarray(poses, np.float32))
        meta = {"joint_names": list(joint_names), "link_names": list(skeleton.names)}
        (root / "truth.json").write_text(json.dumps(meta, indent=1))

    def close(self) -> None:
        if not self._written.all():
            missing = np.flatnonzero(~self._written)
            raise CaptureError(f"{len(missing)} frames were never written (first: {missing[0]})")
        for d in self._depth:
            d.flush()
        for c in self._color:
            c.flush()
        self._depth.clear()
        self._color.clear()
        meta = {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "fps": self.fps,
            "frame_count": self.frame_count,
            "depth_unit_m": 0.001,
            "world_frame": "Z up, metres, floor at z=0",
            "camera_frame": "OpenCV: x right, y down, z forward",
            "clusters": [
                {
                    "name": c.name,
                    "intrinsics": c.intrinsics.to_dict(),
                    "T_world_camera": c.T_world_camera.tolist(),
                }
                for c in self.cameras
            ],
            **self.extra,
        }
        tmp = self.path / "capture.json.tmp"
        tmp.write_text(json.dumps(meta, indent=1))
        tmp.replace(self.path / "capture.json")


def summarize(cap: Capture, stride: int = 1, sample: int = 30) -> dict[str, Any]:
    """The summary `skelcomp synth/inspect --json` print (valid points from up to `sample` frames)."""
    idx = np.unique(np.linspace(0, cap.frame_count - 1, min(sample, cap.frame_count)).astype(int))
    valid = [int(sum(int(np.count_nonzero(d)) for d in cap.frame(int(i)).depth_mm)) for i in idx]
    raw = cap.raw_bytes_per_frame()
    c0 = cap.cameras[0].intrinsics
    return {
        "path": str(cap.path),
        "clusters": len(cap.cameras),
        "width": c0.width,
        "height": c0.height,
        "frames": cap.frame_count,
        "fps": cap.fps,
        "duration_s": cap.frame_count / cap.fps,
        "valid_points_median": int(np.median(valid)),
        "valid_points_min": int(np.min(valid)),
        "raw_bytes_per_frame": raw,
        "raw_bytes_per_second": int(raw * cap.fps),
        "source": cap.meta.get("source", {}),
    }
