"""Flood benchmark: the decoder's rate with and without 10,000 garbage packets a second on its topic.

    python benchmarks/bench_flood.py [--capture data/captures/default-a] [--duration 60] [--pairs 1]

bench_live.py's one-direction set-up (routers A and B, site A's replay and encoder, a decoder on B
watching A), run clean and then with ``tests.flood_publisher`` putting ``--rate`` garbage packets a
second on ``ti/A/skc/frame`` as a client of router A (site A's own router: what a process holding
A's own credentials may do), ``--pairs`` times, clean and flooded alternately. Prints one JSON
object: per run the decoder's and the encoder's fps, frames lost, rejected packets, the decoder's
log lines about them, the flood's achieved rate; and the median flooded / clean decoder fps
(target >= 0.9). Never run by CI.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np
from bench_live import _children, _cores, _cpu_s, _cpu_tree_s, _start, _stop, _summary

ROOT = Path(__file__).resolve().parent.parent
TARGET_RATIO = 0.9


def _reject_lines(log: Path) -> int:
    try:
        text = log.read_text(errors="replace")
    except OSError:
        return 0
    return sum(1 for ln in text.splitlines() if "WARNING" in ln and "rejected" in ln)


def one_run(a: argparse.Namespace, wd: Path, flood: bool) -> dict[str, Any]:
    wd.mkdir(parents=True, exist_ok=True)
    ns = argparse.Namespace(capture=a.capture, residuals=a.residuals, input_stride=None, both=False)
    children = _children(ns, wd)
    flood_proc: subprocess.Popen[bytes] | None = None
    flood_json = wd / "flood.json"
    try:
        _start(children, routers=2)
        t_run = time.monotonic()
        if flood:
            ep = children[0].argv[children[0].argv.index("--listen") + 1]  # router A
            with (wd / "flood.log").open("wb") as log:
                flood_proc = subprocess.Popen(
                    [sys.executable, "-m", "tests.flood_publisher", "--connect", ep,
                     "--key", "ti/A/skc/frame", "--rate", f"{a.rate:g}", "--summary", str(flood_json)],
                    cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                )  # fmt: skip
        dec = next(c for c in children if c.name == "decoder-B")
        assert dec.proc is not None
        cpu0 = _cpu_s(dec.proc.pid)
        tree0 = {c.name: _cpu_tree_s(c.proc.pid) for c in children if c.proc is not None}
        flood0 = _cpu_s(flood_proc.pid) if flood_proc is not None else None
        while time.monotonic() - t_run < a.duration:
            dead = [c for c in children if not c.alive()]
            if dead:
                print(f"bench_flood: {dead[0].name} exited: {dead[0].last_log_line()}", file=sys.stderr)
                break
            time.sleep(0.2)
        ran_s = time.monotonic() - t_run
        cpu1 = _cpu_s(dec.proc.pid)
        cores = _cores(children, _cpu_tree_s, tree0, ran_s)
        flood1 = _cpu_s(flood_proc.pid) if flood_proc is not None else None
        if flood0 is not None and flood1 is not None:
            cores["flood"] = round((flood1 - flood0) / ran_s, 2)
        load = [round(v, 2) for v in os.getloadavg()]
    finally:
        if flood_proc is not None:
            flood_proc.terminate()
            flood_proc.wait(30)
        _stop(children)
    s = {c.name: _summary(c) for c in children}
    d, e = s["decoder-B"], s["encoder-A"]
    f = json.loads(flood_json.read_text()) if flood_json.is_file() else {}
    return {
        "flood": flood,
        "ran_s": round(ran_s, 1),
        "decoder_fps": d.get("fps"),
        "decoder_frames_decoded": d.get("frames_decoded"),
        "encoder_fps": e.get("fps"),
        "encoder_frames_encoded": e.get("frames_encoded"),
        "frames_lost": d.get("frames_lost"),
        "rejected": d.get("rejected"),
        "queue_overflow": d.get("queue_overflow"),
        "decoder_reject_log_lines": _reject_lines(Path(dec.runs[-1]["log"])),
        "decoder_cores": round((cpu1 - cpu0) / ran_s, 2) if cpu0 is not None and cpu1 is not None else None,
        "latency_ms_p95": d.get("latency_ms_p95"),
        "cores_used_with_children": cores,
        "load_avg_1_5_15_at_end": load,
        "flood_sent": f.get("sent"),
        "flood_rate": f.get("rate"),
        "exit_codes": {c.name: c.runs[-1]["exit_code"] for c in children if c.runs},
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--capture", type=Path, default=Path("data/captures/default-a"))
    ap.add_argument("--duration", type=float, default=60.0, help="seconds of streaming per run (60)")
    ap.add_argument("--pairs", type=int, default=1, help="clean + flooded runs, alternately (1)")
    ap.add_argument("--rate", type=float, default=10_000.0, help="garbage packets a second (10000)")
    ap.add_argument("--residuals", type=float, default=None, help="encoder residual level, percent")
    ap.add_argument("--workdir", type=Path, default=None, help="logs and summaries (a temp dir)")
    a = ap.parse_args()
    if not (a.capture / "capture.json").is_file():
        print(f"bench_flood: no capture at {a.capture} (run `skelcomp captures`)", file=sys.stderr)
        return 2
    wd = a.workdir or Path(tempfile.mkdtemp(prefix="skelcomp-bench-flood-"))
    runs = []
    for i in range(a.pairs):
        for flood in (False, True):
            runs.append(one_run(a, wd / f"{i}-{'flood' if flood else 'clean'}", flood))
            print(json.dumps(runs[-1]), file=sys.stderr, flush=True)
    clean = [r["decoder_fps"] for r in runs if not r["flood"] and r["decoder_fps"]]
    flooded = [r["decoder_fps"] for r in runs if r["flood"] and r["decoder_fps"]]
    c, fl = (float(np.median(v)) if v else None for v in (clean, flooded))
    ratio = round(fl / c, 3) if c and fl else None
    out = {
        "benchmark": "flood",
        "capture": str(a.capture),
        "duration_s": a.duration,
        "rate": a.rate,
        "workdir": str(wd),
        "machine_cores": os.cpu_count(),
        "decoder_fps_clean_median": c,
        "decoder_fps_flooded_median": fl,
        "flooded_over_clean": ratio,
        "target_met": {"flooded>=0.9*clean": ratio is not None and ratio >= TARGET_RATIO},
        "runs": runs,
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
