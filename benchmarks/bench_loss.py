"""How often the live encoder's loss test (skelcomp_core/track/loss.py) would fire: one JSON object.

    python benchmarks/bench_loss.py [--frames 300] [--init auto|truth] CAPTURE ...

For each capture, ARTICP tracks the first N frames from the skeleton (`auto`: estimated from the
first frames as `skelcomp init` and the live encoder do, the default; `truth`:
truth/initial_skeleton.json), and reports the
baseline (the share of the model frame's points no link explains, `Tracker.unexplained0`), each
frame's unexplained share (median, 99th percentile, max), the frames above the loss test's limit
(baseline + `LossConfig.unexplained`), the longest run of them and how many losses the default
test (`LossConfig()`: that many frames in a row) would have declared. Not run by CI.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.tools.init import init_capture
from skelcomp_core.capture import Capture, load_initial_skeleton
from skelcomp_core.track.articp import Tracker
from skelcomp_core.track.loss import LossConfig, LossMonitor


def run(path: Path, frames: int, init: str) -> dict[str, Any]:
    cap = Capture(path)
    dense = cap.fuse(0, stride=2, normals=True)
    # auto: as `skelcomp init` and the live encoder make it
    skel = load_initial_skeleton(path) if init == "truth" else init_capture(cap)[0].skeleton
    tracker = Tracker(skel, dense)
    cfg = LossConfig()
    mon = LossMonitor(cfg, tracker.unexplained0)
    limit = tracker.unexplained0 + cfg.unexplained
    shares, losses, run_, longest = [], 0, 0, 0
    for i in range(min(frames, cap.frame_count)):
        u = tracker.track(cap.fuse(i, stride=4, normals=True)).unexplained
        shares.append(u)
        losses += mon.update(u)
        run_ = run_ + 1 if u > limit else 0
        longest = max(longest, run_)
    s = np.array(shares)
    return {
        "frames": len(s),
        "baseline": round(tracker.unexplained0, 4),
        "median": round(float(np.median(s)), 4),
        "p99": round(float(np.percentile(s, 99)), 4),
        "max": round(float(s.max()), 4),
        "frames_above_limit": int((s > limit).sum()),
        "longest_run": longest,
        "losses": losses,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("captures", nargs="+", type=Path)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--init", choices=("auto", "truth"), default="auto")
    a = ap.parse_args()
    out = {"init": a.init, "loss": LossConfig().__dict__, "captures": {}}
    for p in a.captures:
        out["captures"][p.name] = run(p, a.frames, a.init)
        print(p.name, out["captures"][p.name], file=sys.stderr, flush=True)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
