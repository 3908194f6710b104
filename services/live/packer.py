"""The live encoder's packing stage in a worker process: residual grids, map codecs, packet bytes.

Tracking is sequential (each frame starts from the last fit); packing a fitted frame is not. So the
live encoder hands each fitted frame to this worker and tracks the next one meanwhile: the two stages
run on two cores. Jobs go down a pipe in order and packets come back in the same order; a thread of
the encoder reads them and hands each to a callback (which publishes it) at once.

At most `max_in_flight` frames are in the worker: `submit` blocks beyond that, so a slow worker
slows the tracker down (and the newest-step logic then drops input) instead of queueing. If the
worker dies, `alive` turns False, the frames it held are reported lost, and the encoder packs in its
own process from then on.
"""

from __future__ import annotations

import logging
import multiprocessing
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from protocol import FrameFlags, ModelPacket, decode_as, encode
from services.stream import CompressConfig, FramePacker, StreamDecoder
from skelcomp_core import jit
from skelcomp_core.metrics import d1_y_psnr


@dataclass(frozen=True)
class PackJob:
    """One fitted frame to pack, and what the encoder measured of it so far."""

    seq: int
    T_world_link: np.ndarray  # (L, 4, 4) fitted poses
    capture_time_s: float
    level: float
    degraded: bool
    points: np.ndarray | None  # (N, 3) float32 world points to sample the residuals from
    colors: np.ndarray | None  # (N, 3) uint8
    labels: np.ndarray | None  # (N,) their links under T, when already segmented
    fuse_ms: float
    track_ms: float
    t_start: float  # perf_counter() when the encoder began this frame
    quality: bool = False  # also measure the rebuilt frame against `points` (see Packed.quality)
    loop: int = 0  # how many times the capture had looped back (for per-loop figures)
    keyframe: bool = False  # a keyframe, whatever CompressConfig.keyframe_every says (one was asked for)


@dataclass(frozen=True)
class Packed:
    """A packed frame, back from the worker."""

    job: PackJob
    data: bytes  # the encoded FramePacket
    residual_ms: float  # in the worker: residual grids, map codecs, packet
    pack_ms: float  # in the worker: encode() to bytes
    # When the job asked: (epoch, D1 PSNR dB, Y PSNR dB) of the frame as a decoder rebuilds it from
    # the packet, against the cloud it was packed from (peak: that cloud's bounding-box diagonal).
    quality: tuple[int, float, float] | None = None
    delta: bool = False  # a delta frame (FrameFlags.DELTA), not a keyframe


def _serve(conn: Connection) -> None:
    """The worker process: ("model", model bytes, CompressConfig) and ("frame", PackJob) in,
    ("packet", ...) or ("error", seq, text) out, in order, until "stop" or the pipe closes."""
    jit.warm_up()  # the residual kernels, before the first frame (loaded from their cache)
    conn.send(("ready",))

    # Ctrl-C and a site's SIGTERM reach the encoder's whole process group: the encoder stops us once
    # we have packed what we hold (or we see the pipe close if it died).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    packer: FramePacker | None = None
    rebuild = StreamDecoder()  # what the remote site will make of each packet
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return  # the encoder is gone
        kind = msg[0]
        if kind == "stop":
            return
        try:
            if kind == "model":
                model = decode_as(msg[1], ModelPacket)
                packer = FramePacker(model, msg[2])
                rebuild.set_model(model)
                continue
            job: PackJob = msg[1]
            if packer is None:
                raise RuntimeError("a frame before any model")
            fp, residual_ms = packer.pack(
                job.T_world_link,
                job.seq,
                job.capture_time_s,
                job.level,
                job.degraded,
                job.points,
                job.colors,
                job.labels,
                keyframe=job.keyframe,
            )
            t = time.perf_counter()
            data = encode(fp)
            pack_ms = 1e3 * (time.perf_counter() - t)
            quality = None
            if job.quality and job.points is not None and job.colors is not None and len(job.points):
                pts, cols = rebuild.decode(fp)
                peak = float(np.linalg.norm(job.points.max(axis=0) - job.points.min(axis=0)))
                if len(pts) and peak > 0:
                    quality = (fp.epoch, *d1_y_psnr(job.points, job.colors, pts, cols, peak))
            else:
                rebuild.follow(fp)  # the delta chain, as the remote site holds it
            delta = bool(fp.flags & FrameFlags.DELTA)
            conn.send(("packet", job.seq, data, residual_ms, pack_ms, quality, delta))
        except Exception as e:  # one bad job must not take the stage down; the encoder counts it
            conn.send(("error", msg[1].seq if kind == "frame" else -1, f"{type(e).__name__}: {e}"))


class PackWorker:
    """The packing stage as a child process (spawned: the encoder already runs zenoh threads)."""

    def __init__(
        self,
        on_packet: Callable[[Packed], None],
        on_error: Callable[[int, str], None],
        log: logging.Logger,
        max_in_flight: int = 2,
    ) -> None:
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(child,), name="skelcomp-packer", daemon=True)
        self._proc.start()
        child.close()
        self._on_packet, self._on_error, self._log = on_packet, on_error, log
        self._slots = threading.Semaphore(max_in_flight)
        self._pending: list[PackJob] = []  # submitted, not back yet (oldest first)
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)  # a pending frame came back, or we died
        self._send_lock = threading.Lock()
        self._alive = True
        self._ready = threading.Event()  # the worker has loaded its kernels
        self._closing = False
        self._reader = threading.Thread(target=self._read, name="packer-reader", daemon=True)
        self._reader.start()

    @property
    def alive(self) -> bool:
        return self._alive

    def wait_ready(self, timeout_s: float, stop: Callable[[], bool] | None = None) -> bool:
        """Wait until the worker has started and loaded its kernels (a few seconds on a busy
        machine); False if it did not in time, died, or `stop()` turned true meanwhile."""
        deadline = time.monotonic() + timeout_s
        while self._alive and not self._ready.wait(0.1):
            if time.monotonic() > deadline or (stop is not None and stop()):
                return False
        return self._alive and self._ready.is_set()

    @property
    def in_flight(self) -> int:
        with self._lock:
            return len(self._pending)

    def set_model(self, model: ModelPacket, cfg: CompressConfig) -> None:
        """Frames submitted from now on are packed against this model (CompressConfig `cfg`)."""
        self._send(("model", encode(model), cfg))

    def submit(self, job: PackJob) -> bool:
        """Queue a frame; blocks while max_in_flight are pending. False if the worker is gone."""
        while not self._slots.acquire(timeout=0.5):
            if not self._alive:
                return False
        with self._lock:
            if not self._alive:
                self._slots.release()
                return False
            self._pending.append(job)
        return self._send(("frame", job))

    def close(self, timeout_s: float = 10.0) -> None:
        """Wait for the pending frames (up to timeout_s), then stop the worker."""
        deadline = time.monotonic() + timeout_s
        with self._changed:
            self._changed.wait_for(lambda: not self._pending or not self._alive, timeout_s)
        self._closing = True
        self._send(("stop",))
        self._proc.join(max(0.5, deadline - time.monotonic()))
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(2.0)
        self._alive = False
        self._conn.close()
        self._reader.join(2.0)

    def _send(self, msg: tuple[Any, ...]) -> bool:
        try:
            with self._send_lock:
                self._conn.send(msg)
            return True
        except (OSError, ValueError) as e:
            self._fail(f"cannot reach the packing worker: {e}")
            return False

    def _fail(self, why: str) -> None:
        with self._changed:
            was, self._alive = self._alive, False
            lost, self._pending = self._pending, []
            self._changed.notify_all()
        if was and why:
            self._log.error("%s; packing in the encoder process from now on", why)
        for job in lost:
            self._on_error(job.seq, "lost with the packing worker")
            self._slots.release()

    def _read(self) -> None:
        while True:
            try:
                msg = self._conn.recv()
            except (EOFError, OSError):
                if self._closing:
                    self._fail("")  # stopped by close(): anything still pending is lost
                else:
                    self._fail(f"the packing worker exited (code {self._proc.exitcode})")
                return
            if msg[0] == "ready":
                self._ready.set()
                continue
            with self._changed:
                job = self._pending.pop(0) if self._pending else None
                self._changed.notify_all()
            if job is None:
                continue
            self._slots.release()
            if msg[0] == "packet":
                self._on_packet(Packed(job, msg[2], msg[3], msg[4], msg[5], msg[6]))
            else:
                self._on_error(job.seq, msg[2])
