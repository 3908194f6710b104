"""Benchmark `skelcomp init` against the captures' ground truth: one JSON object on stdout.

    python benchmarks/bench_init.py [--track N] [--variant NAME] [--frames K] [--every S] [CAPTURE ...]

For each capture, and for each variant (the default: BlazePose 2-D keypoints triangulated across the
clusters, "keypoints"; and the geometric method's: ARTICP from several starts alone, then also the
per-limb direction search, then also the feet from the geodesic extrema), the frame-0 skeleton is
estimated from the RGB-D data and the calibration (the keypoints as `skelcomp init` does it: K
frames' estimates, S apart, carried back to frame 0; the geometric ones on frame 0 alone), then
scored against truth/ (which only this script reads): joint errors (the
links' proximal joints and distal ends, matched by name), link-length errors relative to the truth
skeleton's, and the seconds the initialization took (fusion included). Without arguments it runs the
six issue-16 captures: 01_01 and 01_03 from data/captures (fresh-1..4) and two Boxing_Toes captures,
synthesized into /tmp/r16b if missing. `--track N` also tracks the first N frames from the automatic
skeleton and from the truth's, and reports both runs' e_t (the paper's normalized joint error);
`--shifts K` also from K-1 copies of each moved rigidly by 3 mm, with the median over the K (one
run's e_t is one sample of a chaotic result).
`--rest-body` also scores each variant on the synthesizer's own body in its rest pose, sampled
noise-free from its mesh (25,000 points, normals from the faces): the geometric method's floor, what
fitting cylinders costs on the very body whose proportions the template has (it has no images, so
the keypoints variant is not run on it).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services import pose2d  # noqa: E402
from services.tools.init import init_capture  # noqa: E402
from services.tools.synth import SynthConfig, synthesize  # noqa: E402
from skelcomp_core.camera import FusedCloud  # noqa: E402
from skelcomp_core.capture import Capture, load_ground_truth, load_initial_skeleton  # noqa: E402
from skelcomp_core.metrics import bounding_ball, normalized_joint_error  # noqa: E402
from skelcomp_core.skeleton import Skeleton  # noqa: E402
from skelcomp_core.track.articp import Tracker  # noqa: E402
from skelcomp_core.track.init import InitConfig, InitResult, initialize  # noqa: E402
from skelcomp_core.track.refine import EVERY, FRAMES  # noqa: E402

BOXING = Path("/usr/share/assimp/models/BVH/Boxing_Toes.bvh")
DEFAULT = [ROOT / "data/captures" / f"fresh-{i}" for i in (1, 3, 2, 4)] + [
    Path(f"/tmp/r16b/cap-boxing-{s}") for s in (100, 400)
]
KEYPOINTS = "keypoints"  # the default where the pose model is installed (services/pose2d.py)
VARIANTS = {
    KEYPOINTS: InitConfig(),
    "multistart": InitConfig(limb_search=False, geodesic_feet="off"),
    "multistart+limb_search": InitConfig(geodesic_feet="off"),
    "multistart+limb_search+geodesic_feet": InitConfig(),  # the geometric default
}


def ensure(path: Path) -> Path:
    if not (path / "capture.json").exists() and path.name.startswith("cap-boxing-"):
        start = int(path.name.rsplit("-", 1)[1])
        synthesize(
            SynthConfig(motion=str(BOXING), out=path, frames=5, start=start, seed=start), progress=False
        )
    return path


def estimate(cap: Capture, variant: str, cloud: FusedCloud | None = None) -> InitResult:
    cloud = cloud if cloud is not None else cap.fuse(0, stride=2, normals=True)
    if variant == KEYPOINTS:
        f = cap.frame(0)
        return pose2d.estimate(cap.cameras, list(f.color_rgb), list(f.depth_mm), cloud, "keypoints")
    return initialize(cloud, VARIANTS[variant])


def score(path: Path, variant: str, frames: int, every: int) -> tuple[dict[str, Any], Skeleton]:
    """The variant's frame-0 skeleton scored against truth, and the skeleton. The keypoints variant
    runs as `skelcomp init` does (`init_capture`: `frames` estimates `every` frames apart, carried
    back to frame 0); the geometric ones on frame 0 alone."""
    cap = Capture(path)
    t0 = time.perf_counter()
    if variant == KEYPOINTS:
        res, seconds = init_capture(cap, frames, KEYPOINTS, every)
    else:
        res = estimate(cap, variant, cap.fuse(0, stride=2, normals=True))
        seconds = time.perf_counter() - t0
    gt = load_ground_truth(path)
    truth = load_initial_skeleton(path)
    errs = {}
    for lk in res.skeleton.links:
        for name, p in ((lk.joint_name, lk.joint_m), (lk.end_name, lk.end_m)):
            errs[name] = float(np.linalg.norm(p - gt.joints_m[0, gt.joint_names.index(name)]))
    e = np.array(list(errs.values()))
    lengths = {
        a.name: a.length_m / b.length_m - 1 for a, b in zip(res.skeleton.links, truth.links, strict=True)
    }
    worst = max(errs, key=lambda k: errs[k])
    row = {
        "median_joint_error_m": float(np.median(e)),
        "mean_joint_error_m": float(np.mean(e)),
        "max_joint_error_m": float(e.max()),
        "worst_joint": worst,
        "max_length_error": float(max(abs(v) for v in lengths.values())),
        "median_length_error": float(np.median(np.abs(list(lengths.values())))),
        "seconds": seconds,
        "confidence": res.confidence,
        "height_m": res.height_m,
        "method": res.method,
    }
    return row, res.skeleton


def rest_body(cfg: InitConfig) -> dict[str, Any]:
    """Init on the synthesizer's body at rest (noise-free samples of its mesh), against its rig."""
    from services.tools.assets import load_body
    from skelcomp_core.camera import FusedCloud
    from skelcomp_core.synth.body import rest_motion, tracked_points

    body = load_body()
    V, F = body.rest_vertices, body.faces
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    cross = np.cross(b - a, c - a)
    area = np.linalg.norm(cross, axis=1)
    rng = np.random.default_rng(0)
    n = 25_000
    f = rng.choice(len(F), n, p=area / area.sum())
    u = rng.random((n, 2))
    u[u.sum(axis=1) > 1] = 1 - u[u.sum(axis=1) > 1]
    pts = a[f] + (b[f] - a[f]) * u[:, :1] + (c[f] - a[f]) * u[:, 1:]
    nrm = cross[f] / area[f, None]
    grey = np.full((n, 3), 128, np.uint8)
    cloud = FusedCloud(pts.astype(np.float32), grey, np.zeros(n, np.uint8), nrm.astype(np.float32))
    truth = tracked_points(body, rest_motion(body), 0)
    res = initialize(cloud, cfg)
    errs = {}
    for lk in res.skeleton.links:
        for name, p in ((lk.joint_name, lk.joint_m), (lk.end_name, lk.end_m)):
            errs[name] = float(np.linalg.norm(p - truth[name]))
    e = np.array(list(errs.values()))
    worst = sorted(errs, key=lambda k: -errs[k])[:3]
    return {
        "median_joint_error_m": float(np.median(e)),
        "max_joint_error_m": float(e.max()),
        "worst_joints": {k: errs[k] for k in worst},
    }


SHIFT_M = 0.003


def track_spread(cap: Capture, skel: Skeleton, frames: int, shifts: int) -> dict[str, Any]:
    """`track_e_t` from `skel`, and with shifts > 1 also from shifts - 1 copies of it moved rigidly
    by SHIFT_M in random directions (seeded): the tracker's result is chaotic in its start (a lost
    arm recovers or not), so one run's mean e_t is one sample; the median over the shifts is the
    figure to compare."""
    row: dict[str, Any] = dict(track_e_t(cap, skel, frames))
    if shifts > 1:
        rng = np.random.default_rng(0)
        runs = [row]
        for _ in range(shifts - 1):
            d = rng.normal(size=3)
            d *= SHIFT_M / np.linalg.norm(d)
            moved = Skeleton(tuple(replace(lk, joint_m=lk.joint_m + d) for lk in skel.links))
            runs.append(track_e_t(cap, moved, frames))
        row["shifted_mean_e_t"] = [r["mean_e_t"] for r in runs]
        row["shifted_max_e_t"] = [r["max_e_t"] for r in runs]
        row["median_mean_e_t"] = float(np.median(row["shifted_mean_e_t"]))
        row["median_max_e_t"] = float(np.median(row["shifted_max_e_t"]))
    return row


def track_e_t(cap: Capture, skel: Skeleton, frames: int) -> dict[str, float]:
    """Mean and max e_t of ARTICP over the first `frames` frames, started from `skel`."""
    gt = load_ground_truth(cap.path)
    tracker = Tracker(skel, cap.fuse(0, stride=2, normals=True))
    pairs = [(k, gt.joint_names.index(n)) for k, n in enumerate(tracker.point_names) if n in gt.joint_names]
    e = []
    for i in range(min(frames, cap.frame_count)):
        cloud = cap.fuse(i, stride=4, normals=True)
        res = tracker.track(cloud)
        _, radius = bounding_ball(cloud.points_world)
        est = res.points_m[[k for k, _ in pairs]]
        e.append(
            normalized_joint_error(est, gt.joints_m[i, [g for _, g in pairs]].astype(np.float64), radius)
        )
    return {"mean_e_t": float(np.mean(e)), "max_e_t": float(np.max(e))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("captures", nargs="*", type=Path, help="synthesized captures (default: the six above)")
    ap.add_argument("--track", type=int, default=0, metavar="N", help="also track the first N frames")
    ap.add_argument("--variant", choices=sorted(VARIANTS), action="append", default=None,
                    help="run only this variant (repeatable; default: all)")  # fmt: skip
    ap.add_argument("--rest-body", action="store_true", help="also score the body at rest (noise-free)")
    ap.add_argument("--frames", type=int, default=FRAMES, metavar="K",
                    help=f"keypoints: estimate K frames, as `skelcomp init` ({FRAMES})")  # fmt: skip
    ap.add_argument("--every", type=int, default=EVERY, metavar="S",
                    help=f"keypoints: frames between them ({EVERY})")  # fmt: skip
    ap.add_argument("--shifts", type=int, default=1, metavar="K",
                    help=f"--track: also from K-1 copies of each skeleton moved by {SHIFT_M * 1e3:.0f} mm, "
                    "and report the median")  # fmt: skip
    a = ap.parse_args()
    track = a.track
    paths = list(a.captures) or DEFAULT
    variants = {k: v for k, v in VARIANTS.items() if a.variant is None or k in a.variant}
    out: dict[str, Any] = {"captures": {}, "summary": {}}
    if a.rest_body:
        out["rest_body"] = {name: rest_body(cfg) for name, cfg in variants.items() if name != KEYPOINTS}
    # Warm the compiled kernels and the pose model so the first capture's time is not their loading.
    first = Capture(ensure(paths[0]))
    initialize(first.fuse(0, stride=2, normals=True), InitConfig(arm_poses=("a",), passes=1))
    if KEYPOINTS in variants:
        estimate(first, KEYPOINTS)
    for p in paths:
        cap = Capture(ensure(p))
        src = cap.meta.get("source", {})
        row: dict[str, Any] = {
            "clip": Path(str(src.get("motion", "?"))).stem,
            "start": src.get("start_frame"),
        }
        skels = {}
        for name in variants:
            row[name], skels[name] = score(p, name, a.frames, a.every)
        if track:
            auto = skels[KEYPOINTS if KEYPOINTS in variants else next(iter(variants))]
            row["track_from_auto"] = track_spread(cap, auto, track, a.shifts)
            row["track_from_truth"] = track_spread(cap, load_initial_skeleton(p), track, a.shifts)
        out["captures"][p.name] = row
    for name in variants:
        rows = [r[name] for r in out["captures"].values()]
        out["summary"][name] = {
            "median_of_median_joint_error_m": float(np.median([r["median_joint_error_m"] for r in rows])),
            "worst_max_joint_error_m": float(max(r["max_joint_error_m"] for r in rows)),
            "worst_length_error": float(max(r["max_length_error"] for r in rows)),
            "max_seconds": float(max(r["seconds"] for r in rows)),
            "captures_meeting_targets": sum(
                r["median_joint_error_m"] <= 0.04
                and r["max_joint_error_m"] <= 0.10
                and r["max_length_error"] <= 0.10
                and r["seconds"] <= 5.0
                for r in rows
            ),
        }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
