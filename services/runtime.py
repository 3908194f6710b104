"""What every live service shares: stop handling, bounded runs, JSON summaries, logging, flags."""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from services.topics import check_endpoint

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"


class ServiceError(ValueError):
    """A service cannot start (bad flag value, router port taken, capture unreadable): one line, exit 2."""


def endpoint(s: str) -> str:
    try:
        return check_endpoint(s)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def nonneg_float(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {s!r}") from None
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {s!r}")
    return v


def add_common(p: argparse.ArgumentParser, *, connect: bool = True) -> None:
    """Flags every live service has: its router, a bounded run, a summary file, log level."""
    if connect:
        p.add_argument(
            "--connect",
            type=endpoint,
            action="append",
            default=None,
            metavar="ENDPOINT",
            help=f"router to connect to, tcp/HOST:PORT (repeatable; default {DEFAULT_ROUTER})",
        )
        p.add_argument("--no-shm", action="store_true", help="turn zenoh's shared-memory transport off")
    p.add_argument(
        "--duration", type=nonneg_float, default=0.0, help="stop after SECONDS (default: run until SIGTERM)"
    )
    p.add_argument(
        "--summary",
        type=Path,
        default=None,
        help="write a JSON summary here (rewritten about once a second while running, final at exit)",
    )
    p.add_argument("--log-level", choices=["debug", "info", "warning", "error"], default="info")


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
        for sig in (signal.SIGINT, signal.SIGTERM):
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


def open_session(cfg: Any, runner: Runner, log: logging.Logger, what: str) -> Any:
    """``zenoh.open(cfg)`` that a stop request can interrupt; None if asked to stop first.

    A client waits for its router forever (``connect/timeout_ms: -1``) inside ``zenoh.open``, which
    no signal interrupts; the open runs on a daemon thread so SIGTERM or ``--duration`` still end
    the service while its router is down.
    """
    import zenoh

    box: list[Any] = []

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
    if isinstance(box[0], Exception):
        raise ServiceError(f"cannot open a zenoh session to {what}: {box[0]}")
    return box[0]
