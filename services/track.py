"""`skelcomp track`: run ARTICP over a capture and score it against the ground truth."""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from skelcomp_core.articp import Tracker, TrackerConfig, TrackResult
from skelcomp_core.capture import Capture, GroundTruth, load_ground_truth, load_initial_skeleton
from skelcomp_core.metrics import bounding_ball, normalized_joint_error


@dataclass(frozen=True)
class TrackRun:
    """Settings of one tracking run over a capture."""

    frames: int | None = None  # None: all
    input_stride: int = 4  # fuse every 4th pixel row and column into Q
    model_stride: int = 2  # the model P is drawn from the first frame at this stride
    tracker: TrackerConfig = field(default_factory=TrackerConfig)


def track_capture(
    capture: Capture, run: TrackRun, truth: GroundTruth | None = None, progress: bool = False
) -> dict[str, Any]:
    """Track a capture from its initial skeleton; returns the summary `skelcomp track --json` prints."""
    skel = load_initial_skeleton(capture.path)
    n = capture.frame_count if run.frames is None else min(run.frames, capture.frame_count)
    t = time.perf_counter()
    dense = capture.fuse(0, stride=run.model_stride, normals=True)
    tracker = Tracker(skel, dense, run.tracker, clock=time.perf_counter)
    first = capture.fuse(0, stride=run.input_stride, normals=True)
    e_t: list[float] = []
    ms: list[float] = []
    fuse_ms: list[float] = []
    inputs: list[int] = []
    degraded = 0
    results: list[TrackResult] = []
    gt_idx = None
    if truth is not None:
        gt_idx = [truth.joint_names.index(nm) for nm in tracker.point_names if nm in truth.joint_names]
        est_idx = [k for k, nm in enumerate(tracker.point_names) if nm in truth.joint_names]
    del t
    for i in tqdm(range(n), desc="tracking", unit="frame", disable=not progress, leave=False):
        t0 = time.perf_counter()
        cloud = first if i == 0 else capture.fuse(i, stride=run.input_stride, normals=True)
        t1 = time.perf_counter()
        res = tracker.track(cloud)
        t2 = time.perf_counter()
        fuse_ms.append(1e3 * (t1 - t0))
        ms.append(1e3 * (t2 - t1))
        inputs.append(res.input_points)
        degraded += int(res.degraded)
        results.append(res)
        if truth is not None and gt_idx is not None and len(cloud):
            _, radius = bounding_ball(cloud.points_world)
            e_t.append(normalized_joint_error(res.points_m[est_idx], truth.joints_m[i, gt_idx], radius))
    med = float(np.median(ms))
    out: dict[str, Any] = {
        "capture": str(capture.path),
        "frames": n,
        "model_points": len(tracker.model.link),
        "input_points_median": int(np.median(inputs)),
        "ms_per_frame_median": med,
        "fps_median": 1e3 / med if med > 0 else float("inf"),
        "fuse_ms_median": float(np.median(fuse_ms)),
        "degraded_frames": degraded,
        "refits": sum(1 for r in results if r.refitted),
        "settings": {
            "downsample": run.tracker.model_fraction,
            "global_fitting": run.tracker.global_fitting,
            "articulation": run.tracker.articulation,
            "clustered_kdtree": run.tracker.clustered_kdtree,
            "input_stride": run.input_stride,
        },
    }
    if e_t:
        arr = np.asarray(e_t)
        out.update(
            {
                "mean_e_t": float(arr.mean()),
                "p95_e_t": float(np.percentile(arr, 95)),
                "max_e_t": float(arr.max()),
                "e_t": [round(float(x), 5) for x in arr],
            }
        )
    return out


def run_from_flags(
    frames: int | None, downsample: float, no_global: bool, no_articulation: bool, plain_kdtree: bool
) -> TrackRun:
    cfg = replace(
        TrackerConfig(),
        model_fraction=downsample,
        global_fitting=not no_global,
        articulation=not no_articulation,
        clustered_kdtree=not plain_kdtree,
    )
    return TrackRun(frames=frames, tracker=cfg)


def load_truth(path: Path) -> GroundTruth | None:
    try:
        return load_ground_truth(path)
    except Exception:
        return None
