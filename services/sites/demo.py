"""`skelcomp demo`: two linked TI sites on this machine, each watching the other's person.

Site A replays the built-in capture ``default-a`` (CMU 01_01), site B ``default-b`` (CMU 01_03).
Each site is one ``skelcomp site`` process (router, replay, encoder, decoder); B's router dials A's,
so A's stream reaches B's decoder through both routers and the other way round. Both sites run for
a bounded time, then their summaries are merged into one per-site report.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import zenoh

from protocol import ProtocolError, StatsMessage, decode
from services.args import Subcommands, level, positive_float, positive_int
from services.live import topics
from services.live.rerun_sink import viewer_url
from services.runtime import die_with_parent, on_stop_signals
from services.sites.site import format_view, free_port, wait_for_port
from services.tools import certs, kernels
from services.tools.captures import DEFAULT_CAPTURE_DIR, DEFAULT_CAPTURES, cached_capture, default_capture
from skelcomp_core import jit

VIEW_KEYS = (
    "frames_decoded",
    "fps",
    "mbit_s",
    "ratio",
    "latency_ms_p50",
    "latency_ms_p95",
    "frames_lost",
    "d1_psnr_db_median",
    "y_psnr_db_median",
)


@dataclass(frozen=True)
class DemoConfig:
    captures: tuple[Path, Path]  # site A's and site B's
    rerun_dir: Path
    duration_s: float = 30.0
    rerun: str = "save"  # save: one .rrd per site; serve: a live web viewer per site on 127.0.0.1
    residuals: float | None = None
    keyframe_every: int | None = None  # the encoders' keyframe interval (None: their default, 15)
    workdir: Path | None = None
    startup_timeout_s: float = 90.0  # routers up, models built, before the clock starts being generous
    progress: bool = True
    insecure: bool = False  # plain TCP between the sites instead of mTLS with throw-away certificates
    init: str = "truth"  # truth: each site gives its capture's frame-0 skeleton; auto: estimated


def _site_argv(
    name: str,
    other: str,
    capture: Path,
    ends: tuple[str, str],
    connect: str | None,
    rerun: str,
    cfg: DemoConfig,
    wd: Path,
) -> list[str]:
    listen, local = ends
    argv = [
        "site",
        "--name",
        name,
        "--capture",
        str(capture),
        "--listen",
        listen,
        "--local",
        local,
        "--watch",
        other,
        "--rerun",
        rerun,
        "--duration",
        f"{cfg.duration_s:g}",
        "--summary",
        str(wd / f"site-{name}.json"),
        "--workdir",
        str(wd / f"site-{name}"),
    ]
    if connect is not None:
        argv += ["--connect", connect]
    argv += ["--insecure"] if cfg.insecure else ["--certs", str(wd / "certs")]
    if cfg.init == "truth":
        argv += ["--skeleton", str(capture / "truth" / "initial_skeleton.json")]
    if cfg.residuals is not None:
        argv += ["--residuals", f"{cfg.residuals:g}"]
    if cfg.keyframe_every is not None:
        argv += ["--keyframe-every", str(cfg.keyframe_every)]
    return argv


class StatusWatch:
    """What the demo shows while it runs: which services are up (liveliness tokens) and each
    encoder's latest stats, seen through a zenoh client of site A's router (linked to B's)."""

    def __init__(self, endpoint: str, sites: tuple[str, ...] = ("A", "B")) -> None:
        self._lock = threading.Lock()
        self.alive: dict[str, set[str]] = {}
        self.stats: dict[str, dict[str, float]] = {}
        self.session = zenoh.open(topics.zenoh_config("client", connect=[endpoint]))
        # One subscription per site, not ti/*/...: a router's access control lets another site's
        # link carry subscriptions to that site's own keys only.
        self._subs: list[Any] = []
        for site in sites:
            live = self.session.liveliness()
            self._subs.append(live.declare_subscriber(topics.alive_all(site), self._on_alive, history=True))
            self._subs.append(self.session.declare_subscriber(topics.stats(site), self._on_stats))

    def _on_alive(self, sample: zenoh.Sample) -> None:
        parts = str(sample.key_expr).split("/")  # ti/<site>/alive/<service>
        if len(parts) < 4:
            return
        with self._lock:
            up = self.alive.setdefault(parts[1], set())
            if sample.kind == zenoh.SampleKind.DELETE:
                up.discard("/".join(parts[3:]))
            else:
                up.add("/".join(parts[3:]))

    def _on_stats(self, sample: zenoh.Sample) -> None:
        try:
            msg = decode(sample.payload.to_bytes())
        except ProtocolError:
            return
        if isinstance(msg, StatsMessage):
            with self._lock:
                self.stats[msg.site] = dict(msg.values)

    def line(self) -> str:
        with self._lock:
            parts = []
            for site in sorted(set(self.alive) | set(self.stats)):
                up = ",".join(sorted(self.alive.get(site, ()))) or "-"
                st = self.stats.get(site, {})
                fps = st.get("fps")
                parts.append(f"{site}: up {up}" + (f", encoding {fps:.1f} fps" if fps is not None else ""))
        return "; ".join(parts) or "waiting for services"

    def close(self) -> None:
        for sub in self._subs:
            with contextlib.suppress(Exception):
                sub.undeclare()
        with contextlib.suppress(Exception):
            self.session.close()


# --rerun serve: each site's decoder serves its own web viewer (web port, gRPC port), on 127.0.0.1.
SERVE_PORTS = {"A": (9090, 9876), "B": (9091, 9877)}


def rrd_path(cfg: DemoConfig, name: str, other: str) -> Path:
    return cfg.rerun_dir / f"site-{name}-watching-{other}.rrd"


def add_parser(sub: Subcommands) -> None:
    p = sub.add_parser(
        "demo",
        help="two linked TI sites on this machine, each watching the other (bounded time)",
        description=(
            "Run two TI sites on this machine: A replays the built-in capture default-a (CMU 01_01), "
            "B default-b (CMU 01_03); each has its own router, replay, encoder and decoder, the routers "
            "are linked and each site's decoder rebuilds the other's person into a Rerun recording. "
            "Synthesizes the captures on first use (about a minute each), then reuses them."
        ),
    )
    p.add_argument("--duration", type=positive_float, default=30.0, help="seconds of streaming (30)")
    p.add_argument("--json", action="store_true", help="print one JSON object with a sites list")
    p.add_argument("--data", type=Path, default=DEFAULT_CAPTURE_DIR, help="where default captures live")
    p.add_argument(
        "--rerun-dir", type=Path, default=Path("out/demo"), help="where the .rrd files go (out/demo)"
    )
    p.add_argument(
        "--rerun",
        choices=["save", "serve"],
        default="save",
        help="save: one .rrd per site (default); serve: live web viewers on 127.0.0.1",
    )
    p.add_argument("--residuals", type=level, default=None, help="encoder residual level, percent")
    p.add_argument(
        "--keyframe-every",
        type=positive_int,
        default=None,
        metavar="N",
        help="inter-frame residuals: a keyframe every N frames, delta frames between (default: the "
        "encoders', 15; 1: every frame a keyframe; docs/compression.md)",
    )
    p.add_argument("--workdir", type=Path, default=None, help="the sites' logs and summaries (a temp dir)")
    p.add_argument(
        "--insecure",
        action="store_true",
        help="link the sites over plain TCP (default: mTLS with a throw-away CA in the work dir)",
    )
    p.add_argument(
        "--init",
        choices=["truth", "auto"],
        default="truth",
        help="truth (default): each site gives its built-in capture's frame-0 skeleton (the synthesizer's); "
        "auto: each encoder estimates it from the first frames, as for a real recording (2-D keypoints, "
        "triangulated; a few cm off the synthesizer's: docs/init.md)",
    )
    p.set_defaults(func=_cmd)


def _cmd(a: argparse.Namespace) -> int:
    caps = []
    for name in ("default-a", "default-b"):
        if cached_capture(a.data, name) is None:
            print(
                f"demo: synthesizing {name} from {Path(DEFAULT_CAPTURES[name]).name} (once; about a minute)",
                file=sys.stderr,
                flush=True,
            )
        caps.append(default_capture(a.data, name, progress=sys.stderr.isatty()).path)
    cfg = DemoConfig(
        captures=(caps[0], caps[1]),
        rerun_dir=a.rerun_dir,
        duration_s=a.duration,
        rerun=a.rerun,
        residuals=a.residuals,
        keyframe_every=a.keyframe_every,
        workdir=a.workdir,
        insecure=a.insecure,
        init=a.init,
    )
    try:
        warm_kernels()
    except jit.KernelError as e:
        print(f"demo: {e}", file=sys.stderr)
        return 2
    r = run_demo(cfg)
    print(json.dumps(r) if a.json else format_demo(r))
    return 0 if all(s["error"] is None and s["frames_decoded"] > 0 for s in r["sites"]) else 1


class Demo:
    """Both sites, each a `skelcomp site` child process, for cfg.duration_s: ``Demo(cfg).run()``
    returns {"sites": [...], ...} (see README, "Two sites")."""

    def __init__(self, cfg: DemoConfig, out: TextIO = sys.stderr) -> None:
        self.cfg, self.out = cfg, out
        self.wd = cfg.workdir or Path(tempfile.mkdtemp(prefix="skelcomp-demo-"))
        self.wd.mkdir(parents=True, exist_ok=True)
        cfg.rerun_dir.mkdir(parents=True, exist_ok=True)
        ports: set[int] = set()
        while len(ports) < 4:
            ports.add(free_port())
        pa, la, pb, lb = sorted(ports)
        self.port_a = la
        link = "tcp" if cfg.insecure else "tls"
        # Each site's router: its link to the other site (tls/, or tcp/ when insecure) and the
        # loopback endpoint its own services dial.
        self.ends = {
            "A": (f"{link}/127.0.0.1:{pa}", f"tcp/127.0.0.1:{la}"),
            "B": (f"{link}/127.0.0.1:{pb}", f"tcp/127.0.0.1:{lb}"),
        }
        if not cfg.insecure:
            make_demo_certs(self.wd / "certs")
        # (site, the site it watches, its capture, the router it dials): B's router dials A's.
        self.plan = [("A", "B", cfg.captures[0], None), ("B", "A", cfg.captures[1], self.ends["A"][0])]
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.logs: dict[str, Path] = {}
        self.stop_requested = False  # by SIGINT/SIGTERM, or because a site stopped early
        self.watch: StatusWatch | None = None

    def say(self, msg: str) -> None:
        if self.cfg.progress:
            print(f"demo: {msg}", file=self.out, flush=True)

    def run(self) -> dict[str, Any]:
        with on_stop_signals(self._request_stop):
            t0 = time.monotonic()
            try:
                for name, other, capture, connect in self.plan:
                    self._start_site(name, other, capture, connect)
                self.say(f"running both sites for {self.cfg.duration_s:g} s (logs in {self.wd})")
                self._watch_status()
                self._supervise(t0)
            finally:
                self._stop()
        return self._report()

    def _request_stop(self) -> None:
        self.stop_requested = True

    def _start_site(self, name: str, other: str, capture: Path, connect: str | None) -> None:
        cfg = self.cfg
        rerun = f"{cfg.rerun}:{rrd_path(cfg, name, other)}"  # serve saves the recording too
        argv = _site_argv(name, other, capture, self.ends[name], connect, rerun, cfg, self.wd)
        if cfg.rerun == "serve":
            web, grpc = SERVE_PORTS[name]
            argv += ["--web-port", str(web), "--grpc-port", str(grpc)]
            self.say(f"site {name}'s view of {other}, live: {viewer_url(web, grpc)}")
        self.logs[name] = self.wd / f"site-{name}.log"
        with self.logs[name].open("wb") as log:
            self.procs[name] = subprocess.Popen(
                [sys.executable, "-m", "services.cli", *argv],
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
                preexec_fn=die_with_parent,
            )
        self.say(
            f"site {name} (capture {capture.name}, router {self.ends[name][0]}) watching {other}: "
            f"pid {self.procs[name].pid}"
        )

    def _watch_status(self) -> None:
        """Progress lines show what site A's router sees, once it is up (the run does not depend on it)."""
        a = self.procs["A"]
        if self.cfg.progress and wait_for_port("127.0.0.1", self.port_a, 20.0, lambda: a.poll() is None):
            with contextlib.suppress(Exception):
                self.watch = StatusWatch(self.ends["A"][1])

    def _supervise(self, t0: float) -> None:
        """Until both sites have exited: stop both if one stops early or on a signal; SIGTERM
        again past the time limit; a progress line every 5 s."""
        cfg = self.cfg
        limit = cfg.duration_s + cfg.startup_timeout_s
        last = 0.0
        early = stopping = False
        while any(p.poll() is None for p in self.procs.values()):
            gone = [n for n, p in self.procs.items() if p.poll() is not None]
            if gone and not early and not stopping and time.monotonic() - t0 < cfg.duration_s:
                # A site that ends before its time failed (it says why in its summary): stop the other.
                early = True
                rc = self.procs[gone[0]].returncode
                self.say(f"site {gone[0]} stopped early (exit code {rc}): stopping the other")
                self.stop_requested = True
            if self.stop_requested:
                if not early:
                    self.say("interrupted: stopping both sites")
                stopping = True
                self._terminate_all()
                self.stop_requested = False
                limit = time.monotonic() - t0 + 30.0
            elapsed = time.monotonic() - t0
            if elapsed > limit:
                self.say("sites did not stop in time: stopping them")
                self._terminate_all()
                limit = elapsed + 30.0
            if elapsed - last >= 5.0:
                last = elapsed
                self.say(f"{elapsed:3.0f} s  " + (self.watch.line() if self.watch is not None else "running"))
            time.sleep(0.2)

    def _terminate_all(self) -> None:
        for p in self.procs.values():
            with contextlib.suppress(ProcessLookupError):
                p.send_signal(signal.SIGTERM)

    def _stop(self) -> None:
        if self.watch is not None:
            self.watch.close()
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()

    def _report(self) -> dict[str, Any]:
        sites = [
            _site_entry(
                name, other, self.wd / f"site-{name}.json", self.procs[name].returncode, self.logs[name]
            )
            for name, other, _, _ in self.plan
        ]
        return {"duration_s": self.cfg.duration_s, "workdir": str(self.wd), "sites": sites}


def warm_kernels(out: TextIO = sys.stderr) -> None:
    """Load the compiled kernels here first, compiling them if this version has none cached yet
    (after an update of the kernels: about half a minute). Otherwise four services of the sites
    would compile them at once and spend the demo's time on it."""

    def say(cache: Path) -> None:
        print(f"demo: compiling the kernels once for this version (about half a minute; {cache})",
              file=out, flush=True)  # fmt: skip

    kernels.compile_kernels(on_compile=say)


def make_demo_certs(d: Path) -> None:
    """A throw-away CA and certificates for sites A and B (SAN 127.0.0.1), in `d` (the work dir)."""
    certs.create_federation(d, [(name, ["127.0.0.1", "localhost"]) for name in ("A", "B")], force=True)


def run_demo(cfg: DemoConfig, out: TextIO = sys.stderr) -> dict[str, Any]:
    """Run both sites for cfg.duration_s; returns {"sites": [...], ...} (see README, "Two sites")."""
    return Demo(cfg, out).run()


def _site_entry(name: str, other: str, summary: Path, rc: int | None, log: Path) -> dict[str, Any]:
    entry: dict[str, Any] = {"site": name, "watching": other}
    try:
        s = json.loads(summary.read_text())
    except (OSError, ValueError):
        s = None
    dec = (s or {}).get("services", {}).get("decoder", {}).get("summary") or {}
    enc = (s or {}).get("services", {}).get("encoder", {}).get("summary") or {}
    rep = (s or {}).get("services", {}).get("replay", {}).get("summary") or {}
    for k in VIEW_KEYS:
        entry[k] = dec.get(k)
    if entry["frames_decoded"] is None:
        entry["frames_decoded"] = 0
    entry["rrd"] = dec.get("rrd")
    entry["rrd_parts"] = dec.get("rrd_parts") or ([entry["rrd"]] if entry["rrd"] else [])
    entry["encoder"] = {k: enc.get(k) for k in ("frames_encoded", "fps", "steps_dropped", "steps_incomplete")}
    entry["replay"] = {k: rep.get(k) for k in ("frames_published", "achieved_fps")}
    error = (s or {}).get("error")
    if s is None:
        tail = log.read_text(errors="replace").strip().splitlines()[-1:] if log.exists() else []
        error = f"site exited with code {rc} without a summary" + (f": {tail[0]}" if tail else "")
    if error is None and not entry["frames_decoded"]:
        error = f"decoded no frame of {other}'s stream (logs: {log})"
    entry["error"] = error
    return entry


def format_demo(r: dict[str, Any]) -> str:
    lines = []
    for s in r["sites"]:
        lines.append(f"site {s['site']} watching {s['watching']}: " + format_view(s))
        enc, rep = s["encoder"], s["replay"]
        if enc.get("frames_encoded") is not None:
            lines.append(
                f"  its own encoder: {enc['frames_encoded']} frames encoded, {_num(enc.get('fps'))} fps, "
                f"{enc.get('steps_dropped')} time steps dropped; replay {_num(rep.get('achieved_fps'))} fps"
            )
        if s.get("error"):
            lines.append(f"  error: {s['error']}")
    rrds = [s.get("rrd_parts") or [s["rrd"]] for s in r["sites"] if s.get("rrd")]
    if rrds:
        lines.append("open the recordings with:")
        lines += [f"  {rerun_command()} {' '.join(p)}" for p in rrds]
    if rrds:
        lines.append("or watch live: skelcomp demo --rerun serve (a web viewer per site on 127.0.0.1)")
    return "\n".join(lines)


def rerun_command() -> str:
    """How to start this environment's Rerun viewer: `rerun` if that is on PATH, else its path
    beside this Python (e.g. .venv/bin/rerun after `make demo`, which does not activate the venv)."""
    mine = Path(sys.executable).parent / "rerun"
    on_path = shutil.which("rerun")
    if not mine.exists() or (on_path is not None and Path(on_path).resolve() == mine.resolve()):
        return "rerun"
    with contextlib.suppress(ValueError):
        return str(mine.relative_to(Path.cwd()))
    return str(mine)


def _num(v: Any) -> str:
    return "n/a" if v is None else f"{v:.1f}"
