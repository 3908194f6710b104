"""Bandwidth adaptation: the sender lowers its residual level when the link cannot carry the stream.

The signal is the receivers' own measure. About once a second each watching decoder publishes a
:class:`protocol.StatsMessage` on ``ti/<watched>/skc/feedback/<watcher>`` (the watcher's own
namespace: a site puts only on its own keys) with its latency p50 over the frames of that second
(capture to rebuilt, ms), the frames it rebuilt and the frames it found lost (sequence gaps). The
encoder of the watched site subscribes to ``ti/<site>/skc/feedback/*`` and feeds the worst fresh
report into a :class:`LevelController`. The encoder's own side shows nothing: its ``put()`` goes to
its site's router on loopback and returns in ~0.1 ms while the queue builds at that router's link to
the other site (measured through a 10 Mbit/s cap: publish 0.08 ms median, latency p50 274 ms).

The controller (pure: reports in, a level out) is AIMD with hysteresis:

- **congested** (the worst receiver's latency p50 more than ``rise_ms`` above its *base*, the least
  p50 of the last ``base_window_s``: queueing delay, whatever the machine's own processing latency;
  or above ``high_ms``; or frames lost) in ``confirm`` consecutive reports; or, opt-in
  (``tail_rise_ms``, the encoder's ``--adapt-tail-ms``), in one report whose tail, the
  second-latest frame of the second, is more than ``tail_rise_ms`` above the base: frames stuck
  behind a lost and resent TCP segment, which smaller frames meet less often: the level is multiplied
  by ``down_factor`` (and lowered by at least ``min_step``), at most once per ``hold_s``, so the queue
  behind a change can drain and the next report sees the new level;
- **clear** (at most ``clear_rise_ms`` above the base, at most ``low_ms``, nothing lost; with the
  tail rule, the tail at most ``clear_tail_rise_ms`` above the base) for ``clear_s``: up by
  ``up_step``, again at most once per ``clear_s``; in between the level holds;
- **no evidence** (no report for ``stale_s``, or a report of a second without frames: a stalled or cut
  link, which a lower level cannot help) holds the level;
- the level stays within ``[floor, ceiling]``; the ceiling is the user's ``--residuals`` (and a
  ``set_residual_level`` control), never exceeded.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Sequence
from dataclasses import dataclass

from protocol import ProtocolError, StatsMessage, decode_as, encode
from services.live import topics


def feedback_key(watcher: str, watched: str) -> str:
    """Where a decoder at `watcher` reports on the stream of `watched`: under the watched site's
    keys, named by the watcher, as its remote controls are (only `watcher`'s certificate may put
    there: see security.py)."""
    return f"{topics.ROOT}/{watched}/skc/feedback/{watcher}"


def feedback_all(watched: str) -> str:
    """Every watcher's reports on the stream of `watched`."""
    return f"{topics.ROOT}/{watched}/skc/feedback/*"


@dataclass(frozen=True)
class Report:
    """One receiver's second: latency p50 and tail (ms; NaN without frames), frames rebuilt,
    frames lost. The tail is the second-latest frame of the second (NaN from a decoder that does
    not report it)."""

    t_s: float  # the encoder's monotonic clock when the report arrived
    latency_ms_p50: float
    frames: int
    frames_lost: int
    latency_ms_tail: float = math.nan


@dataclass(frozen=True)
class AdaptConfig:
    rise_ms: float = 150.0  # latency p50 this far above its base (the least of base_window_s): queueing
    # Opt-in (None: off): the tail (second-latest frame of a second) this far above the p50's base is
    # congestion too, in a single report: frames stuck behind a lost and resent TCP segment, which
    # smaller frames meet less often. Losses are random, so two seconds running rarely both show it.
    # Measured on 40 ms + 1% held (docs/benchmarks.md, "Wide-area link"): 180 ms lowers the p95 from
    # 275 to 213 ms at 36-46% detail, 120 ms meets the target (144-147 ms) at 10% detail; both also
    # fire on a busy machine's slow seconds (a clean link ran at 80% with 120), so it is not the default.
    tail_rise_ms: float | None = None
    clear_tail_rise_ms: float | None = None  # clear: the tail at most this far up (None: 2/3 of tail_rise_ms)
    high_ms: float = 400.0  # latency p50 above this: congested whatever the base
    clear_rise_ms: float = 60.0  # at most this far above the base, at most low_ms, nothing lost: clear
    low_ms: float = 250.0
    confirm: int = 2  # consecutive congested reports before a decrease (one slow second is noise)
    base_window_s: float = 30.0
    down_factor: float = 0.6
    min_step: float = 10.0  # percent points, the least a decrease takes off
    up_step: float = 10.0  # percent points per increase
    hold_s: float = 2.0  # at least this between two decreases
    clear_s: float = 5.0  # clear this long before an increase, and between increases
    stale_s: float = 3.0  # a report older than this is no evidence
    floor: float = 0.0

    def __post_init__(self) -> None:
        if not 0 < self.low_ms < self.high_ms:
            raise ValueError(f"need 0 < low_ms < high_ms, got {self.low_ms}, {self.high_ms}")
        if not 0 < self.clear_rise_ms < self.rise_ms:
            raise ValueError(f"need 0 < clear_rise_ms < rise_ms, got {self.clear_rise_ms}, {self.rise_ms}")
        if self.tail_rise_ms is not None and not 0 < self.clear_tail_ms < self.tail_rise_ms:
            raise ValueError(
                f"need 0 < clear_tail_rise_ms < tail_rise_ms, got {self.clear_tail_ms}, {self.tail_rise_ms}"
            )
        if self.confirm < 1 or self.base_window_s <= 0:
            raise ValueError("confirm must be >= 1 and base_window_s > 0")
        if not 0 < self.down_factor < 1:
            raise ValueError(f"down_factor must be within (0, 1), got {self.down_factor}")
        if min(self.min_step, self.up_step, self.hold_s, self.clear_s, self.stale_s) <= 0:
            raise ValueError("steps and times must be > 0")
        if not 0 <= self.floor <= 100:
            raise ValueError(f"floor must be within 0..100, got {self.floor}")

    @property
    def clear_tail_ms(self) -> float:
        """The tail's clear bound: clear_tail_rise_ms, else 2/3 of tail_rise_ms (inf without the rule)."""
        if self.clear_tail_rise_ms is not None:
            return self.clear_tail_rise_ms
        return math.inf if self.tail_rise_ms is None else self.tail_rise_ms * 2.0 / 3.0


class LevelController:
    """Reports in, a residual level out (see the module docstring). Time is the caller's, in seconds."""

    def __init__(self, ceiling: float, cfg: AdaptConfig | None = None) -> None:
        self.cfg = cfg or AdaptConfig()
        self.ceiling = ceiling
        self.level = ceiling
        self.t_change = -math.inf
        self.clear_since: float | None = None
        self.t_seen = -math.inf  # arrival of the newest report evaluated
        self.bad = 0  # consecutive congested reports
        self.history: collections.deque[tuple[float, float]] = collections.deque()  # (t, worst p50)
        self.decreases = 0
        self.increases = 0

    def set_ceiling(self, ceiling: float) -> None:
        """The user's level: the controller never goes above it (a lower one applies at once)."""
        self.ceiling = ceiling
        self.level = min(self.level, ceiling)

    def update(self, now_s: float, reports: Sequence[Report]) -> float:
        """The level after the freshest report of each receiver (the worst of them counts)."""
        c = self.cfg
        fresh = [r for r in reports if now_s - r.t_s <= c.stale_s and r.frames > 0]
        floor = min(c.floor, self.ceiling)
        if not fresh:  # nothing to go by: a stalled link, no watcher, or all reports old
            self.clear_since = None
            return self.level
        newest = max(r.t_s for r in fresh)
        if newest <= self.t_seen:  # nothing new since the last call
            return self.level
        self.t_seen = newest
        worst = max(r.latency_ms_p50 for r in fresh)
        tails = [r.latency_ms_tail for r in fresh if math.isfinite(r.latency_ms_tail)]
        use_tail = c.tail_rise_ms is not None and bool(tails)
        lost = sum(r.frames_lost for r in fresh)
        self.history.append((now_s, worst))
        while self.history[0][0] < now_s - c.base_window_s:
            self.history.popleft()
        base = min(v for _, v in self.history)
        rise = worst - base
        tail_rise = max(tails) - base if use_tail else 0.0
        long_tail = c.tail_rise_ms is not None and tail_rise > c.tail_rise_ms
        if worst > c.high_ms or rise > c.rise_ms or long_tail or lost > 0:
            self.clear_since = None
            self.bad += 1
            confirmed = self.bad >= c.confirm or long_tail
            if confirmed and now_s - self.t_change >= c.hold_s and self.level > floor:
                self.level = max(floor, min(self.level - c.min_step, self.level * c.down_factor))
                self.t_change = now_s
                self.decreases += 1
            return self.level
        self.bad = 0
        if worst <= c.low_ms and rise <= c.clear_rise_ms and tail_rise <= c.clear_tail_ms:
            if self.clear_since is None:
                self.clear_since = now_s
            ready = now_s - self.clear_since >= c.clear_s and now_s - self.t_change >= c.clear_s
            if ready and self.level < self.ceiling:
                self.level = min(self.ceiling, self.level + c.up_step)
                self.t_change = now_s
                self.increases += 1
        else:
            self.clear_since = None  # the hysteresis band: hold
        return self.level


# --------------------------------------------------------------------------------------------------
# The two ends: the decoder's reporter, the encoder's side
# --------------------------------------------------------------------------------------------------


class FeedbackReporter:
    """The decoder's side: one StatsMessage a ``period_s`` about the frames since the last one."""

    def __init__(self, watcher: str, period_s: float = 1.0) -> None:
        self.watcher = watcher
        self.period_s = period_s
        self.next_s = 0.0
        self.seq = 0
        self.frames0 = 0
        self.lost0 = 0

    def maybe(self, now_s: float, frames: int, lost: int, latencies: Sequence[float]) -> bytes | None:
        """A report's bytes when one is due. `frames` and `lost` are running counts, `latencies`
        the running per-frame latencies (ms) whose last ``frames - previous frames`` are this window's."""
        if now_s < self.next_s:
            return None
        self.next_s = now_s + self.period_s
        n = max(0, min(frames - self.frames0, len(latencies)))
        window = sorted(latencies[len(latencies) - k] for k in range(1, n + 1))
        vals = {"frames": float(n), "frames_lost": float(max(0, lost - self.lost0))}
        if window:
            vals["latency_ms_p50"] = window[len(window) // 2]
            vals["latency_ms_tail"] = window[max(0, len(window) - 2)]
        self.frames0, self.lost0 = frames, lost
        msg = StatsMessage(self.watcher, self.seq, vals)
        self.seq += 1
        return encode(msg)


class EncoderAdaptation:
    """The encoder's side: the zenoh callback enqueues reports; each tick turns them into a level."""

    def __init__(self, ceiling: float, enabled: bool = True, cfg: AdaptConfig | None = None) -> None:
        self.enabled = enabled
        self.ctl = LevelController(ceiling, cfg)
        self.inbox: collections.deque[tuple[str, bytes]] = collections.deque(maxlen=64)
        self.latest: dict[str, Report] = {}
        self.rejected = 0
        self.reports = 0

    def on_feedback(self, key: str, data: bytes) -> None:
        self.inbox.append((key, data))

    def level(self, now_s: float, ceiling: float) -> float:
        """The level to encode at: the ceiling (the user's level), lowered while the link is congested."""
        if self.ctl.ceiling != ceiling:
            self.ctl.set_ceiling(ceiling)
        while self.inbox:
            key, data = self.inbox.popleft()
            try:
                v = decode_as(data, StatsMessage).values
            except ProtocolError:
                self.rejected += 1
                continue
            self.reports += 1
            lat = v.get("latency_ms_p50", math.nan)
            tail = v.get("latency_ms_tail", math.nan)
            frames, lost = int(v.get("frames", 0)), int(v.get("frames_lost", 0))
            self.latest[key] = Report(now_s, lat, frames, lost, tail)
        if not self.enabled:
            return ceiling
        return self.ctl.update(now_s, list(self.latest.values()))

    def summary(self) -> dict[str, float | int | bool]:
        return {
            "enabled": self.enabled,
            "level": self.ctl.level if self.enabled else self.ctl.ceiling,
            "decreases": self.ctl.decreases,
            "increases": self.ctl.increases,
            "reports": self.reports,
            "rejected": self.rejected,
            "watchers": len(self.latest),
        }
