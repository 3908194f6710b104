"""`skelcomp init`: estimate the skeleton from a capture's first frames, without its ground truth."""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from services.args import Subcommands, positive_int
from services.errors import UserError
from skelcomp_core.capture import Capture
from skelcomp_core.track.init import InitError, InitResult, initialize

MODEL_STRIDE = 2  # the first frames are fused at the tracker's model stride


def add_parser(sub: Subcommands) -> None:
    p = sub.add_parser(
        "init",
        help="estimate the 15-link skeleton from the first frames (no ground truth)",
        description=(
            "Fit a template skeleton of standard proportions, scaled to the person's height, to the "
            "first frames' fused cloud (ARTICP from several start poses) and write it in the format of "
            "truth/initial_skeleton.json. Never reads the capture's truth/."
        ),
    )
    p.add_argument("capture", type=Path, help="capture directory")
    p.add_argument(
        "--frames", type=positive_int, default=1, help="fit the first K frames; radii are their median (1)"
    )
    p.add_argument("--out", type=Path, default=None, help="write the skeleton here (JSON)")
    p.add_argument("--preview", type=Path, default=None, help="write a PNG of the fit over the cloud")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd)


def init_capture(capture: Capture, frames: int = 1) -> tuple[InitResult, float]:
    """The skeleton at frame 0 and the seconds it took. With frames > 1, every one of the first
    `frames` frames is fitted and each link's radius is the median of the fits'."""
    t0 = time.perf_counter()
    n = min(frames, capture.frame_count)
    results = []
    for i in range(n):
        try:
            results.append(initialize(capture.fuse(i, stride=MODEL_STRIDE, normals=True)))
        except InitError as e:
            raise UserError(f"frame {i}: {e}") from None
    first = results[0]
    if n > 1:
        radii = np.median([[lk.radius_m for lk in r.skeleton.links] for r in results], axis=0)
        links = tuple(
            replace(lk, radius_m=float(r)) for lk, r in zip(first.skeleton.links, radii, strict=True)
        )
        first = replace(first, skeleton=replace(first.skeleton, links=links))
    return first, time.perf_counter() - t0


def _cmd(a: argparse.Namespace) -> int:
    cap = Capture(a.capture)
    res, seconds = init_capture(cap, a.frames)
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
            f"skeleton of a {s['height_m']:.2f} m person, confidence {s['confidence']:.2f} "
            f"(facing {s['heading_deg']:.0f} deg from -y), {seconds:.1f} s"
            + (f"; written to {a.out}" if a.out is not None else "")
        )
    return 0


def summary(cap: Capture, res: InitResult, seconds: float, frames: int) -> dict[str, Any]:
    return {
        "capture": str(cap.path),
        "frames": frames,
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
    fig.suptitle(f"skelcomp init: confidence {res.confidence:.2f}")
    fig.tight_layout()
    try:
        fig.savefig(path)
    except OSError as e:
        raise UserError(f"cannot write preview image {path} ({e.strerror})") from None
    finally:
        plt.close(fig)
    return path
