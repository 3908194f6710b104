"""The live encoder's packing worker: a real child process, compared with packing in-process."""

from __future__ import annotations

import logging
import threading
from typing import Any

import pytest

from services.live.packer import Packed, PackJob, PackWorker
from services.stream import CompressConfig, StreamEncoder
from tests.conftest import encoder_of


def _jobs(cap: Any, enc: StreamEncoder, cfg: CompressConfig, n: int) -> list[tuple[PackJob, bytes]]:
    """n tracked frames as worker jobs, each with the bytes the encoder packs for it in-process."""
    from protocol import encode

    out = []
    for seq in range(n):
        cloud = cap.fuse(seq + 1, stride=cfg.input_stride, normals=True)
        dense = cap.fuse(seq + 1, stride=cfg.residual_stride)
        res = enc.tracker.track(cloud)
        fp, _ = enc.pack(cloud, res, seq, 10.0 + seq, residual_cloud=dense)
        pts, cols = dense.points_world, dense.colors
        job = PackJob(
            seq, res.T_world_link, 10.0 + seq, enc.level, res.degraded, pts, cols, None, 1.0, 2.0, 0.0
        )
        out.append((job, encode(fp)))
    return out


@pytest.fixture(scope="module")
def encoder_and_jobs(capture_30):  # type: ignore[no-untyped-def]
    _, cap = capture_30
    cfg = CompressConfig(level=100.0)
    enc = encoder_of(cap, cfg)
    return enc, cfg, _jobs(cap, enc, cfg, 4)


class _Sink:
    def __init__(self) -> None:
        self.packed: list[Packed] = []
        self.errors: list[tuple[int, str]] = []
        self.cv = threading.Condition()

    def on_packet(self, p: Packed) -> None:
        with self.cv:
            self.packed.append(p)
            self.cv.notify_all()

    def on_error(self, seq: int, why: str) -> None:
        with self.cv:
            self.errors.append((seq, why))
            self.cv.notify_all()

    def wait(self, n: int, timeout_s: float = 60.0) -> None:
        with self.cv:
            assert self.cv.wait_for(lambda: len(self.packed) + len(self.errors) >= n, timeout_s)


def test_the_worker_packs_exactly_what_the_encoder_packs_in_order(encoder_and_jobs) -> None:  # type: ignore[no-untyped-def]
    enc, cfg, jobs = encoder_and_jobs
    sink = _Sink()
    w = PackWorker(sink.on_packet, sink.on_error, logging.getLogger("test"), max_in_flight=2)
    try:
        w.set_model(enc.model, cfg)
        for job, _ in jobs:
            assert w.submit(job)
        sink.wait(len(jobs))
    finally:
        w.close()
    assert sink.errors == []
    assert [p.job.seq for p in sink.packed] == [0, 1, 2, 3]
    for p, (_, want) in zip(sink.packed, jobs, strict=True):
        assert p.data == want  # byte for byte: same model, same poses, same residual grids
        assert p.residual_ms > 0
    assert not w.alive and w.in_flight == 0


def test_a_frame_before_the_model_is_an_error_not_a_dead_worker(encoder_and_jobs) -> None:  # type: ignore[no-untyped-def]
    enc, cfg, jobs = encoder_and_jobs
    sink = _Sink()
    w = PackWorker(sink.on_packet, sink.on_error, logging.getLogger("test"))
    try:
        assert w.submit(jobs[0][0])
        sink.wait(1)
        assert sink.errors and sink.errors[0][0] == 0 and "before any model" in sink.errors[0][1]
        w.set_model(enc.model, cfg)  # and it still works afterwards
        assert w.submit(jobs[1][0])
        sink.wait(2)
        assert [p.data for p in sink.packed] == [jobs[1][1]]
    finally:
        w.close()


def test_a_killed_worker_reports_what_it_held_and_refuses_more(encoder_and_jobs) -> None:  # type: ignore[no-untyped-def]
    enc, cfg, jobs = encoder_and_jobs
    sink = _Sink()
    w = PackWorker(sink.on_packet, sink.on_error, logging.getLogger("test"), max_in_flight=4)
    try:
        w.set_model(enc.model, cfg)
        w._proc.kill()  # the worker dies (OOM killer, a bug): nothing may hang or vanish silently
        w._reader.join(10)  # the reader sees the pipe close, reports and ends
        assert not w._reader.is_alive() and not w.alive
        assert not w.submit(jobs[0][0])  # the encoder then packs in its own process
    finally:
        w.close()
    assert sink.packed == []
