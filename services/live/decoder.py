"""`skelcomp decoder`: watch another site's stream, rebuild every frame and show it in Rerun.

Subscribes to ``ti/<watched>/skc/frame`` and ``.../model``; queries ``.../model`` at start and whenever
a frame of an unknown epoch arrives, so a late, restarted or re-epoched stream is followed at once.
Frames of an epoch whose model has not arrived yet are counted (``frames_no_model``) and skipped;
corrupt packets are counted (``rejected``), never fatal, and logged as one summary line about once a
second however many arrive (a flood of garbage on the frame topic is one line a second, not one a
packet).

End-to-end latency is ``time.time()`` once a frame is rebuilt minus the frame's ``capture_time_s``,
which the replay stamps with the wall clock when it publishes that time step: exact on one machine,
as good as NTP between two.

Rerun layout: ``world/person``, one row per frame holding both the rebuilt cloud (Points3D, colours)
and the skeleton (LineStrips3D, one strip per link from its joint to its end), on the ``frame``
sequence timeline (the decoder's running frame
count, monotonic across epochs) and the ``capture_time`` timestamp timeline; scalar plots
``plots/bytes``, ``plots/latency_ms``, ``plots/residual_level`` and ``plots/points``, and
``plots/psnr_db/d1`` and ``plots/psnr_db/y`` where known: about once a second the encoder's packing
worker rebuilds a frame as a decoder does and measures it against the cloud it was packed from
(D1 geometry and Y colour PSNR); the figures come on ``ti/<watched>/skc/stats`` naming that frame
(epoch and sequence number), and are logged at that frame.
"""

from __future__ import annotations

import argparse
import collections
import logging
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import zenoh

from protocol import (
    ControlMessage,
    FrameFlags,
    FramePacket,
    ModelPacket,
    ProtocolError,
    StatsMessage,
    decode_as,
    encode,
)
from services.args import DEFAULT_ROUTER, Subcommands, add_common, nonneg_float, parse_sink, positive_int
from services.live import topics
from services.live.adapt import FeedbackReporter, feedback_key
from services.live.rerun_sink import PART_S, RerunSink, skeleton_strips
from services.runtime import Service, percentile, rounded, setup_logging
from services.stream import StreamDecoder

M = TypeVar("M", ModelPacket, StatsMessage)  # the messages the main thread decodes
#: What the rebuild of a decoded frame raises for a valid packet its model cannot use (maps of the
#: wrong size, corrupt map data, a mismatched epoch): a counted rejection, never fatal.
REBUILD_REJECTS = (ValueError, KeyError, IndexError)


def rebuild_frame(dec: StreamDecoder, fp: FramePacket) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 3) float32 world points, (N, 3) uint8 colours and (L, 2, 3) skeleton strips of a frame of
    `dec`'s model; one of REBUILD_REJECTS if the model cannot use it."""
    model = dec.model
    if model is None or len(fp.poses) != len(model.links):
        raise ValueError(
            f"{len(fp.poses)} poses for the model's {0 if model is None else len(model.links)} links"
        )
    pts, col = dec.decode(fp)
    return pts, col, skeleton_strips(model, fp.poses)


@dataclass(frozen=True)
class DecoderConfig:
    watch: str
    rerun: str = "none"  # save:PATH.rrd | connect:URL | serve | none
    connect: tuple[str, ...] = (DEFAULT_ROUTER,)
    site: str | None = None  # the watching site (only names the liveliness token)
    max_frames: int = 0  # stop after this many decoded frames (0 = no limit)
    web_port: int = 9090
    grpc_port: int = 9876
    shm: bool = True
    duration_s: float = 0.0
    summary: Path | None = None
    poses_out: Path | None = None  # write every decoded frame's capture time and poses here (.npz)
    part_s: float = PART_S  # --rerun save: a new part of the recording every this many seconds (0: one)


def add_parser(sub: Subcommands) -> None:
    p = sub.add_parser(
        "decoder",
        help="rebuild another site's stream and log it to Rerun",
        description=(
            "Subscribe to ti/WATCH/skc/frame, fetch the model (query, and again on every new epoch), "
            "rebuild each frame and log points, skeleton and per-frame figures to Rerun."
        ),
    )
    p.add_argument("--watch", required=True, metavar="SITE", help="the site whose stream to rebuild")
    p.add_argument(
        "--rerun",
        default="none",
        metavar="SINK",
        help="save:PATH.rrd | connect:URL (e.g. rerun+http://127.0.0.1:9876/proxy) | serve[:PATH.rrd] "
        "(a web viewer on 127.0.0.1, and with PATH a recording too) | none",
    )
    p.add_argument("--site", default=None, help="the watching site (names the liveliness token)")
    p.add_argument("--max-frames", type=positive_int, default=None, help="stop after N decoded frames")
    p.add_argument("--web-port", type=positive_int, default=9090, help="web viewer port for --rerun serve")
    p.add_argument("--grpc-port", type=positive_int, default=9876, help="gRPC port for --rerun serve")
    p.add_argument(
        "--part-minutes",
        type=nonneg_float,
        default=PART_S / 60,
        metavar="MIN",
        help=f"--rerun save: write the recording in parts of MIN minutes, PATH then STEM.part2.rrd... "
        f"(one recording; Rerun's file sink holds memory for a file until it is closed; 0: one file; "
        f"default {PART_S / 60:g})",
    )
    p.add_argument(
        "--poses-out",
        type=Path,
        default=None,
        metavar="NPZ",
        help="on exit, write every decoded frame's epoch, sequence number, capture time and link poses "
        "here (what a benchmark needs to score them against a capture's ground truth)",
    )
    add_common(p)
    p.set_defaults(func=_cmd)


def _cmd(a: argparse.Namespace) -> int:
    topics.check_name("site", a.watch)
    if a.site is not None:
        topics.check_name("site", a.site)
    parse_sink(a.rerun)
    cfg = DecoderConfig(
        watch=a.watch,
        rerun=a.rerun,
        connect=tuple(a.connect or [DEFAULT_ROUTER]),
        site=a.site,
        max_frames=a.max_frames or 0,
        web_port=a.web_port,
        grpc_port=a.grpc_port,
        shm=not a.no_shm,
        duration_s=a.duration,
        summary=a.summary,
        poses_out=a.poses_out,
        part_s=60.0 * a.part_minutes,
    )
    return Decoder(cfg, setup_logging("decoder", a.log_level)).run()


def _empty_summary(cfg: DecoderConfig, rrd: str | None) -> dict[str, Any]:
    keys = ("frames_decoded", "frames_lost", "epochs", "rejected")
    nones = ("fps", "mbit_s", "ratio", "latency_ms_p50", "latency_ms_p95")
    return {
        "service": "decoder",
        "running": False,
        "site": cfg.watch,
        "watching": cfg.watch,
        "rrd": rrd,
        **dict.fromkeys(keys, 0),
        **dict.fromkeys(nones),
        "note": "stopped before its router answered",
    }


@dataclass
class DecoderCounts:
    """What the decoder counts (its summary's keys of the same names, mostly)."""

    frames_decoded: int = 0
    frames_lost: int = 0  # gaps in a stream's sequence numbers
    rejected: int = 0  # corrupt packets, and frames the model cannot use
    no_model: int = 0  # frames dropped from the hold while their model had not arrived
    frames_degraded: int = 0
    frame_bytes: int = 0
    model_bytes: int = 0
    points_last: int = 0
    t_first: float = 0.0  # monotonic seconds of the first and the last decoded frame
    t_last: float = 0.0


class _Inbox:
    """What the zenoh callbacks hand the main thread; they only enqueue and wake it.

    A frame packet is decoded here, before it is queued, and only a valid one is: a flood of
    garbage on the frame topic (even under a valid header) would otherwise fill the bounded queue
    faster than the main thread, busy rebuilding and logging, can reject it, and push the real
    frames off its end (a loaded CI run lost 2 of 21 that way with only the header checked here).
    What fails is only counted (`take_rejects`: how many, the newest reason) for the main thread to
    log and add to its rejections."""

    def __init__(self) -> None:
        self.wake = threading.Event()
        self.frames: collections.deque[tuple[bytes, FramePacket]] = collections.deque(maxlen=256)
        self.models: collections.deque[bytes] = collections.deque(maxlen=4)
        self.stats: collections.deque[bytes] = collections.deque(maxlen=16)
        self.overflow = 0  # valid frames that fell off a full queue
        self._lock = threading.Lock()
        self._rejects = 0
        self._reject_last = ""

    def on_frame(self, sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        try:
            fp = decode_as(data, FramePacket)
        except ProtocolError as e:
            with self._lock:
                self._rejects += 1
                self._reject_last = str(e)
            return
        if len(self.frames) == self.frames.maxlen:
            self.overflow += 1
        self.frames.append((data, fp))
        self.wake.set()

    def take_rejects(self) -> tuple[int, str]:
        """The frame packets refused since the last call, and the newest reason."""
        with self._lock:
            n, last = self._rejects, self._reject_last
            self._rejects = 0
        return n, last

    def on_model(self, sample: zenoh.Sample) -> None:
        self.models.append(sample.payload.to_bytes())
        self.wake.set()

    def on_stats(self, sample: zenoh.Sample) -> None:
        self.stats.append(sample.payload.to_bytes())

    def on_reply(self, reply: zenoh.Reply) -> None:
        if reply.ok is not None:
            self.on_model(reply.ok)


class Decoder(Service):
    """A decoder watching another site (see the module docstring): ``Decoder(cfg, log).run()``."""

    sink: RerunSink  # made by run, before the session
    subs: list[zenoh.Subscriber[None]]  # made by _declare

    def __init__(self, cfg: DecoderConfig, log: logging.Logger) -> None:
        super().__init__(cfg.duration_s, cfg.summary, log)
        self.cfg = cfg
        self.inbox = _Inbox()
        self.counts = DecoderCounts()
        self.dec = StreamDecoder()
        self.models: dict[int, ModelPacket] = {}
        # frames awaiting their model
        self.held: collections.deque[tuple[bytes, FramePacket]] = collections.deque(maxlen=32)
        self.last_query = -1e9
        self.last_keyframe_ask = -1e9
        self.keyframe_asks = 0
        # Since when (monotonic s) frames have been shown as rigid motion alone, waiting for a
        # keyframe (None: not waiting), and how long each such wait took.
        self.motion_only_since: float | None = None
        self.keyframe_waits: list[float] = []
        self.last_seq: dict[int, int] = {}
        self.epochs: list[int] = []
        self.raw_per_frame = 0
        self.latencies: collections.deque[float] = collections.deque(maxlen=100_000)
        self.decode_ms: collections.deque[float] = collections.deque(maxlen=10_000)
        self.received: list[tuple[int, int, float, np.ndarray]] = []  # for --poses-out
        # (epoch, seq) -> (frame index, capture time) of the newest rebuilt frames, for the quality
        # figures of the stats topic; figures of frames not rebuilt yet wait a little (`quality_wait`).
        self.rebuilt: collections.OrderedDict[tuple[int, int], tuple[int, float]] = collections.OrderedDict()
        self.quality_wait: collections.deque[tuple[int, int, float, float]] = collections.deque(maxlen=8)
        self.quality: dict[tuple[int, int], tuple[float, float]] = {}
        self.feedback = FeedbackReporter(cfg.site or "viewer")  # what the sender adapts its level to
        self.rejects_unlogged: collections.Counter[str] = collections.Counter()  # since the last line
        self.reject_last = ""  # the newest rejection's reason, for that line
        self.reject_logged_at = -1e9

    def run(self) -> int:
        cfg = self.cfg
        self.warm_up()  # the rebuild kernel, before the decoder shows up anywhere
        self.sink = RerunSink(cfg.rerun, cfg.watch, cfg.web_port, cfg.grpc_port, self.log, cfg.part_s)
        session = self.open_client(cfg.connect, cfg.shm)
        if session is None:  # stopped while waiting for the router
            self.sink.close()
            self.summary.write(_empty_summary(cfg, self.sink.path))
            return 0
        self.session = session
        self._declare()
        try:
            self._query_model()
            self.log.info("watching %s (rerun: %s)", cfg.watch, cfg.rerun)
            while not self.runner.should_stop():
                self._tick()
        finally:
            self._close()
        return self._finish()

    def _declare(self) -> None:
        s, watch = self.session, self.cfg.watch
        self.subs = [
            s.declare_subscriber(topics.frame(watch), self.inbox.on_frame),
            s.declare_subscriber(topics.model(watch), self.inbox.on_model),
            s.declare_subscriber(topics.stats(watch), self.inbox.on_stats),
        ]
        self.feedback_pub = s.declare_publisher(
            feedback_key(self.feedback.watcher, watch), congestion_control=zenoh.CongestionControl.DROP
        )
        # Where a missed delta frame's keyframe is asked for: the watched site's own control key
        # from one of its own processes, else the key only this site's certificate may put on.
        site = self.cfg.site
        ask = topics.control(watch) if not site or site == watch else topics.control_remote(watch, site)
        self.control_pub = s.declare_publisher(ask)
        # Declared after the subscribers: whoever sees the token also sees (is routed to) them.
        self.token = s.liveliness().declare_token(topics.alive(self.cfg.site or watch, f"decoder-{watch}"))

    def _close(self) -> None:
        for sub in self.subs:
            sub.undeclare()
        self.feedback_pub.undeclare()
        self.control_pub.undeclare()
        self.token.undeclare()
        self.session.close()
        self.sink.close()

    def _finish(self) -> int:
        self._log_rejects(force=True)
        final = self.state(final=True)
        self.summary.write(final)
        if self.cfg.poses_out is not None:
            _write_poses(self.cfg.poses_out, self.received, self.log)
        c = self.counts
        print(
            f"decoder {self.cfg.watch}: {c.frames_decoded} frames at {final['fps']} fps, "
            f"{final['mbit_s']} Mbit/s, ratio {final['ratio']}, latency p50 {final['latency_ms_p50']} / "
            f"p95 {final['latency_ms_p95']} ms, {c.frames_lost} lost, {c.rejected} rejected",
            file=sys.stderr,
        )
        return 0

    # -- the main loop ---------------------------------------------------------------------------

    def _tick(self) -> None:
        """One pass: new models, the queued frames, the sender's quality figures, the summary."""
        self.inbox.wake.wait(0.2)
        self.inbox.wake.clear()
        for data, m in self._drain(self.inbox.models, ModelPacket, "model"):
            self._add_model(data, m)
        while self.inbox.frames:
            self._frame(*self.inbox.frames.popleft())
            if self.cfg.max_frames and self.counts.frames_decoded >= self.cfg.max_frames:
                self.runner.stop.set()
                break
        for _, st in self._drain(self.inbox.stats, StatsMessage, "stats"):
            self._add_quality(st)
        n, last = self.inbox.take_rejects()
        if n:
            self.counts.rejected += n
            self.rejects_unlogged["frame"] += n
            self.reject_last = f"frame: {last}"
        self._log_quality()
        self._log_rejects()
        c = self.counts
        if (
            fb := self.feedback.maybe(time.monotonic(), c.frames_decoded, c.frames_lost, self.latencies)
        ) is not None:
            self.feedback_pub.put(fb)
        self.summary.maybe_write(self.state)

    def _drain(self, queue: collections.deque[bytes], cls: type[M], what: str) -> Iterator[tuple[bytes, M]]:
        """Pop and decode the queued packets, oldest first; a corrupt one is rejected and skipped."""
        while queue:
            data = queue.popleft()
            try:
                msg = decode_as(data, cls)
            except ProtocolError as e:
                self._reject(what, e)
                continue
            yield data, msg

    def _reject(self, what: str, e: Exception) -> None:
        self.counts.rejected += 1
        self.rejects_unlogged[what] += 1
        self.reject_last = f"{what}: {e}"
        self._log_rejects()

    def _log_rejects(self, force: bool = False) -> None:
        """One line for the rejections since the last one, at most about once a second."""
        now = time.monotonic()
        if not self.rejects_unlogged or (not force and now - self.reject_logged_at < 1.0):
            return
        n = sum(self.rejects_unlogged.values())
        kinds = ", ".join(f"{k} {v}" for k, v in sorted(self.rejects_unlogged.items()))
        self.log.warning(
            "rejected %d packet%s (%s; %d so far), the last: %s",
            n, "" if n == 1 else "s", kinds, self.counts.rejected, self.reject_last[:200],
        )  # fmt: skip
        self.rejects_unlogged.clear()
        self.reject_logged_at = now

    def _query_model(self) -> None:
        if time.monotonic() - self.last_query >= 0.5:
            self.last_query = time.monotonic()
            self.session.get(topics.model(self.cfg.watch), self.inbox.on_reply, timeout=2.0)

    def _add_model(self, data: bytes, m: ModelPacket) -> None:
        if m.epoch in self.models:
            return
        self.models[m.epoch] = m
        self.inbox.frames.extendleft(reversed(self.held))  # retry the held frames first, in order
        self.held.clear()
        self.counts.model_bytes += len(data)
        self.log.info("model of epoch %d: %d links, %d points", m.epoch, len(m.links), len(m.colors))

    def _frame(self, data: bytes, fp: FramePacket) -> None:
        """Rebuild one frame packet and log it; held if its model has not arrived yet."""
        if self.dec.epoch != fp.epoch and not self._switch_epoch(data, fp):
            return
        model = self.dec.model
        assert model is not None
        if len(fp.poses) != len(model.links):
            self._reject("frame", ValueError(f"{len(fp.poses)} poses for {len(model.links)} links"))
            return
        prev = self.last_seq.get(fp.epoch)
        self.log.debug("frame epoch %d seq %d, %d bytes", fp.epoch, fp.seq, len(data))
        if prev is not None and fp.seq > prev + 1:
            self.counts.frames_lost += fp.seq - prev - 1
        self.last_seq[fp.epoch] = fp.seq if prev is None else max(prev, fp.seq)
        t0 = time.perf_counter()
        try:
            pts, col, strips = rebuild_frame(self.dec, fp)
        except REBUILD_REJECTS as e:  # a valid packet the model cannot use
            self._reject("frame", e)
            return
        finally:
            self._track_keyframe_wait()
        self.decode_ms.append(1e3 * (time.perf_counter() - t0))
        if self.cfg.poses_out is not None and len(self.received) < 1_000_000:
            self.received.append((fp.epoch, fp.seq, fp.capture_time_s, fp.poses))
        latency_ms = 1e3 * (time.time() - fp.capture_time_s)
        self.latencies.append(latency_ms)
        c = self.counts
        if fp.flags & FrameFlags.DEGRADED:
            c.frames_degraded += 1
        self.sink.log_frame(
            c.frames_decoded, fp.capture_time_s, pts, col, strips, len(data), latency_ms, fp.residual_level
        )
        c.frames_decoded += 1
        c.frame_bytes += len(data)
        c.points_last = len(pts)
        c.t_last = time.monotonic()
        if c.frames_decoded == 1:
            c.t_first = c.t_last
        self.rebuilt[(fp.epoch, fp.seq)] = (c.frames_decoded - 1, fp.capture_time_s)
        if len(self.rebuilt) > 512:
            self.rebuilt.popitem(last=False)

    def _track_keyframe_wait(self) -> None:
        """A delta frame did not follow the last one rebuilt (a frame lost or rejected, or this
        decoder joined mid-chain): until a keyframe comes, the links show rigid motion alone; ask
        the sender for one, twice a second at most, and time the wait."""
        now = time.monotonic()
        if not self.dec.wants_keyframe:
            if self.motion_only_since is not None:
                self.keyframe_waits.append(now - self.motion_only_since)
                self.motion_only_since = None
            return
        if self.motion_only_since is None:
            self.motion_only_since = now
        if now - self.last_keyframe_ask >= 0.5:
            self.last_keyframe_ask = now
            self.keyframe_asks += 1
            self.control_pub.put(encode(ControlMessage("request_keyframe", None, self.cfg.watch)))
            self.log.debug("asked %s for a keyframe (%d so far)", self.cfg.watch, self.keyframe_asks)

    def _switch_epoch(self, data: bytes, fp: FramePacket) -> bool:
        """Decode `fp`'s epoch from now on; False (the frame held, the model asked for) without its model."""
        model = self.models.get(fp.epoch)
        if model is None:  # hold it: the model may be a moment behind on another topic
            if len(self.held) == self.held.maxlen:
                self.counts.no_model += 1
            self.held.append((data, fp))
            self._query_model()
            return False
        self.dec.set_model(model)
        self.raw_per_frame = model.raw_bytes_per_frame
        if fp.epoch not in self.epochs:
            self.epochs.append(fp.epoch)
        self.log.info("decoding epoch %d", fp.epoch)
        return True

    def _add_quality(self, st: StatsMessage) -> None:
        v = st.values
        if {"quality_epoch", "quality_seq", "d1_psnr_db", "y_psnr_db"} <= v.keys():
            key = (int(v["quality_epoch"]), int(v["quality_seq"]))
            if key not in self.quality and len(self.quality) < 100_000:
                self.quality_wait.append((*key, v["d1_psnr_db"], v["y_psnr_db"]))

    def _log_quality(self) -> None:
        """Log the sender's figures of each frame at that frame, once it is rebuilt here."""
        for _ in range(len(self.quality_wait)):
            q_epoch, q_seq, d1, y = self.quality_wait.popleft()
            where = self.rebuilt.get((q_epoch, q_seq))
            if where is None:
                self.quality_wait.append((q_epoch, q_seq, d1, y))  # not rebuilt yet (or never: falls off)
            elif (q_epoch, q_seq) not in self.quality:
                self.quality[(q_epoch, q_seq)] = (d1, y)
                self.sink.log_quality(where[0], where[1], d1, y)

    def state(self, final: bool = False) -> dict[str, Any]:
        """The summary (the same keys running and final)."""
        c = self.counts
        span = c.t_last - c.t_first
        total = c.frame_bytes + c.model_bytes
        lat = list(self.latencies)
        decoded = c.frames_decoded
        return {
            "service": "decoder",
            "running": not final,
            "site": self.cfg.watch,
            "watching": self.cfg.watch,
            "watcher": self.cfg.site,
            "frames_decoded": decoded,
            "fps": round((decoded - 1) / span, 3) if decoded > 1 and span > 0 else None,
            "mbit_s": round(total * 8 / span / 1e6, 4) if decoded > 1 and span > 0 else None,
            "ratio": round(self.raw_per_frame * decoded / total, 1) if decoded and total else None,
            "latency_ms_p50": rounded(percentile(lat, 50)),
            "latency_ms_p95": rounded(percentile(lat, 95)),
            "frames_lost": c.frames_lost,
            "frames_no_model": c.no_model + len(self.held),
            "frames_degraded": c.frames_degraded,
            "frames_motion_only": self.dec.stale,
            "keyframe_requests": self.keyframe_asks,
            "keyframe_waits": len(self.keyframe_waits),
            "keyframe_wait_s_max": rounded(max(self.keyframe_waits, default=None), 3),
            "frame_bytes": c.frame_bytes,
            "model_bytes": c.model_bytes,
            "points_last": c.points_last,
            "decode_ms_median": rounded(percentile(list(self.decode_ms), 50)),
            "rrd": self.sink.path,
            "rrd_parts": list(self.sink.parts),
            "epochs": len(self.epochs),
            "epoch_ids": list(self.epochs),
            "rejected": c.rejected,
            "queue_overflow": self.inbox.overflow,
            "kernels_compiled_live": self.kernels_compiled_live(),
            "quality_frames": len(self.quality),
            "d1_psnr_db_median": rounded(percentile([q[0] for q in self.quality.values()], 50)),
            "y_psnr_db_median": rounded(percentile([q[1] for q in self.quality.values()], 50)),
        }


def _write_poses(path: Path, received: list[tuple[int, int, float, np.ndarray]], log: logging.Logger) -> None:
    """--poses-out: (N,) epoch, seq and capture time, and (N, L, 4, 4) float32 poses of each frame."""
    try:
        arrays: dict[str, np.ndarray] = {
            "epoch": np.array([r[0] for r in received], np.int64),
            "seq": np.array([r[1] for r in received], np.int64),
            "capture_time_s": np.array([r[2] for r in received], np.float64),
            "poses": np.array([r[3] for r in received], np.float32).reshape(len(received), -1, 4, 4),
        }
        np.savez(path, allow_pickle=True, **arrays)  # allow_pickle: numpy's default, named for mypy
    except (OSError, ValueError) as e:  # ValueError: epochs of skeletons with different link counts
        log.warning("cannot write --poses-out %s: %s", path, e)
