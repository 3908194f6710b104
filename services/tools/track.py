"""`skelcomp track`: run ARTICP over a capture and score it against the ground truth."""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from services.args import Subcommands, fraction, positive_int
from services.tools.init import add_init_flag, choose_skeleton
from services.tools.synth import SynthConfig, synthesize
from skelcomp_core.capture import Capture, GroundTruth, load_ground_truth
from skelcomp_core.metrics import bounding_ball, normalized_joint_error
from skelcomp_core.track.articp import Tracker
from skelcomp_core.track.config import TrackerConfig
from skelcomp_core.track.loss import LossConfig, LossMonitor


@dataclass(frozen=True)
class TrackRun:
    """Settings of one tracking run over a capture."""

    frames: int | None = None  # None: all
    input_stride: int = 4  # fuse every 4th pixel row and column into Q
    model_stride: int = 2  # the model P is drawn from the first frame at this stride
    tracker: TrackerConfig = field(default_factory=TrackerConfig)


def add_parser(sub: Subcommands) -> None:
    p = sub.add_parser(
        "track",
        help="track the skeleton through a capture (ARTICP) and score it",
        description=(
            "Fit the articulated skeleton to every frame of a capture, starting from a frame-0 skeleton "
            "(--init), and report speed and, for synthesized captures, the paper's normalized joint "
            "error e_t against their ground truth. --sweep reproduces the paper's Figures 5-7 as tables "
            "and PNG plots."
        ),
    )
    p.add_argument("capture", type=Path, help="capture directory")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--frames", type=positive_int, default=None, help="track only the first N frames")
    p.add_argument(
        "--downsample", type=fraction, default=0.15, help="share of the first frame kept in the model (0.15)"
    )
    p.add_argument("--no-global", action="store_true", help="ablation: no global fitting (Sec. 3.4)")
    p.add_argument("--no-articulation", action="store_true", help="ablation: links fitted as free bodies")
    p.add_argument("--plain-kdtree", action="store_true", help="ablation: one k-d tree, no (n,c) clusters")
    p.add_argument(
        "--no-denoise", action="store_true", help="ablation: fit the clouds as fused (no local planes)"
    )
    add_init_flag(p)
    p.add_argument("--sweep", action="store_true", help="run the Figures 5-7 sweep (slow)")
    p.add_argument("--out", type=Path, default=None, help="sweep output folder (default CAPTURE-sweep)")
    p.set_defaults(func=_cmd)


def _cmd(a: argparse.Namespace) -> int:
    cap = Capture(a.capture)
    progress = not a.json and sys.stderr.isatty()
    if a.sweep:
        out = a.out if a.out is not None else a.capture.parent / (a.capture.name + "-sweep")
        r = sweep(cap, a.frames or 60, out, progress=progress, init=a.init)
        print(json.dumps(r) if a.json else format_sweep(r))
        return 0
    run = run_from_flags(a.frames, a.downsample, a.no_global, a.no_articulation, a.plain_kdtree, a.no_denoise)
    s = track_capture(cap, run, load_truth(a.capture), progress=progress, init=a.init)
    print(json.dumps(s) if a.json else format_table(s))
    return 0


def track_capture(
    capture: Capture,
    run: TrackRun,
    truth: GroundTruth | None = None,
    progress: bool = False,
    init: str | None = None,
) -> dict[str, Any]:
    """Track a capture from the frame-0 skeleton `init` names (`choose_skeleton`); returns the
    summary `skelcomp track --json` prints. With `truth`, e_t scores the tracked joints against it."""
    skel, source = choose_skeleton(capture, init)
    n = capture.frame_count if run.frames is None else min(run.frames, capture.frame_count)
    dense = capture.fuse(0, stride=run.model_stride, normals=True)
    tracker = Tracker(skel, dense, run.tracker, clock=time.perf_counter)
    # The joints both skeletons have (all of them for a synthesized capture), matched by name.
    names = () if truth is None else truth.joint_names
    pairs = [(k, names.index(nm)) for k, nm in enumerate(tracker.point_names) if nm in names]
    est_idx = [k for k, _ in pairs]
    gt_idx = [g for _, g in pairs]
    e_t: list[float] = []
    ms: list[float] = []
    fuse_ms: list[float] = []
    inputs: list[int] = []
    degraded = refits = 0
    # Where the live encoder would have declared the person lost (and estimated again): 1 s of it.
    loss = LossMonitor(LossConfig(frames=max(1, round(capture.fps))), tracker.unexplained0)
    lost: list[int] = []
    unexplained: list[float] = []
    for i in tqdm(range(n), desc="tracking", unit="frame", disable=not progress, leave=False):
        t0 = time.perf_counter()
        cloud = capture.fuse(i, stride=run.input_stride, normals=True)
        t1 = time.perf_counter()
        res = tracker.track(cloud)
        t2 = time.perf_counter()
        fuse_ms.append(1e3 * (t1 - t0))
        ms.append(1e3 * (t2 - t1))
        inputs.append(res.input_points)
        degraded += int(res.degraded)
        refits += int(bool(res.refitted))
        if np.isfinite(res.unexplained):
            unexplained.append(res.unexplained)
        if loss.update(res.unexplained):
            lost.append(i)
        if truth is not None and pairs and len(cloud):
            _, radius = bounding_ball(cloud.points_world)
            gt = truth.joints_m[i, gt_idx].astype(np.float64)  # what `est - truth` upcasts it to anyway
            e_t.append(normalized_joint_error(res.points_m[est_idx], gt, radius))
    med = float(np.median(ms))
    out = {
        "capture": str(capture.path),
        "frames": n,
        "model_points": len(tracker.model.link),
        "input_points_median": int(np.median(inputs)),
        "ms_per_frame_median": med,
        "fps_median": 1e3 / med if med > 0 else float("inf"),
        "fuse_ms_median": float(np.median(fuse_ms)),
        "degraded_frames": degraded,
        "refits": refits,
        "unexplained_median": float(np.median(unexplained)) if unexplained else None,
        "unexplained_max": float(np.max(unexplained)) if unexplained else None,
        "losses": lost,
        "init": source,
        "settings": {
            "downsample": run.tracker.model.fraction,
            "global_fitting": run.tracker.global_fit.enabled,
            "articulation": run.tracker.articulation,
            "clustered_kdtree": run.tracker.matching.clustered_kdtree,
            "input_stride": run.input_stride,
        },
    }
    return out | _e_t_summary(e_t)


def _e_t_summary(e_t: list[float]) -> dict[str, Any]:
    """The e_t keys of the summary (none without truth to score against)."""
    if not e_t:
        return {}
    arr = np.asarray(e_t)
    return {
        "mean_e_t": float(arr.mean()),
        "p95_e_t": float(np.percentile(arr, 95)),
        "max_e_t": float(arr.max()),
        "e_t_scored_against": "truth/ (the synthesizer's ground truth)",
        "e_t": [round(float(x), 5) for x in arr],
    }


def run_from_flags(
    frames: int | None,
    downsample: float,
    no_global: bool,
    no_articulation: bool,
    plain_kdtree: bool,
    no_denoise: bool = False,
) -> TrackRun:
    base = TrackerConfig()
    cfg = replace(
        base,
        model=replace(base.model, fraction=downsample),
        global_fit=replace(base.global_fit, enabled=not no_global),
        articulation=not no_articulation,
        matching=replace(base.matching, clustered_kdtree=not plain_kdtree),
        denoise=replace(base.denoise, enabled=not no_denoise),
    )
    return TrackRun(frames=frames, tracker=cfg)


def load_truth(path: Path) -> GroundTruth | None:
    """The capture's ground truth, or None for a capture that has none (a real recording)."""
    if not (path / "truth" / "truth.json").exists():
        return None
    return load_ground_truth(path)


def format_table(s: dict[str, Any]) -> str:
    rows = [
        ("frames", f"{s['frames']}"),
        ("model points", f"{s['model_points']}"),
        ("input points (median)", f"{s['input_points_median']}"),
        ("tracking ms/frame (median)", f"{s['ms_per_frame_median']:.1f}  ({s['fps_median']:.1f} fps)"),
        ("fusion ms/frame (median)", f"{s['fuse_ms_median']:.1f}  (not included above)"),
        ("start skeleton (--init)", f"{s['init']}"),
        ("degraded frames", f"{s['degraded_frames']}"),
        ("frames with global refits", f"{s['refits']}"),
        ("points no link explains", _share_range(s)),
        ("person lost at frames", ", ".join(map(str, s["losses"])) or "none"),
    ]
    if "mean_e_t" in s:
        rows += [
            ("e_t mean (against truth/)", f"{s['mean_e_t']:.4f}"),
            ("e_t p95", f"{s['p95_e_t']:.4f}"),
            ("e_t max", f"{s['max_e_t']:.4f}"),
        ]
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{w}}  {v}" for k, v in rows)


def _share_range(s: dict[str, Any]) -> str:
    if s["unexplained_median"] is None:
        return "-"
    return f"{100 * s['unexplained_median']:.1f}% median, {100 * s['unexplained_max']:.1f}% max"


SWEEP_DOWNSAMPLE = (0.01, 0.05, 0.10, 0.25, 0.50, 1.00)
SWEEP_NOISE = ("none", "low", "ti", "high")


def sweep(
    capture: Capture, frames: int, out_dir: Path, progress: bool = False, init: str | None = None
) -> dict[str, Any]:
    """The paper's Figures 5-7: global constraints on/off, downsampling factors, noise levels.

    Noise levels need captures of the same clip at other noise levels: they are synthesized from the
    capture's own provenance (same clip, start, seed) next to `out_dir`, once.
    """
    truth = load_truth(capture.path)
    if truth is None:
        raise ValueError(f"{capture.path} has no ground truth: a sweep needs a synthesized capture")
    n = min(frames, capture.frame_count)
    out_dir.mkdir(parents=True, exist_ok=True)
    base = TrackRun(frames=n)
    result: dict[str, Any] = {"capture": str(capture.path), "frames": n}

    def run(cap: Capture, tr: TrackerConfig, gt: GroundTruth) -> dict[str, Any]:
        return track_capture(cap, replace(base, tracker=tr), gt, progress=progress, init=init)

    tc = base.tracker
    glob = {
        "with_global": run(capture, base.tracker, truth),
        "without_global": run(capture, replace(tc, global_fit=replace(tc.global_fit, enabled=False)), truth),
    }
    result["global"] = {k: _brief(v) for k, v in glob.items()}
    down = {
        f"{f:g}": run(capture, replace(tc, model=replace(tc.model, fraction=f)), truth)
        for f in SWEEP_DOWNSAMPLE
    }
    result["downsample"] = {k: _brief(v) for k, v in down.items()}
    src = capture.meta.get("source", {})
    noise: dict[str, dict[str, Any]] = {}
    for level in SWEEP_NOISE:
        path = out_dir / f"noise-{level}"
        cfg = SynthConfig(
            motion=str(src.get("motion")), out=path, frames=n, start=src.get("start_frame"),
            noise=level, seed=int(src.get("seed", 0)), garment=str(src.get("garment", "none")), force=True,
            clusters=len(capture.cameras), width=capture.cameras[0].intrinsics.width,
            height=capture.cameras[0].intrinsics.height, fps=capture.fps,
        )  # fmt: skip
        try:
            cap = Capture(path)
            if cap.frame_count != n:
                raise ValueError
        except Exception:
            cap = synthesize(cfg, progress=progress)
        gt = load_ground_truth(path)
        noise[level] = run(cap, base.tracker, gt)
    result["noise"] = {k: _brief(v) for k, v in noise.items()}
    result["plots"] = _plots(glob, down, noise, out_dir)
    return result


def _brief(s: dict[str, Any]) -> dict[str, Any]:
    keys = ("mean_e_t", "p95_e_t", "max_e_t", "fps_median", "model_points", "e_t")
    return {k: s[k] for k in keys if k in s}


def _plots(glob: dict[str, Any], down: dict[str, Any], noise: dict[str, Any], out: Path) -> list[str]:
    # matplotlib takes about half a second to import, and only the plots need it.
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for name, runs, title in (
        ("fig5_global.png", glob, "Tracking error with and without global fitting (Fig. 5)"),
        ("fig6_downsample.png", down, "Tracking error vs model downsampling (Fig. 6)"),
        ("fig7_noise.png", noise, "Tracking error vs noise level (Fig. 7)"),
    ):
        fig, ax = plt.subplots(figsize=(8, 3.5), dpi=100)
        for label, s in runs.items():
            ax.plot(s["e_t"], label=f"{label} (mean {s['mean_e_t']:.3f})")
        ax.set_xlabel("frame")
        ax.set_ylabel("e_t (joint error / bounding radius)")
        ax.set_title(title)
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(out / name)
        plt.close(fig)
        paths.append(str(out / name))
    return paths


def format_sweep(r: dict[str, Any]) -> str:
    lines = [f"sweep over {r['frames']} frames of {r['capture']}", ""]
    for section, title in (
        ("global", "global fitting"),
        ("downsample", "model fraction"),
        ("noise", "noise"),
    ):
        lines.append(f"{title:<16} {'mean e_t':>9} {'p95 e_t':>9} {'max e_t':>9} {'fps':>7}")
        for k, v in r[section].items():
            e = (v["mean_e_t"], v["p95_e_t"], v["max_e_t"])
            lines.append(f"{k:<16} {e[0]:>9.4f} {e[1]:>9.4f} {e[2]:>9.4f} {v['fps_median']:>7.1f}")
        lines.append("")
    lines.append("plots: " + ", ".join(r["plots"]))
    return "\n".join(lines)
