"""What reaches a site's encoder as a control, and from whom.

A ControlMessage comes to site S's encoder on one of two keys:

- ``ti/S/skc/control``: from S's own processes (the router's access control lets only its
  loopback links put there); every command is obeyed;
- ``ti/S/skc/control/remote/P``: from site P's processes.  S's router lets only a link holding
  P's certificate (CN P) put on that key, so the last chunk names the sender and cannot be forged
  by another site.  ``request_model``, ``request_keyframe`` (a viewer that missed a frame of a
  delta chain) and ``set_residual_level`` (a viewer asking for less bandwidth) are obeyed;
  ``set_live`` (pausing S's encoder) is refused and counted.

Controls are rate-limited per sender (a token bucket: ``rate_per_s`` sustained, ``burst`` at once),
in the zenoh callback, before anything is decoded; the ones over the limit are dropped and counted.
The payload itself is decoded by the encoder's main loop as before.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import zenoh

from protocol import ControlMessage, ProtocolError, decode
from services.live import topics

LOCAL = ""  # the sender name of the site's own controls
MAX_SENDERS = 64  # token buckets kept; controls from further senders are dropped
REFUSED = frozenset({"set_live"})  # commands another site may not give


def remote_all(site: str) -> str:
    return topics.control_remote(site, "*")


@dataclass
class _Bucket:
    tokens: float
    t: float


@dataclass
class ControlCounts:
    accepted: int = 0
    dropped: int = 0  # over a sender's rate limit, or from one sender too many
    refused: int = 0  # a command another site may not give (set_live)
    by_sender: dict[str, int] = field(default_factory=dict)  # accepted, per remote sender


class ControlGate:
    """Per-sender rate limits and the remote-command rule, between zenoh and the encoder's loop."""

    def __init__(
        self,
        site: str,
        rate_per_s: float = 10.0,
        burst: float = 20.0,
        log: logging.Logger | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.site, self.rate_per_s, self.burst = site, rate_per_s, burst
        self.log = log or logging.getLogger("skelcomp.controls")
        self.clock = clock
        self._lock = threading.Lock()
        self._buckets: dict[str, _Bucket] = {}
        self._queue: collections.deque[tuple[str, bytes]] = collections.deque(maxlen=64)
        self._last_warned: dict[str, float] = {}
        self.counts = ControlCounts()
        self.wake: threading.Event | None = None

    def declare(self, session: zenoh.Session, wake: threading.Event) -> list[zenoh.Subscriber[None]]:
        """The two subscribers (own site, other sites); `wake` is set when a control is queued."""
        self.wake = wake
        return [
            session.declare_subscriber(topics.control(self.site), self.on_local),
            session.declare_subscriber(remote_all(self.site), self.on_remote),
        ]

    def on_local(self, sample: zenoh.Sample) -> None:
        self.offer(LOCAL, sample.payload.to_bytes())

    def on_remote(self, sample: zenoh.Sample) -> None:
        self.offer(str(sample.key_expr).rsplit("/", 1)[-1], sample.payload.to_bytes())

    def offer(self, sender: str, data: bytes) -> bool:
        """Queue one control from `sender` unless it is over its rate; False when dropped."""
        now = self.clock()
        with self._lock:
            b = self._buckets.get(sender)
            if b is None:
                if len(self._buckets) >= MAX_SENDERS:
                    self.counts.dropped += 1
                    return False
                b = self._buckets[sender] = _Bucket(self.burst, now)
            b.tokens = min(self.burst, b.tokens + (now - b.t) * self.rate_per_s)
            b.t = now
            if b.tokens < 1.0:
                self.counts.dropped += 1
                dropped = self.counts.dropped
                warn = self._due(f"rate:{sender}", now)
            else:
                b.tokens -= 1.0
                self._queue.append((sender, data))
                warn = False
                dropped = -1
        if dropped >= 0:
            if warn:
                self.log.warning(
                    "controls from %s over %g/s: dropping (%d dropped so far)",
                    sender or "this site",
                    self.rate_per_s,
                    dropped,
                )
            return False
        if self.wake is not None:
            self.wake.set()
        return True

    def _due(self, what: str, now: float) -> bool:
        """Once a minute per `what`: a flood is reported, not logged per packet."""
        last = self._last_warned.get(what)
        if last is not None and now - last < 60.0:
            return False
        self._last_warned[what] = now
        return True

    def drain(self) -> Iterator[bytes]:
        """The queued controls' payloads the encoder may obey, oldest first."""
        while True:
            with self._lock:
                if not self._queue:
                    return
                sender, data = self._queue.popleft()
            if sender != LOCAL and not self._allowed_remote(sender, data):
                continue
            with self._lock:
                self.counts.accepted += 1
                if sender != LOCAL:
                    self.counts.by_sender[sender] = self.counts.by_sender.get(sender, 0) + 1
            yield data

    def _allowed_remote(self, sender: str, data: bytes) -> bool:
        try:
            msg = decode(data)
        except ProtocolError:
            return True  # the encoder counts and logs it as a rejected packet
        if isinstance(msg, ControlMessage) and msg.command in REFUSED:
            with self._lock:
                self.counts.refused += 1
                warn = self._due(f"refused:{sender}", self.clock())
            if warn:
                self.log.warning(
                    "refused %s from site %s: only this site's own processes may (%d refused so far)",
                    msg.command,
                    sender,
                    self.counts.refused,
                )
            return False
        return True

    def summary(self) -> dict[str, Any]:
        with self._lock:
            c = self.counts
            return {
                "controls_accepted": c.accepted,
                "controls_dropped": c.dropped,
                "controls_refused": c.refused,
                "controls_by_site": dict(c.by_sender),
            }
