"""What every service shares: stop handling (signals, bounded runs), JSON summaries, logging, the
zenoh session a stop request can interrupt, and child processes that die with their parent."""

from __future__ import annotations

import contextlib
import ctypes
import json
import logging
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from services.errors import ServiceError
from services.live import topics
from skelcomp_core import jit

_PR_SET_PDEATHSIG = 1
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def setup_logging(name: str, level: str) -> logging.Logger:
    logging.basicConfig(
        level=getattr(logging, level.upper()),
        stream=sys.stderr,
        format=f"%(asctime)s {name}[{os.getpid()}] %(levelname)s %(message)s",
        datefmt="%H:%M:%S",
    )
    return logging.getLogger(f"skelcomp.{name}")


class Runner:
    """Stop flag set by SIGINT/SIGTERM or by the deadline of ``--duration`` (0 = none)."""

    def __init__(self, duration_s: float = 0.0) -> None:
        self.stop = threading.Event()
        self.started = time.monotonic()
        self.deadline = self.started + duration_s if duration_s > 0 else math.inf
        self.signal: str | None = None
        for sig in STOP_SIGNALS:
            signal.signal(sig, self._on_signal)

    def _on_signal(self, signum: int, _frame: object) -> None:
        self.signal = signal.Signals(signum).name
        self.stop.set()

    def should_stop(self) -> bool:
        if time.monotonic() >= self.deadline:
            self.stop.set()
        return self.stop.is_set()

    def wait(self, timeout_s: float) -> bool:
        """Sleep up to ``timeout_s`` (never past the deadline); True once it is time to stop."""
        left = self.deadline - time.monotonic()
        if self.stop.wait(max(0.0, min(timeout_s, left))):
            return True
        return self.should_stop()

    def elapsed(self) -> float:
        return time.monotonic() - self.started


class Service:
    """What a live service object starts from: its log, its stop flag (SIGINT, SIGTERM or the
    `duration_s` deadline), its summary file, the kernels it loaded before it went live, and (once
    its router answers) its zenoh session and liveliness token."""

    session: zenoh.Session
    token: zenoh.LivelinessToken

    def __init__(self, duration_s: float, summary: Path | None, log: logging.Logger) -> None:
        self.log = log
        self.runner = Runner(duration_s)
        self.summary = SummaryFile(summary)
        self.kernels0: dict[str, int] = {}

    def warm_up(self) -> float:
        """Load (or compile) every kernel, before the service shows up anywhere; seconds taken."""
        t0 = time.perf_counter()
        jit.warm_up()
        self.kernels0 = jit.specializations()  # anything compiled after this was compiled live
        return time.perf_counter() - t0

    def open_client(
        self, connect: Sequence[str], shm: bool, shm_pool_bytes: int | None = None
    ) -> zenoh.Session | None:
        """A client session to its router (`open_session`: None if asked to stop first)."""
        cfg = topics.zenoh_config("client", connect=connect, shm=shm, shm_pool_bytes=shm_pool_bytes)
        return open_session(cfg, self.runner, self.log, ", ".join(connect))

    def kernels_compiled_live(self) -> list[str]:
        """The kernels compiled since `warm_up` (none, unless the warm-up missed a specialization)."""
        return jit.new_specializations(self.kernels0)


class SummaryFile:
    """Atomically (re)written JSON summary; ``None`` path = nothing written."""

    def __init__(self, path: Path | None, period_s: float = 1.0) -> None:
        self.path = path
        self.period_s = period_s
        self._last = -math.inf

    def maybe_write(self, summary: Callable[[], dict[str, Any]]) -> None:
        """Write `summary()` if a period has passed since the last write (only then is it built)."""
        now = time.monotonic()
        if now - self._last >= self.period_s:
            self.write(summary())

    def write(self, summary: dict[str, Any]) -> None:
        self._last = time.monotonic()
        if self.path is None:
            return
        tmp = self.path.with_name(self.path.name + ".tmp")
        try:
            tmp.write_text(json.dumps(summary, indent=1))
            tmp.replace(self.path)
        except OSError as e:
            logging.getLogger("skelcomp").warning("cannot write summary %s: %s", self.path, e)


def median(values: Sequence[float]) -> float | None:
    return float(np.median(values)) if len(values) else None


def percentile(values: Sequence[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if len(values) else None


def rounded(v: float | None, nd: int = 2) -> float | None:
    return None if v is None else round(v, nd)


def open_session(cfg: zenoh.Config, runner: Runner, log: logging.Logger, what: str) -> zenoh.Session | None:
    """``zenoh.open(cfg)`` that a stop request can interrupt; None if asked to stop first.

    A client waits for its router forever (``connect/timeout_ms: -1``) inside ``zenoh.open``, which
    no signal interrupts; the open runs on a daemon thread so SIGTERM or ``--duration`` still end
    the service while its router is down.
    """
    box: list[zenoh.Session | zenoh.ZError] = []

    def target() -> None:
        try:
            box.append(zenoh.open(cfg))
        except zenoh.ZError as e:
            box.append(e)

    t = threading.Thread(target=target, name="zenoh-open", daemon=True)
    t.start()
    said = False
    while t.is_alive():
        if runner.wait(0.1):
            return None
        if not said and runner.elapsed() > 2.0:
            log.info("waiting for the router at %s", what)
            said = True
    if isinstance(box[0], zenoh.ZError):
        raise ServiceError(f"cannot open a zenoh session to {what}: {box[0]}")
    return box[0]


@contextlib.contextmanager
def on_stop_signals(handler: Callable[[], None]) -> Iterator[None]:
    """Call `handler()` on SIGINT or SIGTERM while inside; the previous handlers come back after."""
    previous = {s: signal.signal(s, lambda *_: handler()) for s in STOP_SIGNALS}
    try:
        yield
    finally:
        for sig, h in previous.items():
            signal.signal(sig, h)


def die_with_parent() -> None:
    """A child process's `preexec_fn` (between fork and exec): the kernel sends it SIGTERM when its
    parent dies, even by SIGKILL (Linux's PR_SET_PDEATHSIG; elsewhere nothing)."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
