"""Benchmark ARTICP on a fixed, seeded synthetic capture; prints one JSON object.

    python benchmarks/bench_track.py [--frames 300] [--capture DIR]

Without --capture it synthesizes (once, cached under data/captures/bench-01_01-300) CMU 01_01 at
the default rig and ti noise, seed 0. Reports the `skelcomp track --json` figures for the default
tracker and for each ablation, all measured in this one run on this machine. Not run by CI.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.tools.synth import SynthConfig, synthesize
from services.tools.track import TrackRun, load_truth, track_capture
from skelcomp_core.capture import Capture, CaptureError
from skelcomp_core.track.config import TrackerConfig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--capture", type=Path, default=None)
    ap.add_argument(
        "--ablations",
        action="store_true",
        help="also run each ablation (global, articulation, clusters, denoise)",
    )
    a = ap.parse_args()
    path = a.capture or Path(f"data/captures/bench-01_01-{a.frames}")
    try:
        cap = Capture(path)
    except CaptureError:
        cfg = SynthConfig(
            motion="/usr/share/assimp/models/BVH/01_01.bvh", out=path, frames=a.frames, force=True
        )
        cap = synthesize(cfg, progress=False)
    truth = load_truth(path)
    base = TrackerConfig()
    runs = {"default": base}
    if a.ablations:
        runs |= {
            "no_global": replace(base, global_fit=replace(base.global_fit, enabled=False)),
            "no_articulation": replace(base, articulation=False),
            "plain_kdtree": replace(base, matching=replace(base.matching, clustered_kdtree=False)),
            "no_denoise": replace(base, denoise=replace(base.denoise, enabled=False)),
        }
    out = {}
    for name, tc in runs.items():
        s = track_capture(cap, TrackRun(frames=a.frames, tracker=tc), truth)
        s.pop("e_t", None)
        out[name] = s
    print(json.dumps({"capture": str(path), "frames": a.frames, "runs": out}))


if __name__ == "__main__":
    main()
