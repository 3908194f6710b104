"""Interleaved A/B of the tracker against an earlier commit; prints one JSON object.

    python benchmarks/bench_ab.py --against ecdd5d5 --capture data/captures/bench-01_01-300 [--frames 300]

Timings on a shared machine drift by 2x within minutes, so two runs one after the other do not
compare. This builds the `skelcomp_core` of COMMIT (``git archive``) as a package of its own beside
this checkout's, makes both trackers from the same first frame and gives every frame to both, in
alternating order, so both see the same load. Reports each one's median tracking ms, mean and max
e_t, the speed-up (baseline ms / current ms) and how many frames gave the same poses (1e-9).
Both use their own default TrackerConfig. Never run by CI.
"""

from __future__ import annotations

import argparse
import importlib
import json
import subprocess
import sys
import tarfile
import tempfile
import time
from io import BytesIO
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.tools.track import load_truth
from skelcomp_core.capture import Capture, CaptureError, load_initial_skeleton
from skelcomp_core.metrics import bounding_ball, normalized_joint_error
from skelcomp_core.track.articp import Tracker

ROOT = Path(__file__).resolve().parents[1]
BASELINE = "baseline_core"


def _baseline(commit: str, where: Path) -> Any:
    """COMMIT's skelcomp_core, importable as `baseline_core`; returns its articp module."""
    try:
        blob = subprocess.run(
            ["git", "-C", str(ROOT), "archive", "--format=tar", commit, "skelcomp_core"],
            check=True,
            capture_output=True,
        ).stdout
    except subprocess.CalledProcessError as e:
        sys.exit(f"bench_ab: cannot read skelcomp_core at {commit!r}: {e.stderr.decode().strip()}")
    with tarfile.open(fileobj=BytesIO(blob)) as tar:
        tar.extractall(where, filter="data")
    pkg = where / BASELINE
    (where / "skelcomp_core").rename(pkg)
    for f in pkg.rglob("*.py"):
        f.write_text(f.read_text().replace("skelcomp_core", BASELINE))
    sys.path.insert(0, str(where))
    # articp.py sat at the package's top level before the package was split by role (track/).
    where_articp = "track.articp" if (pkg / "track" / "articp.py").exists() else "articp"
    return importlib.import_module(f"{BASELINE}.{where_articp}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--against", required=True, help="commit (or tag, branch) to compare with")
    ap.add_argument("--capture", type=Path, required=True, help="a synthesized capture (it has ground truth)")
    ap.add_argument("--frames", type=int, default=None, help="first N frames (default: all)")
    a = ap.parse_args()
    try:
        cap = Capture(a.capture)
    except CaptureError as e:
        sys.exit(f"bench_ab: {e}")
    truth = load_truth(cap.path)
    if truth is None:
        sys.exit(f"bench_ab: {cap.path} has no ground truth (not a synthesized capture)")
    n = cap.frame_count if a.frames is None else min(a.frames, cap.frame_count)
    skel = load_initial_skeleton(cap.path)
    dense = cap.fuse(0, stride=2, normals=True)
    with tempfile.TemporaryDirectory() as tmp:
        old = _baseline(a.against, Path(tmp))
        trackers = {"baseline": old.Tracker(skel, dense), "current": Tracker(skel, dense)}
        names = truth.joint_names
        pairs = [(k, names.index(nm)) for k, nm in enumerate(trackers["current"].point_names) if nm in names]
        est, gt = [k for k, _ in pairs], [g for _, g in pairs]
        ms: dict[str, list[float]] = {k: [] for k in trackers}
        e_t: dict[str, list[float]] = {k: [] for k in trackers}
        same = 0
        for i in range(n):
            cloud = cap.fuse(i, stride=4, normals=True)
            _, radius = bounding_ball(cloud.points_world)
            order = list(trackers) if i % 2 == 0 else list(reversed(trackers))
            poses = {}
            for name in order:
                t0 = time.perf_counter()
                res = trackers[name].track(cloud)
                ms[name].append(1e3 * (time.perf_counter() - t0))
                poses[name] = res.T_world_link
                e_t[name].append(normalized_joint_error(res.points_m[est], truth.joints_m[i, gt], radius))
            same += int(np.allclose(poses["baseline"], poses["current"], atol=1e-9))
    out: dict[str, Any] = {"capture": str(cap.path), "frames": n, "against": a.against}
    for name in trackers:
        out[name] = {
            "ms_per_frame_median": float(np.median(ms[name])),
            "mean_e_t": float(np.mean(e_t[name])),
            "max_e_t": float(np.max(e_t[name])),
        }
    out["speedup"] = out["baseline"]["ms_per_frame_median"] / out["current"]["ms_per_frame_median"]
    out["identical_frames"] = same
    print(json.dumps(out))


if __name__ == "__main__":
    main()
