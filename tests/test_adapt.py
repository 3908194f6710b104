"""The bandwidth adaptation's controller (pure: reports in, a level out) and its two ends' messages."""

from __future__ import annotations

import itertools
import math

import pytest

from protocol import StatsMessage, decode_as, encode
from services.live.adapt import (
    AdaptConfig,
    EncoderAdaptation,
    FeedbackReporter,
    LevelController,
    Report,
    feedback_all,
    feedback_key,
)


def rep(t: float, latency_ms: float, lost: int = 0, frames: int = 15) -> Report:
    return Report(t, latency_ms, frames, lost)


def run(ctl: LevelController, t0: float, t1: float, latency_ms: float, lost: int = 0) -> list[float]:
    """One report a second from t0 to t1 (exclusive); the level after each."""
    return [ctl.update(float(t), [rep(float(t), latency_ms, lost)]) for t in range(int(t0), int(t1))]


def test_congestion_lowers_by_bounded_steps_held_apart() -> None:
    ctl = LevelController(100.0)
    run(ctl, 0, 1, 80.0)  # the base: 80 ms
    levels = run(ctl, 1, 14, 500.0)
    # Confirmed by the 2nd report, then 100 -> 60 -> 36 -> 21.6 -> 11.6 -> 1.6 -> 0, every hold_s (2 s).
    assert levels[:6] == pytest.approx([100.0, 60.0, 60.0, 36.0, 36.0, 21.6])
    assert all(b <= a for a, b in itertools.pairwise(levels))
    assert levels[-1] == 0.0 and ctl.decreases == 6
    changes = [(a, b) for a, b in itertools.pairwise([100.0, *levels]) if a != b]
    assert all(a - b >= min(10.0, a) - 1e-9 for a, b in changes)  # at least min_step, down to the floor


def test_loss_alone_is_congestion() -> None:
    ctl = LevelController(80.0)
    assert run(ctl, 0, 2, 50.0, lost=2) == pytest.approx([80.0, 48.0])


def test_queueing_above_the_base_is_congestion_and_one_slow_second_is_not() -> None:
    ctl = LevelController(100.0)
    run(ctl, 0, 5, 60.0)
    assert run(ctl, 5, 6, 230.0) == [100.0]  # one slow second: noise
    assert run(ctl, 6, 8, 60.0) == [100.0, 100.0]
    assert run(ctl, 8, 10, 230.0) == [100.0, 60.0]  # 170 ms above the base, twice: queueing
    # A machine whose own latency is high (base 200 ms) is not congested at 300 ms.
    slow = LevelController(100.0)
    run(slow, 0, 5, 200.0)
    assert run(slow, 5, 20, 300.0)[-1] == 100.0


def tail(t: float, p50: float, tail_ms: float) -> list[Report]:
    return [Report(t, p50, 15, 0, tail_ms)]


def test_a_long_tail_is_congestion_when_asked_for_and_a_short_one_clears() -> None:
    """Frames stuck behind a lost segment: the p50 stays, the tail (second-latest frame) rises."""
    ctl = LevelController(100.0, AdaptConfig(tail_rise_ms=180.0))
    assert [ctl.update(float(t), tail(float(t), 90.0, 130.0)) for t in range(5)] == [100.0] * 5
    # 200 ms above the p50's base of 90 ms: down at once (one report), then held hold_s apart.
    assert [ctl.update(float(t), tail(float(t), 90.0, 290.0)) for t in (5, 6, 7)] == [60.0, 60.0, 36.0]
    # 150 ms above (between clear_tail_rise_ms and tail_rise_ms): holds; 100 ms: clears, then up.
    assert [ctl.update(float(t), tail(float(t), 90.0, 240.0)) for t in range(8, 20)] == [36.0] * 12
    ups = [ctl.update(float(t), tail(float(t), 90.0, 190.0)) for t in range(20, 26)]
    assert ups == pytest.approx([36.0] * 5 + [46.0])
    # By default the tail does not count; nor from a decoder that sends none (an older one).
    default = LevelController(100.0)
    assert [default.update(float(t), tail(float(t), 90.0, 290.0)) for t in range(10)] == [100.0] * 10
    old = LevelController(100.0, AdaptConfig(tail_rise_ms=180.0))
    assert [old.update(float(t), [Report(float(t), 90.0, 15, 0)]) for t in range(10)] == [100.0] * 10


def test_repeated_calls_without_a_new_report_count_once() -> None:
    ctl = LevelController(100.0)
    r = [rep(0.0, 500.0)]
    assert [ctl.update(t, r) for t in (0.0, 0.5, 1.0, 1.5, 2.0)] == [100.0] * 5


def test_recovers_to_the_ceiling_after_clear_seconds_and_no_higher() -> None:
    ctl = LevelController(100.0)
    run(ctl, 0, 1, 80.0)
    run(ctl, 1, 5, 500.0)  # 100 -> 60 (t=2) -> 36 (t=4)
    assert ctl.level == pytest.approx(36.0)
    levels = run(ctl, 5, 60, 80.0)
    # Clear from t=5: the first increase at t=10 (clear_s after the clear began, and after the change).
    assert levels[:5] == pytest.approx([36.0] * 5) and levels[5] == pytest.approx(46.0)
    assert max(levels) == 100.0 and levels[-1] == 100.0
    ups = [b - a for a, b in itertools.pairwise(levels) if b != a]
    assert ups[:-1] == pytest.approx([10.0] * (len(ups) - 1)) and 0 < ups[-1] <= 10.0  # the last one to 100


def test_hysteresis_band_holds() -> None:
    ctl = LevelController(100.0)
    run(ctl, 0, 1, 80.0)
    run(ctl, 1, 3, 500.0)
    assert ctl.level == 60.0
    # 100 ms above a base of 80 ms: between clear_rise_ms and rise_ms, neither way.
    assert run(ctl, 3, 30, 180.0) == [60.0] * 27


def test_no_evidence_holds() -> None:
    ctl = LevelController(100.0)
    run(ctl, 0, 2, 500.0)
    # A stall: no reports at all, then only the old one (stale), then a second without frames.
    assert ctl.update(1.0, []) == 60.0
    assert ctl.update(10.0, [rep(0.0, 500.0)]) == 60.0
    assert ctl.update(11.0, [rep(11.0, math.nan, frames=0)]) == 60.0


def test_worst_receiver_counts() -> None:
    ctl = LevelController(100.0)
    assert run(ctl, 0, 1, 50.0) == [100.0]
    assert [ctl.update(t, [rep(t, 50.0), rep(t, 300.0)]) for t in (1.0, 2.0)] == [100.0, 60.0]


def test_ceiling_and_floor() -> None:
    ctl = LevelController(100.0, AdaptConfig(floor=20.0))
    assert run(ctl, 0, 20, 500.0)[-1] == 20.0
    ctl.set_ceiling(10.0)  # the user asks for less than the floor: the user wins
    assert ctl.level == 10.0
    assert run(ctl, 20, 40, 500.0)[-1] == 10.0
    assert run(ctl, 40, 80, 50.0)[-1] == 10.0
    ctl.set_ceiling(30.0)
    assert run(ctl, 80, 120, 50.0)[-1] == 30.0


def test_config_validates() -> None:
    with pytest.raises(ValueError):
        AdaptConfig(low_ms=300.0, high_ms=250.0)
    with pytest.raises(ValueError):
        AdaptConfig(down_factor=1.0)
    with pytest.raises(ValueError):
        AdaptConfig(tail_rise_ms=100.0, clear_tail_rise_ms=120.0)
    # Any tail threshold works on its own: clear at 2/3 of it.
    assert AdaptConfig(tail_rise_ms=90.0).clear_tail_ms == pytest.approx(60.0)
    assert AdaptConfig(tail_rise_ms=180.0).clear_tail_ms == pytest.approx(120.0)


def test_reporter_reports_each_second_on_the_frames_of_that_second() -> None:
    r = FeedbackReporter("B")
    lat = [100.0] * 10
    first = r.maybe(0.0, frames=10, lost=0, latencies=lat)
    assert first is not None
    m = decode_as(first, StatsMessage)
    assert m.site == "B"
    assert m.values == {"frames": 10.0, "frames_lost": 0.0, "latency_ms_p50": 100.0, "latency_ms_tail": 100.0}
    assert r.maybe(0.5, 12, 0, lat) is None  # not due yet
    lat += [300.0, 310.0, 320.0]
    m = decode_as(r.maybe(1.0, 13, 4, lat) or b"", StatsMessage)
    # The tail is the second-latest frame of the second.
    want = {"frames": 3.0, "frames_lost": 4.0, "latency_ms_p50": 310.0, "latency_ms_tail": 310.0}
    assert m.values == want and m.seq == 1
    m = decode_as(r.maybe(2.0, 13, 4, lat) or b"", StatsMessage)
    assert m.values == {"frames": 0.0, "frames_lost": 0.0}  # a second without frames: no latency


def test_encoder_side_decodes_reports_and_counts_bad_ones() -> None:
    a = EncoderAdaptation(100.0)
    key = feedback_key("B", "A")
    assert key == "ti/A/skc/feedback/B" and feedback_all("A") == "ti/A/skc/feedback/*"
    for t in (0.0, 1.0):
        a.on_feedback(
            key, encode(StatsMessage("B", 0, {"frames": 15, "frames_lost": 0, "latency_ms_p50": 500}))
        )
        a.level(t, 100.0)
    a.on_feedback(key, b"garbage")
    assert a.level(1.5, 100.0) == 60.0
    assert a.summary()["rejected"] == 1 and a.summary()["reports"] == 2
    assert a.level(0.5, 50.0) == 50.0  # a lower user level applies at once
    off = EncoderAdaptation(100.0, enabled=False)
    off.on_feedback(
        key, encode(StatsMessage("B", 0, {"frames": 15, "frames_lost": 0, "latency_ms_p50": 400}))
    )
    assert off.level(0.0, 100.0) == 100.0
