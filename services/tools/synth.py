"""`skelcomp synth`: turn a real motion clip into a synthetic multi-cluster RGB-D capture."""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from services.args import Subcommands, positive_float, positive_int
from services.errors import UserError
from services.tools.assets import load_body
from skelcomp_core.camera import FusedCloud, Fuser
from skelcomp_core.capture import Capture, CaptureWriter, summarize
from skelcomp_core.synth.body import (
    TRACKED_POINT_NAMES,
    initial_skeleton,
    link_poses,
    retarget,
    tracked_points,
)
from skelcomp_core.synth.garment import add_skirt
from skelcomp_core.synth.humanoid import map_joints
from skelcomp_core.synth.motion import Motion, MotionFormatError, parse_bvh, parse_deepmimic
from skelcomp_core.synth.noise import NOISE_LEVELS
from skelcomp_core.synth.rig import RigConfig, make_ring_rig
from skelcomp_core.synth.scene import Scene, render_frame, render_surface

# Bump when the rendering of a capture changes, so cached default captures are remade.
SYNTH_VERSION = 3


@dataclass(frozen=True)
class SynthConfig:
    motion: str
    out: Path
    frames: int = 150
    start: int | None = None  # source-clip frame to start at; None skips a leading T-pose
    clusters: int = 10
    width: int = 640
    height: int = 480
    fps: float = 15.0
    noise: str = "ti"
    garment: str = "none"
    seed: int = 0
    preview: bool = False
    force: bool = False
    jobs: int = 0  # 0: one per core

    def validate(self) -> None:
        if self.frames < 1:
            raise UserError(f"--frames must be at least 1, got {self.frames}")
        if self.start is not None and self.start < 0:
            raise UserError(f"--start must be >= 0, got {self.start}")
        if not 1 <= self.clusters <= 64:
            raise UserError(f"--clusters must be within 1..64, got {self.clusters}")
        if not (16 <= self.width <= 4096 and 16 <= self.height <= 4096):
            raise UserError(f"--width/--height must be within 16..4096, got {self.width}x{self.height}")
        if not 0 < self.fps <= 240:
            raise UserError(f"--fps must be within (0, 240], got {self.fps}")
        if self.noise not in NOISE_LEVELS:
            raise UserError(f"--noise must be one of {', '.join(NOISE_LEVELS)}, got {self.noise!r}")
        if self.garment not in ("none", "skirt"):
            raise UserError(f"--garment must be none or skirt, got {self.garment!r}")


def _package_dir(name: str, extra: str) -> Path:
    spec = importlib.util.find_spec(name)
    if spec is None or not spec.submodule_search_locations:
        raise UserError(
            f"the {name} package is not installed; install it with: pip install 'skelcomp[{extra}]'"
        )
    return Path(next(iter(spec.submodule_search_locations)))


def deepmimic_dir() -> Path:
    return _package_dir("pybullet_data", "deepmimic")


def load_motion(spec: str) -> Motion:
    """A motion clip from a BVH file, a DeepMimic JSON clip, or `deepmimic:NAME` (e.g. deepmimic:dance_a)."""
    if spec.startswith("deepmimic:"):
        path = deepmimic_dir() / "data" / "motions" / f"humanoid3d_{spec.split(':', 1)[1]}.txt"
    else:
        path = Path(spec)
    if not path.is_file():
        raise UserError(f"motion file not found: {path}")
    try:
        text = path.read_text(errors="strict")
    except (OSError, UnicodeDecodeError) as e:
        raise UserError(f"cannot read motion file {path}: {e}") from None
    try:
        if text.lstrip().startswith("HIERARCHY"):
            return parse_bvh(text)
        if text.lstrip().startswith("{"):
            urdf = deepmimic_dir() / "humanoid" / "humanoid.urdf"
            return parse_deepmimic(text, urdf.read_text())
    except MotionFormatError as e:
        raise UserError(f"{path}: {e}") from None
    raise UserError(f"{path}: not a BVH file or a DeepMimic clip")


def build_scene(cfg: SynthConfig) -> tuple[Scene, dict[str, Any]]:
    """Load, retarget and resample the clip; build the rig. Returns the scene and its provenance."""
    motion = load_motion(cfg.motion)
    try:
        joint_map = map_joints(motion)
    except MotionFormatError as e:
        raise UserError(f"{cfg.motion}: {e}") from None
    start = cfg.start
    if start is None:
        start = 1 if motion.frame_count > 1 and motion.is_rest_pose_frame(0, tol_deg=20.0) else 0
    if start >= motion.frame_count:
        raise UserError(f"--start {start} is past the clip's {motion.frame_count} frames")
    available_s = (motion.frame_count - 1 - start) * motion.frame_time_s
    need_s = (cfg.frames - 1) / cfg.fps
    if need_s > available_s + 1e-9:
        most = int(available_s * cfg.fps) + 1
        raise UserError(
            f"the clip has {available_s:.1f} s after frame {start}: at most {most} frames at {cfg.fps:g} fps"
        )
    clip = motion.resample(cfg.fps, start_s=start * motion.frame_time_s, count=cfg.frames)
    body = load_body()
    skirt = None
    if cfg.garment == "skirt":
        body, skirt = add_skirt(body)
    bm = retarget(clip, body, joint_map=joint_map)
    cams = make_ring_rig(RigConfig(clusters=cfg.clusters, width=cfg.width, height=cfg.height))
    scene = Scene(body, bm, tuple(cams), NOISE_LEVELS[cfg.noise], cfg.fps, cfg.seed, skirt)
    source = {
        "synth_version": SYNTH_VERSION,
        "motion": cfg.motion,
        "motion_frames": motion.frame_count,
        "motion_fps": motion.fps,
        "start_frame": start,
        "joint_map": joint_map.method,
        "body": "MakeHuman base mesh, CMU rig (linear blend skinning)",
        "garment": cfg.garment,
        "stage_radius_m": 0.8,
        "noise": cfg.noise,
        "seed": cfg.seed,
    }
    return scene, source


class SurfaceReference:
    """The noise-free surface of a capture this tool made: its scene rebuilt from the capture's
    recorded source (clip, start frame, garment, noise model and seed; the rig from its clusters),
    each frame rendered without noise through the true camera poses and fused with them.

    What the person looked like, where a capture's own cloud carries the sensors' depth and colour
    noise and the calibration's error. Checked on construction: the rebuilt scene must reproduce the
    capture's recorded calibration and, exactly, its frame 0; anything else is a UserError.
    """

    def __init__(self, cap: Capture) -> None:
        src = cap.meta.get("source")
        where = f"{cap.path}: no surface to score against"
        if not isinstance(src, dict) or "motion" not in src:
            raise UserError(f"{where}: capture.json has no synthesis source (not made by skelcomp synth)")
        if src.get("synth_version") != SYNTH_VERSION:
            raise UserError(
                f"{where}: made by synth version {src.get('synth_version')}, this is {SYNTH_VERSION}"
            )
        intr = cap.cameras[0].intrinsics
        try:
            cfg = SynthConfig(
                motion=str(src["motion"]), out=cap.path, frames=cap.frame_count,
                start=int(src["start_frame"]), clusters=len(cap.cameras), width=intr.width,
                height=intr.height, fps=cap.fps,
                noise=str(src["noise"]), garment=str(src["garment"]), seed=int(src["seed"]),
            )  # fmt: skip
        except (KeyError, TypeError, ValueError) as e:
            raise UserError(f"{where}: bad synthesis source ({e})") from None
        cfg.validate()
        self.scene, _ = build_scene(cfg)
        claimed = self.scene.calibrated_cameras()
        same_rig = len(claimed) == len(cap.cameras) and all(
            a.intrinsics == b.intrinsics and np.allclose(a.T_world_camera, b.T_world_camera, atol=1e-9)
            for a, b in zip(claimed, cap.cameras, strict=False)
        )
        if not same_rig:
            raise UserError(f"{where}: its source does not rebuild the capture's rig (a non-default rig?)")
        depths, colors = render_frame(self.scene, 0)
        f0 = cap.frame(0)
        same = all(np.array_equal(a, b) for a, b in zip(depths, f0.depth_mm, strict=True)) and all(
            np.array_equal(a, b) for a, b in zip(colors, f0.color_rgb, strict=True)
        )
        if not same:
            raise UserError(f"{where}: its source ({cfg.motion}) does not render the capture's frame 0")
        self.fuser = Fuser(list(self.scene.cameras))

    def cloud(self, frame: int, stride: int) -> FusedCloud:
        """Frame `frame`'s noise-free surface, all clusters fused at pixel `stride`."""
        depths, colors = render_surface(self.scene, frame)
        return self.fuser.fuse([*depths], [*colors], stride)


_WORKER_SCENE: Scene | None = None


def _init_worker(scene: Scene) -> None:
    global _WORKER_SCENE
    _WORKER_SCENE = scene


def _render(i: int) -> tuple[int, list[Any], list[Any]]:
    assert _WORKER_SCENE is not None
    d, c = render_frame(_WORKER_SCENE, i)
    return i, d, c


def synthesize(cfg: SynthConfig, progress: bool = True) -> Capture:
    """Render the whole capture to cfg.out and return it opened."""
    cfg.validate()
    scene, source = build_scene(cfg)
    F = cfg.frames
    writer = CaptureWriter(
        cfg.out, scene.calibrated_cameras(), cfg.fps, F, extra={"source": source}, overwrite=cfg.force
    )
    skel = initial_skeleton(scene.body, scene.motion, 0)
    joints = np.stack(
        [
            np.stack([tracked_points(scene.body, scene.motion, f)[n] for n in TRACKED_POINT_NAMES])
            for f in range(F)
        ]
    )
    writer.write_truth(
        skel,
        list(TRACKED_POINT_NAMES),
        joints.astype(np.float32),
        link_poses(scene.body, scene.motion, skel).astype(np.float32),
    )
    jobs = cfg.jobs or min(os.cpu_count() or 1, 4)
    bar = tqdm(total=F, desc="rendering", unit="frame", disable=not progress, leave=False)
    if jobs <= 1 or F <= 2:
        for i in range(F):
            writer.write_frame(i, *render_frame(scene, i))
            bar.update()
    else:
        with ProcessPoolExecutor(jobs, initializer=_init_worker, initargs=(scene,)) as pool:
            futures = [pool.submit(_render, i) for i in range(F)]
            for fut in as_completed(futures):
                i, d, c = fut.result()
                writer.write_frame(i, d, c)
                bar.update()
    bar.close()
    writer.close()
    cap = Capture(cfg.out)
    if cfg.preview:
        write_preview(cap, 0, cfg.out / "preview.png")
    return cap


def depth_to_color(depth_mm: np.ndarray, near_mm: int = 1500, far_mm: int = 4500) -> np.ndarray:
    """A turbo-colormapped RGB view of a depth image; empty pixels black."""
    d = np.clip((depth_mm.astype(np.float32) - near_mm) / (far_mm - near_mm), 0, 1)
    rgb = cv2.applyColorMap((255 * (1 - d)).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1]
    rgb[depth_mm == 0] = 0
    return rgb


def write_preview(cap: Capture, frame: int, path: Path, tile_w: int = 320) -> Path:
    """A PNG montage: for every cluster, its colour image above its depth image."""
    f = cap.frame(frame)
    tiles = []
    for k, cam in enumerate(cap.cameras):
        h = round(tile_w * cam.intrinsics.height / cam.intrinsics.width)
        col = cv2.resize(np.asarray(f.color_rgb[k]), (tile_w, h), interpolation=cv2.INTER_AREA)
        dep = cv2.resize(
            depth_to_color(np.asarray(f.depth_mm[k])), (tile_w, h), interpolation=cv2.INTER_NEAREST
        )
        col = col.copy()
        cv2.putText(col, cam.name, (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(np.concatenate([col, dep], axis=0))
    cols = min(5, len(tiles))
    rows = -(-len(tiles) // cols)
    blank = np.zeros_like(tiles[0])
    tiles += [blank] * (rows * cols - len(tiles))
    grid = np.concatenate(
        [np.concatenate(tiles[r * cols : (r + 1) * cols], axis=1) for r in range(rows)], axis=0
    )
    if not cv2.imwrite(str(path), grid[..., ::-1]):
        raise UserError(f"cannot write preview image {path}")
    return path


def format_summary(s: dict[str, Any]) -> str:
    mb = s["raw_bytes_per_frame"] / 1e6
    return "\n".join(
        [
            f"capture     {s['path']}",
            f"clusters    {s['clusters']} x {s['width']}x{s['height']}",
            f"frames      {s['frames']} at {s['fps']:g} fps ({s['duration_s']:.1f} s)",
            f"points      {s['valid_points_median']} valid per frame (median), {s['valid_points_min']} min",
            f"raw size    {mb:.2f} MB per frame, {s['raw_bytes_per_second'] / 1e6:.1f} MB/s",
            f"source      {json.dumps(s.get('source', {}))}",
        ]
    )


def add_parser(sub: Subcommands) -> None:
    """`skelcomp synth` and `skelcomp inspect`."""
    p = sub.add_parser(
        "synth",
        help="synthesize a TI capture from a motion clip",
        description=(
            "Render a real motion-capture clip through a skinned human body and a ring of RGB-D camera "
            "clusters, with a stereo-like noise model, into a capture directory."
        ),
    )
    p.add_argument("--motion", required=True, help="BVH file, DeepMimic clip file, or deepmimic:NAME")
    p.add_argument("--out", required=True, type=Path, help="capture directory to create")
    p.add_argument("--frames", type=positive_int, default=150, help="frames to render (default 150)")
    p.add_argument(
        "--start", type=int, default=None, help="clip frame to start at (default: skip a leading T-pose)"
    )
    p.add_argument("--clusters", type=positive_int, default=10, help="camera clusters on the ring (10)")
    p.add_argument("--width", type=positive_int, default=640, help="image width in pixels (640)")
    p.add_argument("--height", type=positive_int, default=480, help="image height in pixels (480)")
    p.add_argument("--fps", type=positive_float, default=15.0, help="capture frame rate (15)")
    p.add_argument("--noise", choices=["none", "low", "ti", "high"], default="ti", help="noise model (ti)")
    p.add_argument("--garment", choices=["none", "skirt"], default="none", help="loose non-rigid garment")
    p.add_argument("--seed", type=int, default=0, help="noise seed (0)")
    p.add_argument("--jobs", type=int, default=0, help="render processes (default: one per core)")
    p.add_argument("--preview", action="store_true", help="also write DIR/preview.png (all clusters)")
    p.add_argument("--force", action="store_true", help="replace an existing capture at --out")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(func=_cmd_synth)

    p = sub.add_parser("inspect", help="summarize an existing capture", description="Summarize a capture.")
    p.add_argument("capture", type=Path, help="capture directory")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--preview", type=Path, default=None, help="write a PNG montage of frame --frame here")
    p.add_argument("--frame", type=int, default=0, help="frame for --preview (0)")
    p.set_defaults(func=_cmd_inspect)


def _cmd_synth(a: argparse.Namespace) -> int:
    cfg = SynthConfig(
        motion=a.motion,
        out=a.out,
        frames=a.frames,
        start=a.start,
        clusters=a.clusters,
        width=a.width,
        height=a.height,
        fps=a.fps,
        noise=a.noise,
        garment=a.garment,
        seed=a.seed,
        preview=a.preview,
        force=a.force,
        jobs=a.jobs,
    )
    cap = synthesize(cfg, progress=not a.json and sys.stderr.isatty())
    s = summarize(cap)
    print(json.dumps(s) if a.json else format_summary(s))
    if a.preview and not a.json:
        print(f"preview     {cfg.out / 'preview.png'}")
    return 0


def _cmd_inspect(a: argparse.Namespace) -> int:
    cap = Capture(a.capture)
    if a.preview is not None:
        if not 0 <= a.frame < cap.frame_count:
            raise UserError(f"--frame must be within 0..{cap.frame_count - 1}")
        write_preview(cap, a.frame, a.preview)
    s = summarize(cap)
    print(json.dumps(s) if a.json else format_summary(s))
    return 0
