"""Live benchmark: one site's replay and encoder, the other site's decoder, through two linked routers.

    python benchmarks/bench_live.py [--capture data/captures/default-a] [--duration 60]
    python benchmarks/bench_live.py --both [--capture-b data/captures/default-b]   # both directions

``one`` (default): router A and router B (B dials A), replay + encoder of site A on router A, a
decoder watching A on router B (``--rerun none``), all separate processes. ``--both``: two full
sites at once, each decoder watching the other (what ``skelcomp demo`` runs).

Every process runs for --duration seconds after the last one started, is stopped with SIGTERM and
writes its JSON summary; this prints one JSON object with the figures of issue 5's targets:
encoder fps, share of time steps dropped, latency p50/p95 and the replay's achieved rate.
Never run by CI.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np

from services.sites.site import Child, free_port, wait_for_port

TARGET_FPS = 14.5
TARGET_DROPPED_PCT = 3.0
TARGET_P95_MS = 150.0


def _start(children: list[Child], routers: int) -> None:
    for i, ch in enumerate(children):
        ch.start()
        if i < routers:  # the routers first, and listening, before anyone dials them
            ep = ch.argv[ch.argv.index("--listen") + 1]
            host, _, port = ep[4:].rpartition(":")
            if not wait_for_port(host, int(port), 20.0, ch.alive):
                raise SystemExit(f"bench_live: {ch.name} did not come up: {ch.last_log_line()}")


def _stop(children: list[Child], grace_s: float = 15.0) -> None:
    # Workers first, then routers: the same order as `skelcomp site`.
    for group in (
        [c for c in children if not c.name.startswith("router")],
        [c for c in children if c.name.startswith("router")],
    ):
        for ch in group:
            if ch.alive():
                ch.signal(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for ch in group:
            assert ch.proc is not None
            try:
                ch.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except Exception:
                ch.signal(signal.SIGKILL)
                ch.proc.wait()
            ch.reap()
            ch.signal(signal.SIGKILL)


def _cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of a live process (all its threads), from /proc."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2 :].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _children_of(pid: int) -> list[int]:
    """Every descendant process of `pid` (the encoder's packing worker, the decoder's viewer)."""
    out: list[int] = []
    try:
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
    except OSError:
        return out
    for t in tasks:
        try:
            kids = [int(k) for k in (t / "children").read_text().split()]
        except OSError:
            continue
        for k in kids:
            out += [k, *_children_of(k)]
    return out


def _cpu_tree_s(pid: int) -> float | None:
    """CPU seconds of a process and of its descendants alive now."""
    own = _cpu_s(pid)
    if own is None:
        return None
    return own + sum(_cpu_s(k) or 0.0 for k in _children_of(pid))


def _summary(ch: Child) -> dict[str, Any]:
    try:
        s = json.loads(ch.summary_path(0).read_text())
        return s if isinstance(s, dict) else {}
    except (OSError, ValueError):
        return {}


def live_e_t(capture: Path, steps_json: Path, poses_npz: Path) -> dict[str, Any] | None:
    """The paper's e_t of what the remote site received: each decoded frame's link poses against
    the capture's ground truth of the frame that was encoded (found by its capture time in the
    replay's step log). Only this benchmark reads the truth."""
    from skelcomp_core.capture import Capture, load_ground_truth, load_initial_skeleton
    from skelcomp_core.metrics import bounding_ball, normalized_joint_error

    if (
        not (capture / "truth" / "truth.json").is_file()
        or not steps_json.is_file()
        or not poses_npz.is_file()
    ):
        return None
    steps = json.loads(steps_json.read_text())
    frame_at = dict(zip(steps["capture_time_s"], steps["frame"], strict=True))
    got = np.load(poses_npz)
    truth = load_ground_truth(capture)
    skel = load_initial_skeleton(capture)
    # The tracker's named points (Tracker._named_points): proximal joints, then leaf ends.
    names: list[str] = []
    src: list[tuple[int, float]] = []
    for i, lk in enumerate(skel.links):
        if lk.joint_name and lk.joint_name not in names:
            names.append(lk.joint_name)
            src.append((i, 0.0))
    for i, lk in enumerate(skel.links):
        if lk.end_name and lk.end_name not in names:
            names.append(lk.end_name)
            src.append((i, lk.length_m))
    pairs = [(k, truth.joint_names.index(n)) for k, n in enumerate(names) if n in truth.joint_names]
    cap = Capture(capture)
    radius: dict[int, float] = {}
    e_t: list[float] = []
    for t, T in zip(got["capture_time_s"], got["poses"].astype(np.float64), strict=True):
        frame = frame_at.get(float(t))
        if frame is None or len(T) != len(skel.links):
            continue
        if frame not in radius:
            radius[frame] = bounding_ball(cap.fuse(frame, stride=4).points_world)[1]
        pts = np.array([T[i, :3, 2] * a + T[i, :3, 3] for i, a in src])
        est = pts[[k for k, _ in pairs]]
        e_t.append(normalized_joint_error(est, truth.joints_m[frame, [g for _, g in pairs]], radius[frame]))
    if not e_t:
        return None
    arr = np.asarray(e_t)
    return {
        "frames_scored": len(arr),
        "mean_e_t": round(float(arr.mean()), 4),
        "max_e_t": round(float(arr.max()), 4),
    }


def per_loop(enc: dict[str, Any]) -> dict[str, Any] | None:
    """The sender's measured D1 PSNR per loop of the capture, and how far each loop strays from the
    median of all (issue 13: within 3 dB on every loop)."""
    loops = enc.get("quality_by_loop") or []
    if not loops:
        return None
    overall = enc.get("d1_psnr_db_median")
    worst = max((abs(lp["d1_psnr_db_median"] - overall) for lp in loops), default=None) if overall else None
    lowest = min((lp["d1_psnr_db_min"] for lp in loops), default=None)
    return {
        "loops": len(loops),
        "d1_psnr_db_median": overall,
        "largest_loop_median_deviation_db": None if worst is None else round(worst, 2),
        "lowest_frame_db": lowest,
        "by_loop": loops,
    }


def _direction(enc: dict[str, Any], rep: dict[str, Any], dec: dict[str, Any]) -> dict[str, Any]:
    encoded = enc.get("frames_encoded") or 0
    dropped = enc.get("steps_dropped") or 0
    incomplete = enc.get("steps_incomplete") or 0
    published = rep.get("frames_published") or 0
    steps = encoded + dropped
    dropped_pct = 100.0 * dropped / steps if steps else None
    # Independent of how the encoder counts: time steps the replay sent that never got encoded.
    not_encoded_pct = 100.0 * max(0, published - encoded) / published if published else None
    p95 = dec.get("latency_ms_p95")
    return {
        "encoder_fps": enc.get("fps"),
        "frames_encoded": encoded,
        "steps_dropped": dropped,
        "steps_incomplete": incomplete,
        "steps_dropped_pct": dropped_pct,
        "published_not_encoded_pct": not_encoded_pct,
        "replay_frames_published": published,
        "replay_achieved_fps": rep.get("achieved_fps"),
        "decoder_frames_decoded": dec.get("frames_decoded"),
        "decoder_fps": dec.get("fps"),
        "frames_lost": dec.get("frames_lost"),
        "mbit_s": dec.get("mbit_s"),
        "ratio": dec.get("ratio"),
        "latency_ms_p50": dec.get("latency_ms_p50"),
        "latency_ms_p95": p95,
        "targets_met": {
            "encoder_fps>=14.5": (enc.get("fps") or 0.0) >= TARGET_FPS,
            "dropped<=3%": dropped_pct is not None and dropped_pct <= TARGET_DROPPED_PCT,
            "latency_p95<=150ms": p95 is not None and p95 <= TARGET_P95_MS,
        },
    }


def _args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--capture", type=Path, default=Path("data/captures/default-a"))
    ap.add_argument("--capture-b", type=Path, default=Path("data/captures/default-b"))
    ap.add_argument("--duration", type=float, default=60.0, help="seconds of streaming (60)")
    ap.add_argument("--both", action="store_true", help="both directions at once (two full sites)")
    ap.add_argument("--residuals", type=float, default=None, help="encoder residual level, percent")
    ap.add_argument("--input-stride", type=int, default=None, help="encoder input stride (4; 2 is slower)")
    ap.add_argument("--workdir", type=Path, default=None, help="logs and summaries (a temp dir)")
    ap.add_argument(
        "--init", choices=("truth", "auto"), default="truth",
        help="the encoders' start skeleton: truth (each replay serves its capture's truth skeleton, "
        "--skeleton; the default, as issue 13's figures were measured) or auto (estimated by the encoder)",
    )  # fmt: skip
    ap.add_argument(
        "--tls", action="store_true",
        help="link the routers over mTLS with access control, as sites do by default (throw-away "
        "certificates in the work dir); without it, plain TCP (--insecure)",
    )  # fmt: skip
    return ap.parse_args()


def make_certs(wd: Path) -> Path:
    """A throw-away federation (a CA, sites A and B on 127.0.0.1) in the work dir, made once."""
    certs = wd / "certs"
    subprocess.run(
        [sys.executable, "-m", "services.cli", "certs", "federation", "--dir", str(certs),
         "--if-missing", "A=127.0.0.1", "B=127.0.0.1"],
        check=True, stdout=subprocess.DEVNULL,
    )  # fmt: skip
    return certs


def _routers(a: argparse.Namespace, wd: Path, ea: str, eb: str, child: Callable[..., Child]) -> list[Child]:
    """Router A and router B (B dials A): over mTLS with each site's access rules (`--tls`; the
    services keep their loopback tcp/ endpoints), or plain TCP (`--insecure`)."""
    if not getattr(a, "tls", False):
        return [
            child("router-A", "router", "--site", "A", "--listen", ea, "--insecure"),
            child("router-B", "router", "--site", "B", "--listen", eb, "--connect", ea, "--insecure"),
        ]
    certs = make_certs(wd)
    link = f"tls/127.0.0.1:{free_port()}"
    sec = ["--certs", str(certs)]
    return [
        child("router-A", "router", "--site", "A", "--listen", link, "--listen", ea, *sec, "--peer", "B"),
        child("router-B", "router", "--site", "B", "--listen", eb, "--connect", link, *sec, "--peer", "A"),
    ]


def _children(a: argparse.Namespace, wd: Path) -> list[Child]:
    """Routers first (B dials A), then the encoders and decoders, the replays last."""
    pa, pb = free_port(), free_port()
    ea, eb = f"tcp/127.0.0.1:{pa}", f"tcp/127.0.0.1:{pb}"
    res = [] if a.residuals is None else ["--residuals", f"{a.residuals:g}"]
    res += [] if a.input_stride is None else ["--input-stride", str(a.input_stride)]

    def child(name: str, *argv: str) -> Child:
        return Child(name, list(argv), wd)

    children = [*_routers(a, wd, ea, eb, child),
        child("encoder-A", "encoder", "--site", "A", "--connect", ea, *res),
        child("decoder-B", "decoder", "--watch", "A", "--connect", eb, "--rerun", "none",
              "--poses-out", str(wd / "poses-B.npz")),
    ]  # fmt: skip
    if a.both:
        children += [
            child("encoder-B", "encoder", "--site", "B", "--connect", eb, *res),
            child("decoder-A", "decoder", "--watch", "B", "--connect", ea, "--rerun", "none",
                  "--poses-out", str(wd / "poses-A.npz")),
            child("replay-B", "replay", str(a.capture_b), "--site", "B", "--connect", eb, "--loop",
                  "--steps-out", str(wd / "steps-B.json"), *given_skeleton(a, a.capture_b)),
        ]  # fmt: skip
    children.append(
        child("replay-A", "replay", str(a.capture), "--site", "A", "--connect", ea, "--loop",
              "--steps-out", str(wd / "steps-A.json"), *given_skeleton(a, a.capture))
    )  # fmt: skip
    return children


def given_skeleton(a: argparse.Namespace, capture: Path) -> list[str]:
    """A replay's `--skeleton` of its capture's truth (`--init truth`), or none (`--init auto`)."""
    if getattr(a, "init", "truth") == "auto":
        return []
    return ["--skeleton", str(Path(capture) / "truth" / "initial_skeleton.json")]


def _cores(children: list[Child], cpu: Callable[[int], float | None], before: dict[str, float | None],
           ran_s: float) -> dict[str, float | None]:  # fmt: skip
    """Cores each process used since `before` (1.0 = one core), by `cpu(pid)` seconds."""
    out: dict[str, float | None] = {}
    for c in children:
        c1 = cpu(c.proc.pid) if c.proc is not None else None
        c0 = before.get(c.name)
        out[c.name] = round((c1 - c0) / ran_s, 2) if c1 is not None and c0 is not None else None
    return out


def _run(children: list[Child], duration_s: float) -> dict[str, Any]:
    """Start everything, stream for `duration_s` (or until a child dies or a signal), stop
    everything; the run's timings and where the two cores went."""
    stop = {"flag": False}
    signal.signal(signal.SIGINT, lambda *_: stop.update(flag=True))
    signal.signal(signal.SIGTERM, lambda *_: stop.update(flag=True))
    t_start = time.monotonic()
    try:
        _start(children, routers=2)
        t_run = time.monotonic()
        cpu0 = {c.name: _cpu_s(c.proc.pid) for c in children if c.proc is not None}
        tree0 = {c.name: _cpu_tree_s(c.proc.pid) for c in children if c.proc is not None}
        while time.monotonic() - t_run < duration_s and not stop["flag"]:
            dead = [c for c in children if not c.alive()]
            if dead:
                print(f"bench_live: {dead[0].name} exited: {dead[0].last_log_line()}", file=sys.stderr)
                break
            time.sleep(0.2)
        ran_s = time.monotonic() - t_run
        # Where the two cores went during the run: cores used by each process (1.0 = one core).
        cores = _cores(children, _cpu_s, cpu0, ran_s)
        tree = _cores(children, _cpu_tree_s, tree0, ran_s)
        load = os.getloadavg()
    finally:
        _stop(children)
    return {"ran_s": ran_s, "startup_s": t_run - t_start, "cores": cores, "tree": tree, "load": load}


def main() -> int:
    a = _args()
    for cap in [a.capture] + ([a.capture_b] if a.both else []):
        if not (cap / "capture.json").is_file():
            print(f"bench_live: no capture at {cap} (run `skelcomp captures`)", file=sys.stderr)
            return 2
    wd = a.workdir or Path(tempfile.mkdtemp(prefix="skelcomp-bench-live-"))
    wd.mkdir(parents=True, exist_ok=True)
    children = _children(a, wd)
    r = _run(children, a.duration)
    s = {c.name: _summary(c) for c in children}
    out: dict[str, Any] = {
        "benchmark": "live",
        "mode": "both" if a.both else "one",
        "duration_s": round(r["ran_s"], 1),
        "startup_s": round(r["startup_s"], 1),
        "capture": str(a.capture),
        "residuals": a.residuals,
        "workdir": str(wd),
        "exit_codes": {c.name: c.runs[-1]["exit_code"] for c in children if c.runs},
        "cores_used": r["cores"],
        "cores_used_with_children": r["tree"],
        "machine_cores": os.cpu_count(),
        "load_avg_1_5_15_at_end": [round(v, 2) for v in r["load"]],
        "A_to_B": _direction(s["encoder-A"], s["replay-A"], s["decoder-B"]),
    }
    out["A_to_B"]["live_e_t"] = live_e_t(a.capture, wd / "steps-A.json", wd / "poses-B.npz")
    out["A_to_B"]["sender_d1_per_loop"] = per_loop(s["encoder-A"])
    if a.both:
        out["capture_b"] = str(a.capture_b)
        out["B_to_A"] = _direction(s["encoder-B"], s["replay-B"], s["decoder-A"])
        out["B_to_A"]["live_e_t"] = live_e_t(a.capture_b, wd / "steps-B.json", wd / "poses-A.npz")
        out["B_to_A"]["sender_d1_per_loop"] = per_loop(s["encoder-B"])
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
