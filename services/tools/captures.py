"""`skelcomp captures`: the built-in captures default-a and default-b, synthesized once and cached."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from services.args import Subcommands
from services.errors import UserError
from services.tools.synth import SYNTH_VERSION, SynthConfig, synthesize
from skelcomp_core.capture import Capture, CaptureError

DEFAULT_CAPTURE_DIR = Path("data/captures")
DEFAULT_MOTION = "/usr/share/assimp/models/BVH/01_01.bvh"

# The built-in captures: name -> motion clip. All are 150 frames, default rig, ti noise.
DEFAULT_CAPTURES = {"default-a": DEFAULT_MOTION, "default-b": "/usr/share/assimp/models/BVH/01_03.bvh"}


def cached_capture(data: Path, name: str) -> Capture | None:
    """The built-in capture `name` under `data` if it exists and is of the current synthesis version."""
    try:
        cap = Capture(data / name)
    except CaptureError:
        return None
    return cap if cap.meta.get("source", {}).get("synth_version") == SYNTH_VERSION else None


def default_capture(
    data: Path, name: str = "default-a", progress: bool = True, motion: str | None = None
) -> Capture:
    """A built-in capture (DEFAULT_CAPTURES[name], or `motion`; 150 frames, 10 clusters, ti noise), made
    once and cached under `data`."""
    cap = cached_capture(data, name)
    if cap is not None:
        return cap
    if motion is None:
        if name not in DEFAULT_CAPTURES:
            raise UserError(f"no built-in capture named {name!r} (have {', '.join(DEFAULT_CAPTURES)})")
        motion = DEFAULT_CAPTURES[name]
    cfg = SynthConfig(motion=motion, out=data / name, frames=150, preview=True, force=True)
    return synthesize(cfg, progress=progress)


def add_parser(sub: Subcommands) -> None:
    p = sub.add_parser(
        "captures",
        help="make (once) the built-in captures default-a and default-b",
        description=(
            "Synthesize the built-in captures under --data unless they already exist: default-a (CMU "
            "01_01) and default-b (CMU 01_03), 150 frames each, default rig, ti noise."
        ),
    )
    p.add_argument("names", nargs="*", default=list(DEFAULT_CAPTURES), help="captures to make (both)")
    p.add_argument("--data", type=Path, default=DEFAULT_CAPTURE_DIR, help="where default captures live")
    p.set_defaults(func=_cmd)


def _cmd(a: argparse.Namespace) -> int:
    for name in a.names:
        if name not in DEFAULT_CAPTURES:
            raise UserError(f"no built-in capture named {name!r} (have {', '.join(DEFAULT_CAPTURES)})")
    for name in a.names:
        cached = cached_capture(a.data, name) is not None
        if not cached:
            print(f"captures: synthesizing {name} (about a minute)", file=sys.stderr, flush=True)
        cap = default_capture(a.data, name, progress=sys.stderr.isatty())
        print(f"{name:<10} {cap.path}  {cap.frame_count} frames{' (cached)' if cached else ''}")
    return 0
