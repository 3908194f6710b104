"""Fuzzing the wire decoder and the decoder's rebuild with mutated real packets (issue 15, sec. 5).

The slow test gives hypothesis a 30-second budget over tests/fuzzing.py's mutations of real packets
of the small synthetic capture (and the golden files); benchmarks/fuzz.py runs a million on the
default capture. The quick tests pin what fuzzing found: tests/golden/fuzz/*.bin.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, seed, settings
from hypothesis import strategies as st

from protocol import FramePacket, decode, encode
from tests.fuzzing import Corpus, Harness, build_corpus, mutate, rss_mb
from tests.test_live import live_capture  # noqa: F401  (a fixture)

BUDGET_S = 30.0
GOLDEN_FUZZ = Path(__file__).parent / "golden" / "fuzz"


@pytest.fixture(scope="module")
def corpus(live_capture: Path) -> Corpus:  # noqa: F811
    from skelcomp_core import jit

    jit.warm_up()
    return build_corpus(live_capture, frames=2)


@pytest.mark.slow
def test_mutated_real_packets_raise_only_protocol_errors_or_counted_rejections(corpus: Corpus) -> None:
    h = Harness(corpus)
    for _, data in corpus.seeds:
        h.run(data)
    outcomes: dict[str, int] = {}
    slowest = [0.0, ""]

    @settings(
        max_examples=300,
        deadline=None,
        database=None,
        phases=[Phase.generate, Phase.shrink],
        suppress_health_check=list(HealthCheck),
    )
    @given(st.randoms(use_true_random=False))
    def one(r: object) -> None:
        desc, data = mutate(corpus.seeds, r)  # type: ignore[arg-type]
        t0 = time.perf_counter()
        out = h.run(data)  # anything but a ProtocolError or a counted rejection raises: a failure
        ms = 1e3 * (time.perf_counter() - t0)
        if ms > slowest[0]:
            slowest[:] = [ms, desc]
        outcomes[out.split(":")[0]] = outcomes.get(out.split(":")[0], 0) + 1

    rss0 = None
    deadline = time.monotonic() + BUDGET_S
    k = 0
    while time.monotonic() < deadline:
        seed(k)(one)()  # a fixed sequence of seeds: the same inputs on every run
        k += 1
        if k == 2:
            rss0 = rss_mb()
    n = sum(outcomes.values())
    assert n >= 1000 and outcomes.get("rebuilt", 0) > 0, outcomes
    assert outcomes.get("rejected", 0) > 0 and outcomes.get("rebuild-rejected", 0) > 0, outcomes
    if rss0 is not None:
        assert rss_mb() - rss0 <= 50.0
    # The 50-ms target is benchmarks/fuzz.py's, on a quiet machine; a test only catches runaways.
    assert slowest[0] < 1000.0, slowest


def test_grids_of_many_residual_levels_are_not_all_kept(monkeypatch: pytest.MonkeyPatch) -> None:
    """A stream (hostile, or adapting) whose residual level changes every frame keeps a bounded set
    of grids; fuzzing the residual level found the cache growing by one grid set a level."""
    import skelcomp_core.codec.codec as cc

    made: list[float] = []
    monkeypatch.setattr(cc, "GridSet", lambda model, level: made.append(level) or level)
    codec = cc.Codec.__new__(cc.Codec)  # only the grid cache is exercised
    codec.model = None  # type: ignore[assignment]
    codec._grids = {}
    for i in range(100):
        codec.grids(float(i))
    assert len(codec._grids) == cc.GRID_LEVELS
    codec.grids(99.0)  # the newest are kept...
    codec.grids(0.0)  # ...the oldest made again
    assert made.count(99.0) == 1 and made.count(0.0) == 2


@pytest.mark.parametrize("path", sorted(GOLDEN_FUZZ.glob("*.bin")), ids=lambda p: p.name)
def test_inputs_fuzzing_found_are_rejected(path: Path) -> None:
    from protocol import ProtocolError

    with pytest.raises(ProtocolError):
        decode(path.read_bytes())


def test_a_frame_decodes_after_the_golden_fuzz_inputs() -> None:
    fp = FramePacket(1, 0, 0.0, np.eye(4, dtype=np.float32)[None], 0.0, 0, ())
    assert decode(encode(fp)) == fp
