"""The decoder's Rerun recording in parts: every frame in exactly one part, each part a recording
that opens on its own (blueprint and static data), read back from the real .rrd files."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from services.args import parse_sink
from services.errors import ServiceError
from services.live.rerun_sink import RerunSink, part_path


def _frames(path: str) -> list[int]:
    from rerun.chunk import RrdReader

    return sorted(
        f
        for chunk in RrdReader(path).stream().filter(content="/world/person")
        for f in chunk.to_record_batch().column("frame").to_pylist()
    )


def test_part_paths() -> None:
    assert part_path("out/a.rrd", 1) == "out/a.rrd"
    assert part_path("out/a.rrd", 2) == "out/a.part2.rrd"
    assert part_path("out/a.rrd", 11) == "out/a.part11.rrd"


@pytest.mark.parametrize("part_s", [0.0, 10.0])
def test_a_saved_recording_is_split_into_parts_and_loses_no_frame(tmp_path: Path, part_s: float) -> None:
    now = [0.0]
    path = str(tmp_path / "b-watches-a.rrd")
    sink = RerunSink(f"save:{path}", "A", 9090, 9876, logging.getLogger("t"), part_s, clock=lambda: now[0])
    rng = np.random.default_rng(0)
    strips = np.zeros((15, 2, 3), np.float32)
    for n in range(25):  # 25 frames, one a second: parts of frames 0-9, 10-19, 20-24
        now[0] = float(n)
        pts = rng.random((100, 3), dtype=np.float32)
        sink.log_frame(n, 1e9 + n, pts, np.zeros((100, 3), np.uint8), strips, 500, 40.0, 100.0)
    sink.close()
    if part_s == 0:
        assert sink.parts == [path]
        assert _frames(path) == list(range(25))
        return
    assert sink.parts == [part_path(path, k) for k in (1, 2, 3)]
    assert [_frames(p) for p in sink.parts] == [list(range(10)), list(range(10, 20)), list(range(20, 25))]

    from rerun.chunk import RrdReader

    # Each part is a recording of its own, of the same id, with the static view coordinates and a
    # blueprint: it opens alone, and the parts open together as one recording.
    ids = set()
    for p in sink.parts:
        r = RrdReader(p)
        assert "ViewCoordinates" in str(r.store().summary()), p
        assert len(r.blueprints()) >= 1, p
        ids |= {e.recording_id for e in r.recordings()}
    assert len(ids) == 1


def test_only_save_is_split() -> None:
    sink = RerunSink("none", "A", 9090, 9876, logging.getLogger("t"), 10.0)
    assert sink.part_s == 0.0 and sink.parts == []
    with pytest.raises(ServiceError):
        parse_sink("save:")
