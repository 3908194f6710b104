"""Fuzzing the wire decoder and the decoder's rebuild with mutated real packets (issue 15, sec. 5).

The slow test gives hypothesis a 30-second budget over tests/fuzzing.py's mutations of real packets
of the small synthetic capture (and the golden files); benchmarks/fuzz.py runs a million on the
default capture. The quick tests pin what fuzzing found: tests/golden/fuzz/*.bin.
"""

from __future__ import annotations

import contextlib
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, seed, settings
from hypothesis import strategies as st

from protocol import FramePacket, ModelPacket, ProtocolError, decode
from services.live.decoder import REBUILD_REJECTS, rebuild_frame
from services.stream import StreamDecoder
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
    of grids and angle tables; fuzzing the residual level found the cache growing by one grid set
    a level."""
    import skelcomp_core.codec.codec as cc

    made: list[float] = []
    monkeypatch.setattr(cc, "GridSet", lambda model, level: made.append(level) or level)
    codec = cc.Codec.__new__(cc.Codec)  # only the grid cache is exercised
    codec.model = None  # type: ignore[assignment]
    codec._grids = {}
    codec._angles = {}
    for i in range(100):
        codec.grids(float(i))
        codec._angles[float(i)] = ()  # as the rebuild adds its angle table for the level
    assert len(codec._grids) == cc.GRID_LEVELS
    # The rebuild's angle tables go with their grids (a 1M-input fuzz run found them kept: +44 MB).
    assert sorted(codec._angles) == sorted(codec._grids)
    codec.grids(99.0)  # the newest are kept...
    codec.grids(0.0)  # ...the oldest made again
    assert made.count(99.0) == 1 and made.count(0.0) == 2


@pytest.mark.parametrize("path", sorted(GOLDEN_FUZZ.glob("decode-*.bin")), ids=lambda p: p.name)
def test_inputs_fuzzing_found_are_rejected_by_decode(path: Path) -> None:
    with pytest.raises(ProtocolError):
        decode(path.read_bytes())


@pytest.mark.parametrize("path", sorted(GOLDEN_FUZZ.glob("rebuild-*.bin")), ids=lambda p: p.name)
def test_models_fuzzing_found_install_and_rebuild_or_are_rejected(path: Path) -> None:
    """A valid model packet that broke the rebuild: installed as the decoder service does, then a
    frame of it rebuilt at 100% (its grids made), with warnings as errors (pyproject)."""
    m = decode(path.read_bytes())
    assert isinstance(m, ModelPacket)
    dec = StreamDecoder()
    dec.set_model(m)
    poses = np.repeat(np.eye(4, dtype=np.float32)[None], len(m.links), 0)
    with contextlib.suppress(*REBUILD_REJECTS):
        pts, _, strips = rebuild_frame(dec, FramePacket(m.epoch, 0, 0.0, poses, 100.0, 0, ()))
        assert len(pts) == len(m.colors) and len(strips) == len(m.links)


def test_a_thin_link_makes_a_bounded_grid() -> None:
    from skelcomp_core.codec.residuals import MAX_GRID_DIM, make_grid

    for radius_m, length_m in ((1e-300, 0.3), (1e300, 0.3), (0.05, 1e-300)):
        g = make_grid(1000, radius_m, 0.0, length_m, 100.0)
        assert g is not None and 1 <= g.height <= MAX_GRID_DIM and 1 <= g.width <= MAX_GRID_DIM
    g = make_grid(1000, 0.05, 0.0, 0.3, 100.0)  # a real link's grid: about 2 cells a point
    assert g is not None and 1500 <= g.height * g.width <= 2500
