"""`skelcomp decoder`: watch another site's stream, rebuild every frame and show it in Rerun.

Subscribes to ``ti/<watched>/skc/frame`` and ``.../model``; queries ``.../model`` at start and whenever
a frame of an unknown epoch arrives, so a late, restarted or re-epoched stream is followed at once.
Frames of an epoch whose model has not arrived yet are counted (``frames_no_model``) and skipped;
corrupt packets are counted (``rejected``) and logged, never fatal.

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

from protocol import FrameFlags, FramePacket, ModelPacket, ProtocolError, StatsMessage, decode_as
from services.args import DEFAULT_ROUTER, Subcommands, add_common, parse_sink, positive_int
from services.live import topics
from services.live.rerun_sink import RerunSink, skeleton_strips
from services.runtime import Runner, SummaryFile, open_session, percentile, rounded, setup_logging
from services.stream import StreamDecoder
from skelcomp_core import jit

M = TypeVar("M", ModelPacket, FramePacket, StatsMessage)  # the messages the decoder reads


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
    )
    return run(cfg, setup_logging("decoder", a.log_level))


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


def run(cfg: DecoderConfig, log: logging.Logger) -> int:
    runner = Runner(cfg.duration_s)
    summary = SummaryFile(cfg.summary)
    jit.warm_up()  # the rebuild kernel, before the decoder shows up anywhere
    kernels0 = jit.specializations()  # anything compiled after this was compiled on the live path
    sink = RerunSink(cfg.rerun, cfg.watch, cfg.web_port, cfg.grpc_port, log)
    session = open_session(
        topics.zenoh_config("client", connect=cfg.connect, shm=cfg.shm), runner, log, ", ".join(cfg.connect)
    )
    if session is None:  # stopped while waiting for the router
        sink.close()
        summary.write(_empty_summary(cfg, sink.path))
        return 0
    wake = threading.Event()
    frames_in: collections.deque[bytes] = collections.deque(maxlen=256)
    models_in: collections.deque[bytes] = collections.deque(maxlen=4)
    overflow = [0]
    held: collections.deque[bytes] = collections.deque(maxlen=32)

    def on_frame(sample: zenoh.Sample) -> None:
        if len(frames_in) == frames_in.maxlen:
            overflow[0] += 1
        frames_in.append(sample.payload.to_bytes())
        wake.set()

    def on_model(sample: zenoh.Sample) -> None:
        models_in.append(sample.payload.to_bytes())
        wake.set()

    stats_in: collections.deque[bytes] = collections.deque(maxlen=16)

    def on_stats(sample: zenoh.Sample) -> None:
        stats_in.append(sample.payload.to_bytes())

    def on_reply(reply: zenoh.Reply) -> None:
        if reply.ok is not None:
            on_model(reply.ok)

    frame_sub = session.declare_subscriber(topics.frame(cfg.watch), on_frame)
    model_sub = session.declare_subscriber(topics.model(cfg.watch), on_model)
    stats_sub = session.declare_subscriber(topics.stats(cfg.watch), on_stats)
    # Declared after the subscribers: whoever sees the token also sees (is routed to) them.
    token = session.liveliness().declare_token(topics.alive(cfg.site or cfg.watch, f"decoder-{cfg.watch}"))
    last_query = -1e9

    def query_model() -> None:
        nonlocal last_query
        if time.monotonic() - last_query >= 0.5:
            last_query = time.monotonic()
            session.get(topics.model(cfg.watch), on_reply, timeout=2.0)

    dec = StreamDecoder()
    models: dict[int, ModelPacket] = {}
    decoded = lost = rejected = no_model = degraded = 0
    frame_bytes = model_bytes_total = 0
    last_seq: dict[int, int] = {}
    epochs: list[int] = []
    latencies: collections.deque[float] = collections.deque(maxlen=100_000)
    decode_ms: collections.deque[float] = collections.deque(maxlen=10_000)
    points_last = 0
    t_first = t_last = 0.0
    received: list[tuple[int, int, float, np.ndarray]] = []  # for --poses-out
    raw_per_frame = 0
    # (epoch, seq) -> (frame index, capture time) of the newest rebuilt frames, for the quality
    # figures of the stats topic; figures of frames not rebuilt yet wait a little (`quality_wait`).
    rebuilt: collections.OrderedDict[tuple[int, int], tuple[int, float]] = collections.OrderedDict()
    quality_wait: collections.deque[tuple[int, int, float, float]] = collections.deque(maxlen=8)
    quality: dict[tuple[int, int], tuple[float, float]] = {}

    def state(final: bool = False) -> dict[str, Any]:
        span = t_last - t_first
        total = frame_bytes + model_bytes_total
        lat = list(latencies)
        return {
            "service": "decoder",
            "running": not final,
            "site": cfg.watch,
            "watching": cfg.watch,
            "watcher": cfg.site,
            "frames_decoded": decoded,
            "fps": round((decoded - 1) / span, 3) if decoded > 1 and span > 0 else None,
            "mbit_s": round(total * 8 / span / 1e6, 4) if decoded > 1 and span > 0 else None,
            "ratio": round(raw_per_frame * decoded / total, 1) if decoded and total else None,
            "latency_ms_p50": rounded(percentile(lat, 50)),
            "latency_ms_p95": rounded(percentile(lat, 95)),
            "frames_lost": lost,
            "frames_no_model": no_model + len(held),
            "frames_degraded": degraded,
            "frame_bytes": frame_bytes,
            "model_bytes": model_bytes_total,
            "points_last": points_last,
            "decode_ms_median": rounded(percentile(list(decode_ms), 50)),
            "rrd": sink.path,
            "epochs": len(epochs),
            "epoch_ids": list(epochs),
            "rejected": rejected,
            "queue_overflow": overflow[0],
            "kernels_compiled_live": jit.new_specializations(kernels0),
            "quality_frames": len(quality),
            "d1_psnr_db_median": rounded(percentile([q[0] for q in quality.values()], 50)),
            "y_psnr_db_median": rounded(percentile([q[1] for q in quality.values()], 50)),
        }

    def reject(what: str, e: Exception) -> None:
        nonlocal rejected
        rejected += 1
        if rejected <= 10 or rejected % 100 == 0:
            log.warning("rejected a %s packet (%d so far): %s", what, rejected, e)

    def drain(queue: collections.deque[bytes], cls: type[M], what: str) -> Iterator[tuple[bytes, M]]:
        """Pop and decode the queued packets, oldest first; a corrupt one is rejected and skipped."""
        while queue:
            data = queue.popleft()
            try:
                msg = decode_as(data, cls)
            except ProtocolError as e:
                reject(what, e)
                continue
            yield data, msg

    try:
        query_model()
        log.info("watching %s (rerun: %s)", cfg.watch, cfg.rerun)
        while not runner.should_stop():
            wake.wait(0.2)
            wake.clear()
            for data, m in drain(models_in, ModelPacket, "model"):
                if m.epoch not in models:
                    models[m.epoch] = m
                    frames_in.extendleft(reversed(held))  # retry the held frames first, in order
                    held.clear()
                    model_bytes_total += len(data)
                    log.info("model of epoch %d: %d links, %d points", m.epoch, len(m.links), len(m.colors))
            for data, fp in drain(frames_in, FramePacket, "frame"):
                if dec.epoch != fp.epoch:
                    model = models.get(fp.epoch)
                    if model is None:  # hold it: the model may be a moment behind on another topic
                        if len(held) == held.maxlen:
                            no_model += 1
                        held.append(data)
                        query_model()
                        continue
                    dec.set_model(model)
                    raw_per_frame = model.raw_bytes_per_frame
                    if fp.epoch not in epochs:
                        epochs.append(fp.epoch)
                    log.info("decoding epoch %d", fp.epoch)
                assert dec.model is not None
                if len(fp.poses) != len(dec.model.links):
                    reject("frame", ValueError(f"{len(fp.poses)} poses for {len(dec.model.links)} links"))
                    continue
                prev = last_seq.get(fp.epoch)
                log.debug("frame epoch %d seq %d, %d bytes", fp.epoch, fp.seq, len(data))
                if prev is not None and fp.seq > prev + 1:
                    lost += fp.seq - prev - 1
                last_seq[fp.epoch] = fp.seq if prev is None else max(prev, fp.seq)
                t0 = time.perf_counter()
                try:
                    pts, col = dec.decode(fp)
                except (ValueError, KeyError, IndexError) as e:  # a valid packet the model cannot use
                    reject("frame", e)
                    continue
                decode_ms.append(1e3 * (time.perf_counter() - t0))
                if cfg.poses_out is not None and len(received) < 1_000_000:
                    received.append((fp.epoch, fp.seq, fp.capture_time_s, fp.poses))
                latency_ms = 1e3 * (time.time() - fp.capture_time_s)
                latencies.append(latency_ms)
                if fp.flags & FrameFlags.DEGRADED:
                    degraded += 1
                sink.log_frame(
                    decoded,
                    fp.capture_time_s,
                    pts,
                    col,
                    skeleton_strips(dec.model, fp.poses),
                    len(data),
                    latency_ms,
                    fp.residual_level,
                )
                decoded += 1
                frame_bytes += len(data)
                points_last = len(pts)
                t_last = time.monotonic()
                if decoded == 1:
                    t_first = t_last
                rebuilt[(fp.epoch, fp.seq)] = (decoded - 1, fp.capture_time_s)
                if len(rebuilt) > 512:
                    rebuilt.popitem(last=False)
                if cfg.max_frames and decoded >= cfg.max_frames:
                    runner.stop.set()
                    break
            for _, st in drain(stats_in, StatsMessage, "stats"):
                v = st.values
                if {"quality_epoch", "quality_seq", "d1_psnr_db", "y_psnr_db"} <= v.keys():
                    key = (int(v["quality_epoch"]), int(v["quality_seq"]))
                    if key not in quality and len(quality) < 100_000:
                        quality_wait.append((*key, v["d1_psnr_db"], v["y_psnr_db"]))
            for _ in range(len(quality_wait)):
                q_epoch, q_seq, d1, y = quality_wait.popleft()
                where = rebuilt.get((q_epoch, q_seq))
                if where is None:
                    quality_wait.append((q_epoch, q_seq, d1, y))  # not rebuilt yet (or never: falls off)
                elif (q_epoch, q_seq) not in quality:
                    quality[(q_epoch, q_seq)] = (d1, y)
                    sink.log_quality(where[0], where[1], d1, y)
            summary.maybe_write(state)
    finally:
        frame_sub.undeclare()
        model_sub.undeclare()
        stats_sub.undeclare()
        token.undeclare()
        session.close()
        sink.close()
    final = state(final=True)
    summary.write(final)
    if cfg.poses_out is not None:
        _write_poses(cfg.poses_out, received, log)
    print(
        f"decoder {cfg.watch}: {decoded} frames at {final['fps']} fps, {final['mbit_s']} Mbit/s, "
        f"ratio {final['ratio']}, latency p50 {final['latency_ms_p50']} / p95 {final['latency_ms_p95']} ms, "
        f"{lost} lost, {rejected} rejected",
        file=sys.stderr,
    )
    return 0


def _write_poses(path: Path, received: list[tuple[int, int, float, np.ndarray]], log: logging.Logger) -> None:
    """--poses-out: (N,) epoch, seq and capture time, and (N, L, 4, 4) float32 poses of each frame."""
    try:
        arrays = {
            "epoch": np.array([r[0] for r in received], np.int64),
            "seq": np.array([r[1] for r in received], np.int64),
            "capture_time_s": np.array([r[2] for r in received], np.float64),
            "poses": np.array([r[3] for r in received], np.float32).reshape(len(received), -1, 4, 4),
        }
        np.savez(path, **arrays)
    except (OSError, ValueError) as e:  # ValueError: epochs of skeletons with different link counts
        log.warning("cannot write --poses-out %s: %s", path, e)
