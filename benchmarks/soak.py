"""Soak: one direction for --minutes, watching every process's memory and file descriptors.

    python benchmarks/soak.py [--minutes 10] [--capture data/captures/default-a] [--rerun save|none]

bench_live.py's one-direction set-up (its helpers, imported): routers A and B, site A's replay
(looping) and encoder, a decoder on B watching A (without bench_live's ``--poses-out``),
recording to an .rrd with ``--rerun save`` (the default) or not (``--rerun none``). Every 5 s it
samples each process's RSS (VmRSS, and RssAnon: the heap, without mapped capture files and
shared-memory pools) and open file descriptors, each with its children's (the encoder's packing
worker). Prints one JSON object: per process the RSS at 1 minute and at the end and its growth
(target <= 20 MB), and the largest growth at any sample after the first minute, the fd counts then
(target: no growth), frames encoded, decoded, dropped (counted) and lost, and the recording's size
and parts (the decoder's default: a part every 2 minutes). Never run by CI.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_live import _children, _children_of, _direction, _start, _stop, _summary

TARGET_RSS_GROWTH_MB = 20.0


def _rss_mb(pid: int, field: str = "VmRSS") -> float | None:
    """VmRSS (all resident pages), or RssAnon (the heap: what a leak grows; not the capture's
    memory-mapped files, RssFile, nor the shared-memory pools, RssShmem) of /proc/PID/status."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(f"{field}:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def _fds(pid: int) -> int | None:
    try:
        return len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return None


def _sample(pid: int) -> dict[str, Any]:
    """RSS (MB) and fds of a process, and the same summed over it and its descendants."""
    kids = _children_of(pid)
    rss, anon, fds = _rss_mb(pid), _rss_mb(pid, "RssAnon"), _fds(pid)
    tree_rss = sum(v for v in (_rss_mb(k) for k in kids) if v is not None) + (rss or 0.0)
    tree_anon = sum(v for v in (_rss_mb(k, "RssAnon") for k in kids) if v is not None) + (anon or 0.0)
    shm = _rss_mb(pid, "RssShmem")
    tree_shm = sum(v for v in (_rss_mb(k, "RssShmem") for k in kids) if v is not None) + (shm or 0.0)
    tree_fds = sum(v for v in (_fds(k) for k in kids) if v is not None) + (fds or 0)
    return {"rss_mb": rss, "fds": fds, "tree_rss_mb": round(tree_rss, 1), "tree_anon_mb": round(tree_anon, 1),
            "tree_shmem_mb": round(tree_shm, 1), "tree_fds": tree_fds, "children": len(kids)}  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--capture", type=Path, default=Path("data/captures/default-a"))
    ap.add_argument("--residuals", type=float, default=None, help="encoder residual level, percent")
    ap.add_argument("--rerun", choices=("save", "none"), default="save", help="the decoder's sink (save)")
    ap.add_argument("--workdir", type=Path, default=None, help="logs, summaries, the .rrd (a temp dir)")
    a = ap.parse_args()
    if not (a.capture / "capture.json").is_file():
        print(f"soak: no capture at {a.capture} (run `skelcomp captures`)", file=sys.stderr)
        return 2
    wd = a.workdir or Path(tempfile.mkdtemp(prefix="skelcomp-soak-"))
    wd.mkdir(parents=True, exist_ok=True)
    ns = argparse.Namespace(capture=a.capture, residuals=a.residuals, input_stride=None, both=False)
    children = _children(ns, wd)
    rrd = wd / "soak-B-watching-A.rrd"
    dec = next(c for c in children if c.name == "decoder-B")
    # The decoder as a site runs it: without bench_live's --poses-out, which keeps every frame's
    # poses (about 1 KB a frame) for the benchmark's e_t.
    i = dec.argv.index("--poses-out")
    del dec.argv[i : i + 2]
    if a.rerun == "save":
        dec.argv[dec.argv.index("--rerun") + 1] = f"save:{rrd}"
    stop = {"flag": False}
    signal.signal(signal.SIGINT, lambda *_: stop.update(flag=True))
    signal.signal(signal.SIGTERM, lambda *_: stop.update(flag=True))
    duration_s = 60.0 * a.minutes
    samples: list[dict[str, Any]] = []
    at_1min: dict[str, Any] | None = None
    died = None
    try:
        _start(children, routers=2)
        t_run = time.monotonic()
        next_sample = t_run
        while time.monotonic() - t_run < duration_s and not stop["flag"]:
            dead = [c for c in children if not c.alive()]
            if dead:
                died = f"{dead[0].name}: {dead[0].last_log_line()}"
                break
            now = time.monotonic()
            if now >= next_sample:
                snap = {c.name: _sample(c.proc.pid) for c in children if c.proc is not None}
                samples.append({"t_s": round(now - t_run, 1), **snap})
                if at_1min is None and now - t_run >= 60.0:
                    at_1min = samples[-1]
                if len(samples) % 12 == 0:
                    rss = json.dumps({k: v["tree_rss_mb"] for k, v in snap.items()})
                    print(f"soak: {now - t_run:.0f} s, RSS MB {rss}", file=sys.stderr, flush=True)
                next_sample += 5.0
            time.sleep(0.2)
        ran_s = time.monotonic() - t_run
        end = {c.name: _sample(c.proc.pid) for c in children if c.proc is not None}
    finally:
        _stop(children)
    s = {c.name: _summary(c) for c in children}
    per_process: dict[str, Any] = {}
    first_t = (at_1min or samples[0])["t_s"] if samples else 0.0
    for name, e in end.items():
        first = (at_1min or samples[0])[name] if samples else None
        growth = anon_growth = peak = private = None
        if first and first["tree_rss_mb"] is not None and e["tree_rss_mb"] is not None:
            growth = round(e["tree_rss_mb"] - first["tree_rss_mb"], 1)
            anon_growth = round(e["tree_anon_mb"] - first["tree_anon_mb"], 1)
            # The largest growth at any sample after the first minute (the recording's parts make
            # the decoder's a sawtooth: the end alone could fall just after a part closed).
            later = [x[name]["tree_rss_mb"] for x in samples if x["t_s"] >= first_t and name in x]
            top = max([e["tree_rss_mb"], *[v for v in later if v is not None]])
            peak = round(top - first["tree_rss_mb"], 1)
            # Without the shared-memory pages (RssShmem): another process's pool (the replay's
            # frames, read by the encoder) counts in a reader's RSS as its pages are first read.
            private = round(
                (e["tree_rss_mb"] - e["tree_shmem_mb"]) - (first["tree_rss_mb"] - first["tree_shmem_mb"]), 1
            )
        per_process[name] = {
            "rss_mb_at_1min": first and first["tree_rss_mb"],
            "rss_mb_end": e["tree_rss_mb"],
            "rss_growth_mb": growth,
            "rss_peak_growth_mb": peak,
            "rss_without_shmem_growth_mb": private,
            "shmem_mb_at_1min": first and first["tree_shmem_mb"],
            "shmem_mb_end": e["tree_shmem_mb"],
            "anon_mb_at_1min": first and first["tree_anon_mb"],
            "anon_mb_end": e["tree_anon_mb"],
            "anon_growth_mb": anon_growth,
            "fds_at_1min": first and first["tree_fds"],
            "fds_end": e["tree_fds"],
            "with_children": e["children"],
        }
    parts = sorted(rrd.parent.glob(f"{rrd.stem}*.rrd"))
    d = _direction(s["encoder-A"], s["replay-A"], s["decoder-B"])
    encoded, decoded = s["encoder-A"].get("frames_encoded") or 0, s["decoder-B"].get("frames_decoded") or 0
    out = {
        "benchmark": "soak",
        "minutes": round(ran_s / 60, 2),
        "capture": str(a.capture),
        "workdir": str(wd),
        "died": died,
        "exit_codes": {c.name: c.runs[-1]["exit_code"] for c in children if c.runs},
        "processes": per_process,
        "frames_encoded": encoded,
        "frames_decoded": decoded,
        "steps_dropped_counted": d["steps_dropped"],
        "frames_lost": d["frames_lost"],
        "encoded_not_decoded": encoded - decoded,
        "decoder_rejected": s["decoder-B"].get("rejected"),
        "encoder_fps": d["encoder_fps"],
        "decoder_fps": d["decoder_fps"],
        "latency_ms_p50": d["latency_ms_p50"],
        "latency_ms_p95": d["latency_ms_p95"],
        "recording_bytes": sum(p.stat().st_size for p in parts) if parts else None,
        "recording_parts": [str(p) for p in parts],
        "targets_met": {
            "rss_growth<=20MB": all(
                p["rss_growth_mb"] is not None and p["rss_growth_mb"] <= TARGET_RSS_GROWTH_MB
                for p in per_process.values()
            ),
            "rss_peak_growth<=20MB": all(
                p["rss_peak_growth_mb"] is not None and p["rss_peak_growth_mb"] <= TARGET_RSS_GROWTH_MB
                for p in per_process.values()
            ),
            "no_fd_growth": all(
                p["fds_at_1min"] is not None and p["fds_end"] <= p["fds_at_1min"]
                for p in per_process.values()
            ),
            "no_frames_lost": d["frames_lost"] == 0 and encoded - decoded <= 1,
        },
        "samples": samples,
    }
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
