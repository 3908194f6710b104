"""`skelcomp site`: one TI site's router, replay, encoder and decoder as supervised child processes.

Each child is ``python -m services.cli <service> ...`` in its own session (so its process group is
its own: a Ctrl-C in the terminal reaches only the site, which then stops the children in order,
and ``killpg`` also reaches anything a child started, such as a Rerun viewer). On Linux each child
also gets SIGTERM from the kernel if the site itself dies without cleaning up (PR_SET_PDEATHSIG).

Restart policy:

- a child that exits by itself while the site runs is reported (exit code and the last line of its
  log) and restarted after ``restart_delay_s``, at most ``max_restarts`` times per child; the others
  keep running meanwhile (the services reconnect to a restarted router, and a restarted encoder
  starts a new epoch that the decoders follow);
- a child that exits with code 2 rejected its arguments or input (a bad capture, a bad flag):
  restarting cannot help, so the whole site stops and exits 2 with that child's error line;
- a child that used up its restarts stays down, the rest keep running, and the summary says so.

Shutdown (SIGINT, SIGTERM or ``--duration``): SIGTERM to the replay, encoder and decoder groups at
once, then the router's; whatever has not exited after ``grace_s`` gets SIGKILL. Each service
writes its JSON summary on the way out; the site collects them into one.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from services import args
from services.args import Subcommands, site_host_port, tcp_host_port
from services.errors import UserError
from services.live import router as router_cmd
from services.live import security
from services.runtime import die_with_parent, on_stop_signals
from services.tools.certs import check_site_files

SERVICES = ("router", "encoder", "decoder", "replay")  # start order; stop order is replay-first


@dataclass(frozen=True)
class SiteConfig:
    name: str
    capture: Path
    listen: str  # tls/HOST:PORT of this site's router for other sites (tcp/ when insecure)
    watch: str  # the site whose stream this site's decoder shows
    rerun: str = "none"  # save:PATH.rrd | connect:URL | serve[:PATH.rrd] | none
    connect: tuple[str, ...] = ()  # other sites' routers
    local: str | None = None  # tcp/127.0.0.1:PORT for the site's own services (see local_of)
    sec: security.Security = field(default_factory=security.Security)  # .site is this site's name
    residuals: float | None = None  # encoder residual level, percent (None: the encoder's default)
    keyframe_every: int | None = None  # the encoder's keyframe interval (None: its default, 15)
    adapt_tail_ms: float | None = None  # the encoder's opt-in tail rule (None: off; services/live/adapt.py)
    duration_s: float | None = None  # None: until SIGINT/SIGTERM
    summary: Path | None = None
    workdir: Path | None = None  # child logs and summaries (default: a new temporary directory)
    replay_frames: int | None = None  # replay only the first N frames of the capture (looped)
    skeleton: Path | None = None  # the site's initial skeleton (served in its rig); None: estimated
    web_port: int = 9090  # --rerun serve: the web viewer's port (on 127.0.0.1)
    grpc_port: int = 9876  # --rerun serve: the gRPC port the viewer reads from
    grace_s: float = 8.0
    max_restarts: int = 3
    restart_delay_s: float = 1.0
    router_timeout_s: float = 20.0


def local_endpoint(listen: str) -> str:
    """The endpoint a process on this machine dials to reach a router listening on ``listen``."""
    host, port = tcp_host_port(listen)
    if host in ("0.0.0.0", ""):
        host = "127.0.0.1"
    elif host == "::":
        return f"tcp/[::1]:{port}"
    return f"tcp/{host}:{port}" if ":" not in host else f"tcp/[{host}]:{port}"


def local_of(cfg: SiteConfig) -> str:
    """Where the site's own services dial its router: ``--local``, else beside a ``tls/HOST:PORT``
    listener ``tcp/127.0.0.1:PORT+1``, else (a tcp/ listener) the listener itself."""
    if cfg.local is not None:
        return cfg.local
    proto, _, port = site_host_port(cfg.listen)
    if proto == "tls":
        return f"tcp/127.0.0.1:{port + 1}"
    return local_endpoint(cfg.listen)


def router_listen(cfg: SiteConfig) -> list[str]:
    """The router's listen endpoints: the site link, and the local one when it is apart."""
    local = local_of(cfg)
    return [cfg.listen] if local == local_endpoint_or_none(cfg.listen) else [cfg.listen, local]


def local_endpoint_or_none(listen: str) -> str | None:
    return local_endpoint(listen) if listen.startswith("tcp/") else None


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def wait_for_port(host: str, port: int, timeout_s: float, alive: Callable[[], bool]) -> bool:
    """Poll until something accepts TCP connections on host:port; False on timeout or if not alive()."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not alive():
            return False
        try:
            with socket.create_connection((host, port), timeout=0.5):
                return True
        except OSError:
            time.sleep(0.1)
    return False


@dataclass
class Child:
    """One supervised service: its argv (without --summary), current process and run history."""

    name: str
    argv: list[str]
    workdir: Path
    rrd: Path | None = None  # the decoder's save:PATH, renamed per restart
    proc: subprocess.Popen[bytes] | None = None
    runs: list[dict[str, Any]] = field(default_factory=list)
    restarts: int = 0
    given_up: bool = False
    restart_at: float | None = None

    def summary_path(self, run: int) -> Path:
        return self.workdir / f"{self.name}.{run}.json"

    def log_path(self, run: int) -> Path:
        return self.workdir / f"{self.name}.{run}.log"

    def rrd_path(self, run: int) -> Path | None:
        if self.rrd is None or run == 0:
            return self.rrd
        return self.rrd.with_name(f"{self.rrd.stem}.restart{run}{self.rrd.suffix}")

    def start(self) -> None:
        run = len(self.runs)
        argv = list(self.argv)
        rrd = self.rrd_path(run)
        if rrd is not None:  # save:PATH or serve:PATH, PATH renamed per restart
            i = argv.index("--rerun") + 1
            argv[i] = f"{argv[i].partition(':')[0]}:{rrd}"
        argv += ["--summary", str(self.summary_path(run))]
        cmd = [sys.executable, "-m", "services.cli", *argv]
        with self.log_path(run).open("wb") as log:
            self.proc = subprocess.Popen(
                cmd,
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
                preexec_fn=die_with_parent,
            )
        self.runs.append(
            {"pid": self.proc.pid, "argv": argv, "exit_code": None, "log": str(self.log_path(run))}
        )

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def last_log_line(self) -> str:
        if not self.runs:
            return ""
        try:
            lines = Path(self.runs[-1]["log"]).read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return lines[-1] if lines else ""

    def signal(self, sig: int) -> None:
        if self.proc is None:
            return
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.proc.pid, sig)

    def reap(self) -> int | None:
        """Record the exit code of the current run once it has exited."""
        if self.proc is None:
            return None
        rc = self.proc.poll()
        if rc is not None and self.runs[-1]["exit_code"] is None:
            self.runs[-1]["exit_code"] = rc
        return rc


class Site:
    """Start, supervise and stop one site's four services."""

    def __init__(self, cfg: SiteConfig, log: Callable[[str], None] | None = None) -> None:
        self.cfg = cfg
        self.log = log or (lambda msg: print(f"site {cfg.name}: {msg}", file=sys.stderr, flush=True))
        self.stop_event = threading.Event()
        self.workdir = cfg.workdir or Path(tempfile.mkdtemp(prefix=f"skelcomp-site-{cfg.name}-"))
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.children = self._children()
        self.fatal: str | None = None
        self.started_s = 0.0
        self.stopped_s = 0.0

    def _children(self) -> dict[str, Child]:
        c = self.cfg
        local = local_of(c)
        router = ["router", "--site", c.name]
        for ep in router_listen(c):
            router += ["--listen", ep]
        for ep in c.connect:
            router += ["--connect", ep]
        router += ["--certs", str(c.sec.certs)]
        for peer in c.sec.peers:
            router += ["--peer", peer]
        if c.sec.insecure:
            router += ["--insecure"]
        encoder = ["encoder", "--site", c.name, "--connect", local]
        if c.residuals is not None:
            encoder += ["--residuals", f"{c.residuals:g}"]
        if c.keyframe_every is not None:
            encoder += ["--keyframe-every", str(c.keyframe_every)]
        if c.adapt_tail_ms is not None:
            encoder += ["--adapt-tail-ms", f"{c.adapt_tail_ms:g}"]
        decoder = ["decoder", "--watch", c.watch, "--site", c.name, "--connect", local, "--rerun", c.rerun]
        if c.rerun.partition(":")[0] == "serve":
            decoder += ["--web-port", str(c.web_port), "--grpc-port", str(c.grpc_port)]
        replay = ["replay", str(c.capture), "--site", c.name, "--connect", local, "--loop"]
        if c.replay_frames is not None:
            replay += ["--frames", str(c.replay_frames)]
        if c.skeleton is not None:
            replay += ["--skeleton", str(c.skeleton.resolve())]
        kind, _, path = c.rerun.partition(":")
        rrd = Path(path) if kind in ("save", "serve") and path else None
        argvs = {"router": router, "encoder": encoder, "decoder": decoder, "replay": replay}
        return {n: Child(n, argvs[n], self.workdir, rrd=rrd if n == "decoder" else None) for n in SERVICES}

    # -- lifecycle -------------------------------------------------------------------------------

    def run(self) -> dict[str, Any]:
        """Start everything, supervise until stopped, stop everything; returns the site summary."""
        try:
            self._start_all()
            if self.fatal is None:
                self._supervise()
        finally:
            self._stop_all()
        return self.summary()

    def request_stop(self) -> None:
        self.stop_event.set()

    def _start_all(self) -> None:
        self.log(f"starting (logs and summaries in {self.workdir})")
        router = self.children["router"]
        router.start()
        host, port = tcp_host_port(local_of(self.cfg))
        if not wait_for_port(host, port, self.cfg.router_timeout_s, router.alive):
            router.reap()
            self.fatal = (
                f"router did not come up on {self.cfg.listen}: {router.last_log_line() or 'no output'}"
            )
            return
        for name in SERVICES[1:]:
            if self.stop_event.is_set():
                return
            self.children[name].start()
        self.started_s = time.monotonic()
        pids = ", ".join(f"{n} {ch.proc.pid}" for n, ch in self.children.items() if ch.proc is not None)
        self.log(f"running: {pids}")

    def _supervise(self) -> None:
        deadline = None if self.cfg.duration_s is None else self.started_s + self.cfg.duration_s
        while not self.stop_event.wait(0.2):
            now = time.monotonic()
            if deadline is not None and now >= deadline:
                return
            for ch in self.children.values():
                if ch.given_up:
                    continue
                if ch.restart_at is not None:
                    if now >= ch.restart_at:
                        ch.restart_at = None
                        ch.restarts += 1
                        ch.start()
                        self.log(f"{ch.name} restarted (pid {ch.proc.pid if ch.proc else '?'})")
                    continue
                rc = ch.reap()
                if rc is None:
                    continue
                why = ch.last_log_line()
                self.log(f"{ch.name} (pid {ch.runs[-1]['pid']}) exited with code {rc}: {why or 'no output'}")
                if rc == 2:
                    self.fatal = f"{ch.name} rejected its input: {why or 'exit code 2'}"
                    return
                if ch.restarts >= self.cfg.max_restarts:
                    ch.given_up = True
                    self.log(f"{ch.name} stays down after {ch.restarts} restarts")
                else:
                    ch.restart_at = now + self.cfg.restart_delay_s

    def _stop_all(self) -> None:
        self.stopped_s = time.monotonic()
        workers = [self.children[n] for n in ("replay", "encoder", "decoder")]
        self._stop_group(workers)
        self._stop_group([self.children["router"]])

    def _stop_group(self, group: list[Child]) -> None:
        for ch in group:
            if ch.alive():
                ch.signal(signal.SIGTERM)
        deadline = time.monotonic() + self.cfg.grace_s
        for ch in group:
            if ch.proc is None:
                continue
            try:
                ch.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                self.log(f"{ch.name} (pid {ch.proc.pid}) ignored SIGTERM for {self.cfg.grace_s:g} s: SIGKILL")
                ch.signal(signal.SIGKILL)
                ch.proc.wait()
            ch.reap()
            # Anything the child started in its group (and left behind) goes too.
            ch.signal(signal.SIGKILL)

    # -- results ---------------------------------------------------------------------------------

    def summary(self) -> dict[str, Any]:
        services: dict[str, Any] = {}
        for name, ch in self.children.items():
            runs = []
            for i, r in enumerate(ch.runs):
                s = None
                with contextlib.suppress(OSError, ValueError):
                    s = json.loads(ch.summary_path(i).read_text())
                runs.append({**r, "summary": s})
            services[name] = {
                "restarts": ch.restarts,
                "given_up": ch.given_up,
                "runs": runs,
                "summary": runs[-1]["summary"] if runs else None,
            }
        return {
            "site": self.cfg.name,
            "watching": self.cfg.watch,
            "listen": self.cfg.listen,
            "connect": list(self.cfg.connect),
            "capture": str(self.cfg.capture),
            "ran_s": round(max(0.0, self.stopped_s - self.started_s), 3) if self.started_s else 0.0,
            "error": self.fatal,
            "workdir": str(self.workdir),
            "services": services,
        }


def _add_encoder_flags(p: argparse.ArgumentParser) -> None:
    """The flags `skelcomp site` passes on to its encoder."""
    p.add_argument("--residuals", type=args.level, default=None, help="encoder residual level, percent")
    p.add_argument(
        "--keyframe-every",
        type=args.positive_int,
        default=None,
        metavar="N",
        help="inter-frame residuals: a keyframe every N frames, delta frames between "
        "(as `skelcomp encoder --keyframe-every`; default: the encoder's, 15; 1: every frame a keyframe)",
    )
    p.add_argument(
        "--adapt-tail-ms",
        type=args.positive_float,
        default=None,
        metavar="MS",
        help="for a lossy link: the encoder also lowers its level when a second's tail latency rises "
        "MS above the usual (as `skelcomp encoder --adapt-tail-ms`; default: off)",
    )


def add_parser(sub: Subcommands) -> None:
    p = sub.add_parser(
        "site",
        help="run one TI site: its router, replay, encoder and decoder as supervised child processes",
        description=(
            "Start this site's router (linked to the other sites' routers), a looping replay of the "
            "capture, the encoder and a decoder watching another site; restart a child that dies (at "
            "most 3 times), and stop them all on Ctrl-C, SIGTERM or after --duration."
        ),
    )
    p.add_argument("--name", required=True, type=args.site_name, help="this site's name, e.g. A")
    p.add_argument("--capture", required=True, type=Path, help="capture directory to replay")
    p.add_argument(
        "--listen",
        required=True,
        type=args.site_endpoint,
        help="this site's router for other sites, tls/HOST:PORT (tcp/HOST:PORT with --insecure)",
    )
    p.add_argument(
        "--local",
        type=args.tcp_endpoint,
        default=None,
        help="where the site's own services reach its router, tcp/127.0.0.1:PORT (default: the "
        "--listen port + 1 beside a tls/ listener, else the listener itself)",
    )
    p.add_argument(
        "--connect",
        action="append",
        default=[],
        type=args.site_endpoint,
        help="another site's router, tls/HOST:PORT (repeatable)",
    )
    router_cmd.add_security(p)
    p.add_argument("--watch", required=True, type=args.site_name, help="the site whose person to show")
    p.add_argument(
        "--rerun",
        type=args.rerun_sink,
        default="none",
        help="save:PATH.rrd | connect:URL | serve[:PATH.rrd] (a web viewer on 127.0.0.1; with PATH a "
        "recording too) | none",
    )
    _add_encoder_flags(p)
    p.add_argument("--duration", type=args.positive_float, default=None, help="stop after this many seconds")
    p.add_argument("--summary", type=Path, default=None, help="write the site's JSON summary here")
    p.add_argument("--workdir", type=Path, default=None, help="children's logs and summaries (a temp dir)")
    p.add_argument("--frames", type=args.positive_int, default=None, help="replay only the first N frames")
    p.add_argument(
        "--skeleton",
        type=Path,
        default=None,
        metavar="PATH",
        help="the person's initial skeleton of frame 0 (JSON, as `skelcomp init --out` writes); "
        "default: the encoder estimates it from the first frame (about 2 s, while it keeps the frames "
        "that arrive meanwhile)",
    )
    p.add_argument(
        "--grace", type=args.positive_float, default=8.0, help="seconds before SIGKILL on stop (8)"
    )
    p.add_argument(
        "--web-port", type=args.positive_int, default=9090, help="--rerun serve: web viewer port (9090)"
    )
    p.add_argument(
        "--grpc-port", type=args.positive_int, default=9876, help="--rerun serve: gRPC port (9876)"
    )
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(func=_cmd)


def _cmd(a: argparse.Namespace) -> int:
    cfg = SiteConfig(
        name=a.name,
        capture=a.capture,
        listen=a.listen,
        connect=tuple(a.connect),
        local=a.local,
        sec=router_cmd.security_of(a, a.name, (a.watch,)),
        watch=a.watch,
        rerun=a.rerun,
        residuals=a.residuals,
        keyframe_every=a.keyframe_every,
        adapt_tail_ms=a.adapt_tail_ms,
        duration_s=a.duration,
        summary=a.summary,
        workdir=a.workdir,
        replay_frames=a.frames,
        skeleton=a.skeleton,
        grace_s=a.grace,
        web_port=a.web_port,
        grpc_port=a.grpc_port,
    )
    rc, s = run_site(cfg)
    print(json.dumps(s) if a.json else format_site(s))
    return rc


def run_site(cfg: SiteConfig) -> tuple[int, dict[str, Any]]:
    """The `skelcomp site` job: run until SIGINT/SIGTERM or the duration; (exit code, summary)."""
    if not cfg.capture.is_dir():
        raise UserError(f"capture directory not found: {cfg.capture}")
    for ep in (cfg.listen, *cfg.connect):
        site_host_port(ep)
    # What the router would refuse (exit 2), refused here before anything starts: one line.
    listen = router_listen(cfg)
    security.check_endpoints(listen, cfg.connect, cfg.sec)
    if security.uses_tls(listen, cfg.connect):
        check_site_files(cfg.sec.files(), cfg.name)
    site = Site(cfg)
    if cfg.sec.insecure:
        site.log(f"warning: {security.INSECURE_WARNING}")
    with on_stop_signals(site.request_stop):
        s = site.run()
    if cfg.summary is not None:
        cfg.summary.parent.mkdir(parents=True, exist_ok=True)
        cfg.summary.write_text(json.dumps(s, indent=2))
    site.log("stopped" + (f": {site.fatal}" if site.fatal else ""))
    return (2 if site.fatal else 0), s


def format_site(s: dict[str, Any]) -> str:
    """A few lines for a terminal: what each service did, and the decoder's view of the other site."""
    lines = [f"site {s['site']} (watching {s['watching']}), ran {s['ran_s']:.1f} s"]
    for name, svc in s["services"].items():
        runs = svc["runs"]
        codes = ",".join(str(r["exit_code"]) for r in runs) or "-"
        extra = f", restarts {svc['restarts']}" if svc["restarts"] else ""
        lines.append(f"  {name:<8} exit {codes}{extra}")
    dec = s["services"]["decoder"]["summary"] or {}
    if dec:
        lines.append("  " + format_view(dec))
    if s["error"]:
        lines.append(f"  error: {s['error']}")
    return "\n".join(lines)


def format_view(dec: dict[str, Any]) -> str:
    def f(key: str, fmt: str) -> str:
        v = dec.get(key)
        return "n/a" if v is None else format(v, fmt)

    return (
        f"decoded {dec.get('frames_decoded') or 0} frames, {f('fps', '.1f')} fps, "
        f"{f('mbit_s', '.2f')} Mbit/s, "
        f"ratio {f('ratio', '.0f')}:1, latency p50 {f('latency_ms_p50', '.0f')} ms "
        f"p95 {f('latency_ms_p95', '.0f')} ms, lost {f('frames_lost', 'd')}"
        + (
            f"; PSNR at the sender D1 {f('d1_psnr_db_median', '.1f')} dB, Y {f('y_psnr_db_median', '.1f')} dB"
            if dec.get("d1_psnr_db_median") is not None
            else ""
        )
    )
