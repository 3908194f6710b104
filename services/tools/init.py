"""`skelcomp init`: estimate the skeleton from a capture's first frames, without its ground truth."""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from services import pose2d
from services.args import Subcommands, positive_int
from services.errors import UserError
from skelcomp_core.capture import Capture, has_truth_skeleton, load_initial_skeleton, load_skeleton
from skelcomp_core.skeleton import Skeleton
from skelcomp_core.track.articp import Tracker
from skelcomp_core.track.init import InitError, InitResult
from skelcomp_core.track.refine import EVERY, FRAMES, refined
from skelcomp_core.track.refine import TRACKER as REFINE_TRACKER

MODEL_STRIDE = 2  # the estimated frames are fused at the tracker's model stride
TRACK_STRIDE = 4  # and the frames tracked between them at its input stride
# The pose model's threads: a model per core, at most two (the views are few; the live encoder runs
# one, beside its tracker).
POSE_WORKERS = max(1, min(2, os.cpu_count() or 1))


def add_parser(sub: Subcommands) -> None:
    p = sub.add_parser(
        "init",
        help="estimate the 15-link skeleton from the first frames (no ground truth)",
        description=(
            "Estimate the skeleton from the first frames: BlazePose 2-D keypoints in every cluster's "
            "colour image, triangulated across the calibrated clusters (the default where the pose "
            "model is installed), or a template skeleton of standard proportions fitted to the fused "
            "cloud (ARTICP from several start poses). Write it in the format of "
            "truth/initial_skeleton.json. Never reads the capture's truth/."
        ),
    )
    p.add_argument("capture", type=Path, help="capture directory")
    p.add_argument(
        "--frames",
        type=positive_int,
        default=FRAMES,
        metavar="K",
        help=(
            "estimate K frames, --every apart, and take each link's median, carried back to frame 0 "
            f"by the tracked motion; 1: frame 0 alone ({FRAMES})"
        ),
    )
    p.add_argument(
        "--every",
        type=positive_int,
        default=EVERY,
        metavar="S",
        help=f"frames between the estimates ({EVERY})",
    )
    p.add_argument("--method", choices=pose2d.METHODS, default="auto", help=pose2d.METHOD_HELP + " (auto)")
    p.add_argument("--out", type=Path, default=None, help="write the skeleton here (JSON)")
    p.add_argument("--preview", type=Path, default=None, help="write a PNG of the fit over the cloud")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd)


INIT_HELP = (
    "the frame-0 skeleton the tracker starts from: auto (estimated from the data, as `skelcomp init`), "
    "truth (the synthesizer's truth/initial_skeleton.json) or the path of a skeleton JSON; "
    "default: truth where the capture has it, else auto"
)


def add_init_flag(p: argparse.ArgumentParser) -> None:
    """`--init auto|truth|PATH`, for the offline commands (track, compress, evaluate)."""
    p.add_argument("--init", default=None, metavar="auto|truth|PATH", help=INIT_HELP)


def default_init(capture: Capture) -> str:
    """What `--init` means when it is not given: truth where the capture has it, else auto."""
    return "truth" if has_truth_skeleton(capture.path) else "auto"


def choose_skeleton(capture: Capture, init: str | None = None) -> tuple[Skeleton, str]:
    """The frame-0 skeleton `--init` names, and where it came from ("truth", "auto" or the path).

    auto runs the initialization on frame 0 (a few seconds) and never reads truth/; truth on a
    capture without it, or a PATH that is not a skeleton file, is a UserError naming the fix."""
    spec = default_init(capture) if init is None else init
    if spec == "truth":
        if not has_truth_skeleton(capture.path):
            raise UserError(
                f"--init truth: {capture.path} has no truth/initial_skeleton.json (not a synthesized "
                "capture); use --init auto or --init PATH"
            )
        return load_initial_skeleton(capture.path), "truth"
    if spec == "auto":
        return init_capture(capture)[0].skeleton, "auto"
    path = Path(spec)
    if not path.is_file():
        raise UserError(f"--init: {spec!r} is neither auto, truth nor a skeleton file")
    return load_skeleton(path), str(path)


def init_capture(
    capture: Capture, frames: int = FRAMES, method: str = "auto", every: int = EVERY
) -> tuple[InitResult, float]:
    """The skeleton at frame 0 by `method` (pose2d.METHODS) and the seconds it took. With frames > 1,
    frame 0's estimate is tracked through frames 0, 1, ... and `frames` frames `every` apart are
    estimated too (0, every, 2 every, ...); each link's joint, axis, length and radius is then the
    median of those estimates, carried back to frame 0 by the link's tracked motion
    (track/refine.py). A later frame whose estimate fails, or falls back to another method, or whose
    tracked pose was held, or whose estimate carried back disagrees with frame 0's (tracked astray),
    is left out."""
    t0 = time.perf_counter()
    first = _estimate(capture, 0, method, strict=True)
    assert first is not None
    last = min(frames - 1, (capture.frame_count - 1) // every) * every
    if frames > 1 and last > 0:
        tracker = Tracker(first.skeleton, capture.fuse(0, stride=MODEL_STRIDE, normals=True), REFINE_TRACKER)
        estimates, poses = [], []
        for i in range(last + 1):
            res = tracker.track(capture.fuse(i, stride=TRACK_STRIDE, normals=True))
            if i % every or res.degraded:
                continue
            est = first if i == 0 else _estimate(capture, i, method, strict=False)
            if est is not None:
                estimates.append(est)
                poses.append(res.T_world_link)
        first = refined(first, estimates, poses)
    return first, time.perf_counter() - t0


def _estimate(capture: Capture, i: int, method: str, strict: bool) -> InitResult | None:
    """Frame i's estimate; where it fails, a UserError if `strict`, else None."""
    cloud = capture.fuse(i, stride=MODEL_STRIDE, normals=True)
    try:
        f = capture.frame(i)
        return pose2d.estimate(
            capture.cameras, list(f.color_rgb), list(f.depth_mm), cloud, method, POSE_WORKERS
        )
    except InitError as e:
        if strict:
            raise UserError(f"frame {i}: {e}") from None
    except RuntimeError as e:
        raise UserError(str(e)) from None
    return None


def _cmd(a: argparse.Namespace) -> int:
    cap = Capture(a.capture)
    res, seconds = init_capture(cap, a.frames, a.method, a.every)
    if a.out is not None:
        try:
            a.out.write_text(json.dumps(res.skeleton.to_dict(), indent=1))
        except OSError as e:
            raise UserError(f"cannot write {a.out} ({e.strerror})") from None
    if a.preview is not None:
        write_preview(cap, res, a.preview)
    s = summary(cap, res, seconds, a.frames)
    if a.json:
        print(json.dumps(s))
    else:
        print(
            f"skeleton of a {s['height_m']:.2f} m person by {res.method}, confidence {s['confidence']:.2f} "
            f"(facing {s['heading_deg']:.0f} deg from -y), from {res.frames_used} frame"
            f"{'s' if res.frames_used > 1 else ''}, {seconds:.1f} s"
            + (f"; written to {a.out}" if a.out is not None else "")
        )
    return 0


def summary(cap: Capture, res: InitResult, seconds: float, frames: int) -> dict[str, Any]:
    return {
        "capture": str(cap.path),
        "frames": frames,
        "frames_used": res.frames_used,
        "method": res.method,
        "confidence": res.confidence,
        "height_m": res.height_m,
        "heading_deg": res.heading_deg,
        "seconds": seconds,
        "skeleton": res.skeleton.to_dict(),
    }


def write_preview(cap: Capture, res: InitResult, path: Path) -> Path:
    """Front and side views of frame 0's cloud with the fitted link axes over it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    q = cap.fuse(0, stride=4).points_world
    fig, axes = plt.subplots(1, 2, figsize=(8, 6), dpi=100)
    for ax, (u, label) in zip(axes, ((0, "x"), (1, "y")), strict=True):
        ax.scatter(q[:, u], q[:, 2], s=0.2, c="0.6")
        for lk in res.skeleton.links:
            ends = np.stack([lk.joint_m, lk.end_m])
            ax.plot(ends[:, u], ends[:, 2], "-o", ms=2, lw=2)
        ax.set_aspect("equal")
        ax.set_xlabel(f"{label} (m)")
        ax.set_ylabel("z (m)")
    fig.suptitle(f"skelcomp init ({res.method}): confidence {res.confidence:.2f}")
    fig.tight_layout()
    try:
        fig.savefig(path)
    except OSError as e:
        raise UserError(f"cannot write preview image {path} ({e.strerror})") from None
    finally:
        plt.close(fig)
    return path
