"""WAN benchmark: one direction (A's stream watched at B), full rig, through the link emulator.

    python benchmarks/bench_wan.py [--capture data/captures/default-a] [--duration 30]
                                   [--scenarios clean,delay40_hold1,...] [--residuals 100]
                                   [--keyframe-every N]

Per scenario a fresh rig: router A, the emulator (services/tools/wanproxy.py, in this process) on
127.0.0.1 in front of it, router B dialling the emulator, A's encoder and replay on router A, a
decoder watching A on router B, and a probe (a zenoh client in this process on router B, subscribed
to A's frames and stats: what arrives when, the residual level of each frame). Once frames flow
(the warm-up), the scenario's link is set or its event run, and the figures are taken over the
window that follows, from the probe (arrival at router B's side; the decoder rebuilds a frame about
4 ms after): fps, latency p50/p95 (capture to arrival), Mbit/s, frames lost (sequence gaps within
an epoch), epochs, the residual level; for the events, the resume time (link back -> the first frame
arriving after it: ``resume_s``; -> the first frame *captured* after it: ``fresh_s``). Every process
is checked still to be its first run (none restarted), but router B where the scenario kills it.
Prints one JSON object. Never run by CI.

The router command lines are built in one place, :func:`router_argv` (a transport switch such as
TLS goes there and in :func:`link_endpoint`).
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import signal
import statistics
import sys
import tempfile
import threading
import time
import timeit
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench_live import _stop, _summary, given_skeleton, make_certs  # type: ignore[import-not-found]

from services.sites.site import Child, free_port, wait_for_port
from services.tools.wanproxy import LinkShape, WanProxy

SCENARIOS = (
    "clean",
    "delay40_hold1",
    "hold3_cap10",
    "stall5",
    "reset5",
    "router_b_kill",
)
EVENT_AT_S = 8.0  # into the window
OUTAGE_S = 5.0
ROUTER_RESTART_DELAY_S = 1.0  # what `skelcomp site` waits before it restarts a child


# --------------------------------------------------------------------------------------------------
# The rig
# --------------------------------------------------------------------------------------------------


def link_endpoint(port: int) -> str:
    """The endpoint of a router (or the emulator in front of one) on this machine."""
    return f"tcp/127.0.0.1:{port}"


def router_argv(
    site: str, listen_port: int, connect_port: int | None = None, tls: tuple[Path, int] | None = None
) -> list[str]:
    """`skelcomp router` for a site: the one place router command lines are built.

    The dialling router (B) runs without shared memory: two routers on one machine would otherwise
    pass every payload over /dev/shm and only its descriptor through the emulator (measured: 27 KB
    through the proxy for 8 Mbit/s of stream), which no wide-area link can do. A's services keep
    their shared memory with router A.

    `tls` = (certificates directory, router A's tls/ port): the site link runs over mTLS with each
    site's access rules, as sites do by default; A listens for B on that port (the emulator forwards
    to it), B dials the emulator with tls/, and the services keep their loopback tcp/ endpoints."""
    argv = ["router", "--site", site, "--listen", link_endpoint(listen_port)]
    if tls is None:
        argv += ["--insecure"]
    else:
        certs, tls_port = tls
        argv += ["--certs", str(certs), "--peer", "B" if site == "A" else "A"]
        if connect_port is None:
            argv += ["--listen", f"tls/127.0.0.1:{tls_port}"]
    if connect_port is not None:
        dial = f"tls/127.0.0.1:{connect_port}" if tls is not None else link_endpoint(connect_port)
        argv += ["--connect", dial, "--no-shm"]
    return argv


@dataclass
class Probe:
    """A zenoh client on router B recording A's frames and stats as they arrive."""

    port: int
    frames: list[tuple[float, int, int, float, float, int]] = field(default_factory=list)
    levels: list[tuple[float, float]] = field(default_factory=list)  # (wall, encoder residual level)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def open(self) -> None:
        import zenoh

        from protocol import FramePacket, StatsMessage, decode_as
        from services.live import topics

        self.session = zenoh.open(topics.zenoh_config("client", connect=[link_endpoint(self.port)]))

        def on_frame(s: zenoh.Sample) -> None:
            t = time.time()
            data = s.payload.to_bytes()
            fp = decode_as(data, FramePacket)
            with self.lock:
                self.frames.append((t, fp.epoch, fp.seq, fp.capture_time_s, fp.residual_level, len(data)))

        def on_stats(s: zenoh.Sample) -> None:
            st = decode_as(s.payload.to_bytes(), StatsMessage)
            with self.lock:
                self.levels.append((time.time(), st.values.get("residual_level", -1.0)))

        self.subs = [
            self.session.declare_subscriber(topics.frame("A"), on_frame),
            self.session.declare_subscriber(topics.stats("A"), on_stats),
        ]

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.session.close()

    def since(self, t0: float, t1: float = float("inf")) -> list[tuple[float, int, int, float, float, int]]:
        with self.lock:
            return [f for f in self.frames if t0 <= f[0] < t1]


def _children(
    a: argparse.Namespace, wd: Path, pa: int, pb: int, proxy_port: int, tls: tuple[Path, int] | None
) -> list[Child]:
    res = ["--residuals", f"{a.residuals:g}"]
    res += [] if a.adapt else ["--no-adapt"]
    res += [] if a.adapt_tail_ms is None else ["--adapt-tail-ms", f"{a.adapt_tail_ms:g}"]
    res += ["--keyframe-every", str(a.keyframe_every)]

    def child(name: str, argv: list[str]) -> Child:
        return Child(name, argv, wd)

    return [
        child("router-A", router_argv("A", pa, tls=tls)),
        child("router-B", router_argv("B", pb, proxy_port, tls=tls)),
        child("encoder-A", ["encoder", "--site", "A", "--connect", link_endpoint(pa), *res]),
        child("decoder-B", ["decoder", "--watch", "A", "--site", "B", "--connect", link_endpoint(pb),
                            "--rerun", "none"]),
        child("replay-A", ["replay", str(a.capture), "--site", "A", "--connect", link_endpoint(pa),
                           "--loop", *given_skeleton(a, a.capture)]),
    ]  # fmt: skip


def _wait_listening(ch: Child, timeout_s: float = 20.0) -> None:
    port = int(ch.argv[ch.argv.index("--listen") + 1].rpartition(":")[2])
    if not wait_for_port("127.0.0.1", port, timeout_s, ch.alive):
        raise SystemExit(f"bench_wan: {ch.name} did not come up: {ch.last_log_line()}")


# --------------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------------


def _pct(v: list[float], q: float) -> float | None:
    if not v:
        return None
    s = sorted(v)
    return round(s[min(len(s) - 1, round(q / 100 * (len(s) - 1)))], 1)


def window_figures(frames: list[tuple[float, int, int, float, float, int]], span_s: float) -> dict[str, Any]:
    """fps, latency, Mbit/s, frames lost (sequence gaps within an epoch), epochs and residual levels
    of the frames that arrived in a window of span_s seconds."""
    lat = [1e3 * (t - cap) for t, _, _, cap, _, _ in frames]
    last: dict[int, int] = {}
    lost = 0
    for _, ep, seq, *_ in frames:
        if ep in last and seq > last[ep] + 1:
            lost += seq - last[ep] - 1
        last[ep] = max(seq, last.get(ep, seq))
    levels = [f[4] for f in frames]
    return {
        "frames": len(frames),
        "fps": round(len(frames) / span_s, 2) if span_s > 0 else None,
        "latency_ms_p50": _pct(lat, 50),
        "latency_ms_p95": _pct(lat, 95),
        "latency_ms_max": _pct(lat, 100),
        "mbit_s": round(sum(f[5] for f in frames) * 8 / span_s / 1e6, 3) if span_s > 0 else None,
        "frames_lost": lost,
        "epochs": len(last),
        "residual_level_min": min(levels) if levels else None,
        "residual_level_median": statistics.median(levels) if levels else None,
    }


def resume_figures(probe: Probe, t_back: float, t_down: float) -> dict[str, Any]:
    """Link back at t_back (wall): the first frame arriving after it, and the first captured after it."""
    after = probe.since(t_back)
    first = after[0][0] - t_back if after else None
    fresh = next((f[0] - t_back for f in after if f[3] >= t_back), None)
    gap = probe.since(t_down - 5.0, t_back + 30.0)
    worst_gap = max((b[0] - a[0] for a, b in itertools.pairwise(gap)), default=None)
    return {
        "resume_s": None if first is None else round(first, 2),
        "fresh_s": None if fresh is None else round(fresh, 2),
        "longest_gap_between_frames_s": None if worst_gap is None else round(worst_gap, 2),
    }


# --------------------------------------------------------------------------------------------------
# Scenarios
# --------------------------------------------------------------------------------------------------


def _shape_for(name: str) -> LinkShape | None:
    if name == "delay40_hold1":
        return LinkShape(delay_to_client_ms=40.0, delay_to_target_ms=40.0, hold_share=0.01)
    if name.startswith("hold3_cap10"):
        return LinkShape(hold_share=0.03, rate_mbit_s=10.0)
    return None


def run_scenario(name: str, a: argparse.Namespace, wd: Path) -> dict[str, Any]:
    pa, pb = free_port(), free_port()
    tls = None
    if a.tls:
        tls = (make_certs(wd), free_port())
    proxy = WanProxy(pa if tls is None else tls[1], seed=1)  # in front of A's site-link endpoint
    proxy_port = proxy.start()
    children = _children(a, wd / name, pa, pb, proxy_port, tls)
    (wd / name).mkdir(parents=True, exist_ok=True)
    by = {c.name: c for c in children}
    probe = Probe(pb)
    out: dict[str, Any] = {"scenario": name}
    t_start = time.monotonic()
    try:
        for i, ch in enumerate(children):
            ch.start()
            if i < 2:
                _wait_listening(ch)
        probe.open()
        deadline = time.monotonic() + a.warmup_timeout
        while len(probe.frames) < 30:  # about 2 s of stream: the model is built, frames flow
            dead = [c for c in children if not c.alive()]
            if dead or time.monotonic() > deadline:
                why = f"{dead[0].name} exited: {dead[0].last_log_line()}" if dead else "no frames"
                raise SystemExit(f"bench_wan: {name}: {why}")
            time.sleep(0.2)
        out["startup_s"] = round(time.monotonic() - t_start, 1)
        t0 = time.time()
        shape = _shape_for(name)
        if shape is not None:
            proxy.link = shape
        event = _event(name, proxy, by["router-B"])
        t_end, t_down, t_back = t0 + a.duration, None, None
        if event is not None:
            time.sleep(EVENT_AT_S)
            t_down = time.time()
            t_back = event()
            t_end = max(t_end, t_back + a.after)
        while time.time() < t_end:
            time.sleep(0.2)
        t1 = time.time()
        out["link"] = proxy.stats()
        out["window_s"] = round(t1 - t0, 1)
        out["probe"] = window_figures(probe.since(t0, t1), t1 - t0)
        if t_back is not None and t_down is not None:
            out["outage_s"] = round(t_back - t_down, 2)
            out |= resume_figures(probe, t_back, t_down)
            out["after_back"] = window_figures(probe.since(t_back + 5.0, t1), t1 - t_back - 5.0)
        out["levels"] = [(round(t - t0, 1), v) for t, v in probe.levels if t >= t0]
        out["load_avg_1_5_15"] = [round(v, 2) for v in os.getloadavg()]
    finally:
        probe_close = getattr(probe, "session", None)
        if probe_close is not None:
            probe.close()
        _stop(children)
        proxy.close()
    s = {c.name: _summary(c) for c in children}
    dec, enc = s["decoder-B"], s["encoder-A"]
    dec_keys = (
        "frames_decoded",
        "fps",
        "mbit_s",
        "latency_ms_p50",
        "latency_ms_p95",
        "frames_lost",
        "epochs",
        "frames_motion_only",
        "keyframe_requests",
        "keyframe_waits",
        "keyframe_wait_s_max",
    )
    enc_keys = (
        "frames_encoded", "fps", "steps_dropped", "epochs", "residual_level", "publish_ms_median",
        "delta_frames", "keyframe_requests",
    )  # fmt: skip
    out["decoder"] = {k: dec.get(k) for k in (*dec_keys, "queue_overflow")}
    out["encoder"] = {k: enc.get(k) for k in (*enc_keys, "adapt")}
    out["runs"] = {c.name: len(c.runs) for c in children}
    out["exit_codes"] = {c.name: [r["exit_code"] for r in c.runs] for c in children}
    restarted = [
        c.name for c in children if len(c.runs) > 1 and not (name == "router_b_kill" and c.name == "router-B")
    ]
    out["processes_restarted"] = restarted  # fmt: skip
    return out


def _event(name: str, proxy: WanProxy, router_b: Child) -> Callable[[], float] | None:
    """The scenario's event: run it, return the wall time the link is back."""
    if name == "stall5":

        def stall() -> float:
            proxy.stall()
            time.sleep(OUTAGE_S)
            proxy.resume()
            return time.time()

        return stall
    if name == "reset5":

        def reset() -> float:
            proxy.reset(refuse_s=OUTAGE_S)
            time.sleep(OUTAGE_S)
            return time.time()

        return reset
    if name == "router_b_kill":

        def kill() -> float:
            router_b.signal(signal.SIGKILL)
            assert router_b.proc is not None
            router_b.proc.wait()
            router_b.reap()
            time.sleep(ROUTER_RESTART_DELAY_S)
            router_b.start()
            _wait_listening(router_b)
            return time.time()

        return kill
    return None


def _args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--capture", type=Path, default=Path("data/captures/default-a"))
    ap.add_argument("--duration", type=float, default=30.0, help="seconds of each window (30)")
    ap.add_argument("--after", type=float, default=15.0, help="seconds measured after a link is back (15)")
    ap.add_argument("--scenarios", default=",".join(SCENARIOS), help=f"comma-separated, of {SCENARIOS}")
    ap.add_argument("--residuals", type=float, default=100.0, help="encoder residual level (the ceiling)")
    ap.add_argument("--no-adapt", dest="adapt", action="store_false", help="encoder without adaptation")
    ap.add_argument("--adapt-tail-ms", type=float, default=None, metavar="MS",
                    help="the encoder's opt-in tail rule (services/live/adapt.py)")  # fmt: skip
    ap.add_argument(
        "--tls", action="store_true",
        help="the site link over mTLS with access control, as sites run by default (throw-away "
        "certificates in the work dir); without it, plain TCP (--insecure)",
    )  # fmt: skip
    ap.add_argument("--keyframe-every", type=int, default=1, metavar="N",
                    help="inter-frame residuals: a keyframe every N frames (1: intra)")  # fmt: skip
    ap.add_argument("--warmup-timeout", type=float, default=120.0)
    ap.add_argument("--workdir", type=Path, default=None)
    return ap.parse_args()


def main() -> int:
    a = _args()
    if not (a.capture / "capture.json").is_file():
        print(f"bench_wan: no capture at {a.capture} (run `skelcomp captures`)", file=sys.stderr)
        return 2
    names = [n for n in a.scenarios.split(",") if n]
    bad = [n for n in names if n not in SCENARIOS]
    if bad:
        print(f"bench_wan: unknown scenarios {bad}; known: {SCENARIOS}", file=sys.stderr)
        return 2
    wd = a.workdir or Path(tempfile.mkdtemp(prefix="skelcomp-bench-wan-"))
    calib = timeit.Timer("sum(range(10**6))").repeat(5, 10)
    out: dict[str, Any] = {
        "benchmark": "wan",
        "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
        "capture": str(a.capture),
        "residuals": a.residuals,
        "adapt": a.adapt,
        "adapt_tail_ms": a.adapt_tail_ms,
        "keyframe_every": a.keyframe_every,
        "transport": "mtls" if a.tls else "tcp",
        "calibration_sum_range_1e6_ms": round(min(calib) / 10 * 1e3, 1),
        "load_avg_at_start": [round(v, 2) for v in os.getloadavg()],
        "workdir": str(wd),
        "scenarios": {},
    }
    for n in names:
        print(f"bench_wan: {n} ...", file=sys.stderr, flush=True)
        out["scenarios"][n] = run_scenario(n, a, wd)
        p = out["scenarios"][n]["probe"]
        print(f"bench_wan: {n}: {json.dumps(p)}", file=sys.stderr, flush=True)
    calib = timeit.Timer("sum(range(10**6))").repeat(5, 10)
    out["calibration_at_end_ms"] = round(min(calib) / 10 * 1e3, 1)
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
