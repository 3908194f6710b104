"""`skelcomp encoder`: a site's live compressor, from cluster frames to model and frame packets.

Threads: zenoh callbacks only append the raw payload to a bounded deque (the newest few time steps'
worth; older ones fall off) and set an event.  The main thread does everything else:

1. decode the queued :class:`protocol.CaptureFrame` s into a :class:`services.live.assembler.StepAssembler`;
2. take the *newest* closed time step (complete: every cluster reported; or incomplete: the step
   timeout passed, or a newer step is complete) and drop every older one (``steps_dropped``): latency
   beats completeness, and nothing ever queues behind a slow tracker;
3. fuse it with the rig's calibration (learnt from the replay's ``ti/<site>/rig`` queryable) and
   track it with :class:`services.stream.StreamEncoder`'s tracker;
4. hand the tracked frame to the packing worker (:mod:`services.live.packer`, a child process: residual
   grids, map codecs, packet bytes) and go on with the next step; the worker's reader thread
   publishes each packet as it comes back. Without the worker (``--no-pipeline``, or after it
   died) the frame is packed and published here.

The model is built from the time step of the capture frame the rig's initial skeleton describes
(frame 0): the tracker can only start from a pose it knows.  An encoder that starts late waits for
the next such step, counting ``steps_waiting``. When the replay loops back, the tracker starts over
from that pose at that frame of the new loop (steps before it count as waiting; the model stays
the one built from frame 0): no frame is ever tracked from a pose that belongs to another frame.
Each encoder process uses a new epoch (milliseconds of the wall clock, mod 2^32), so a restarted
encoder's frames never mix with a previous model; re-initializing on a loop keeps the epoch when the
model is the same bytes.  The model is put on ``ti/<site>/skc/model`` and answered to queries there.

ControlMessages on ``ti/<site>/skc/control``: ``set_residual_level``, ``set_live`` (off: steps are
taken and discarded, ``steps_paused``), ``request_model`` (re-put the model).  A StatsMessage goes to
``ti/<site>/skc/stats`` about once a second.
"""

from __future__ import annotations

import argparse
import collections
import logging
import math
import struct
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from protocol import ControlMessage, ProtocolError, RigInfo, StatsMessage, decode, encode
from services import args
from services.args import DEFAULT_ROUTER, Subcommands, add_common
from services.live import topics
from services.live.assembler import ClusterShare, StepAssembler, materialize, part_of
from services.live.packer import Packed, PackJob, PackWorker
from services.runtime import (
    Runner,
    SummaryFile,
    median,
    open_session,
    percentile,
    rounded,
    setup_logging,
)
from services.stream import CompressConfig, StreamEncoder
from skelcomp_core import jit
from skelcomp_core.camera import Camera, FusedCloud, Fuser, Intrinsics
from skelcomp_core.skeleton import Link, Skeleton

U32 = 2**32


@dataclass(frozen=True)
class EncoderConfig:
    site: str
    connect: tuple[str, ...] = (DEFAULT_ROUTER,)
    residuals: float = 100.0
    step_timeout_ms: float = 60.0
    input_stride: int = 4
    model_stride: int = 2
    stats_period_s: float = 1.0
    shm: bool = True
    pipeline: bool = True  # pack frames in a worker process while the next one is tracked
    duration_s: float = 0.0
    summary: Path | None = None


def add_parser(sub: Subcommands) -> None:
    p = sub.add_parser(
        "encoder",
        help="track and compress a site's live cluster frames into model/frame packets",
        description=(
            "Subscribe to ti/SITE/capture/*, assemble time steps (newest first, stale ones dropped), "
            "fuse, track and encode them, and publish the model (also as a queryable) and one frame "
            "packet per encoded step on ti/SITE/skc/."
        ),
    )
    p.add_argument("--site", required=True, help="site whose capture to encode")
    p.add_argument(
        "--residuals", type=args.level, default=100.0, help="residual level in percent, 0-100 (default 100)"
    )
    p.add_argument(
        "--step-timeout-ms",
        type=args.positive_float,
        default=60.0,
        help="close an incomplete time step this long after its first cluster arrived (default 60)",
    )
    p.add_argument(
        "--input-stride", type=args.positive_int, default=4, help="pixel stride of tracked input (4)"
    )
    p.add_argument("--model-stride", type=args.positive_int, default=2, help="pixel stride of the model (2)")
    p.add_argument(
        "--stats-period", type=args.positive_float, default=1.0, help="seconds between stats messages (1)"
    )
    p.add_argument(
        "--no-pipeline",
        action="store_true",
        help="pack each frame (residual grids, map codecs) in this process after tracking it, instead "
        "of in a worker process while the next frame is tracked (uses one core instead of two)",
    )
    add_common(p)
    p.set_defaults(func=_cmd)


def _cmd(a: argparse.Namespace) -> int:
    topics.check_name("site", a.site)
    cfg = EncoderConfig(
        site=a.site,
        connect=tuple(a.connect or [DEFAULT_ROUTER]),
        residuals=a.residuals,
        step_timeout_ms=a.step_timeout_ms,
        input_stride=a.input_stride,
        model_stride=a.model_stride,
        stats_period_s=a.stats_period,
        shm=not a.no_shm,
        pipeline=not a.no_pipeline,
        duration_s=a.duration,
        summary=a.summary,
    )
    return run(cfg, setup_logging("encoder", a.log_level))


#: More time steps than this since the last tracked one, and the tracker starts over at the model
#: frame rather than track on from a pose that far back (measured offline: every 3rd frame is still
#: followed, every 4th loses the person).
MAX_TRACK_GAP = 4
#: Steps the assembler holds (~15 MB each for a 10-cluster VGA rig): enough for the tracker to
#: catch up, every CATCH_UP_STRIDE-th step, on the steps that arrived while it built its model.
STEPS_KEPT = 8
CATCH_UP_STRIDE = 2
#: How often the packing worker measures a rebuilt frame against its input (D1 / Y PSNR, ~50 ms).
QUALITY_PERIOD_S = 1.0


# --------------------------------------------------------------------------------------------------
# The service
# --------------------------------------------------------------------------------------------------


def _skeleton(rig: RigInfo) -> Skeleton:
    return Skeleton(
        tuple(
            Link(lk.name, lk.parent, np.asarray(lk.joint_m), np.asarray(lk.axis), lk.length_m, lk.radius_m)
            for lk in rig.skeleton
        )
    )


def _cameras(rig: RigInfo) -> list[Camera]:
    return [
        Camera(c.name, Intrinsics(c.fx, c.fy, c.cx, c.cy, c.width, c.height), np.asarray(c.T_world_camera))
        for c in rig.cameras
    ]


def _fetch_rig(session: zenoh.Session, site: str, runner: Runner, log: logging.Logger) -> RigInfo | None:
    """Query ti/<site>/rig until a valid RigInfo answers (None if asked to stop first)."""
    said = False
    while not runner.should_stop():
        for reply in session.get(topics.rig(site), timeout=1.0):
            if reply.ok is None:
                continue
            try:
                msg = decode(reply.ok.payload.to_bytes())
            except ProtocolError as e:
                log.warning("rejected a rig reply: %s", e)
                continue
            if isinstance(msg, RigInfo):
                return msg
        if not said:
            log.info("waiting for the rig of site %s on %s", site, topics.rig(site))
            said = True
        runner.wait(0.2)
    return None


class _Stats:
    """Per-stage timings and sizes of the encoded steps (bounded history for medians)."""

    KEYS = ("fuse_ms", "track_ms", "residual_ms", "pack_ms", "publish_ms", "step_ms", "latency_ms")

    def __init__(self) -> None:
        self.ms: dict[str, collections.deque[float]] = {k: collections.deque(maxlen=2000) for k in self.KEYS}
        self.bytes: collections.deque[int] = collections.deque(maxlen=2000)
        self.times: collections.deque[float] = collections.deque(maxlen=2000)

    def add(self, sizes: int, **ms: float) -> None:
        self.bytes.append(sizes)
        self.times.append(time.monotonic())
        for k, v in ms.items():
            self.ms[k].append(v)

    def recent_fps(self, window_s: float) -> float:
        now = time.monotonic()
        n = sum(1 for t in self.times if now - t <= window_s)
        return n / window_s


def run(cfg: EncoderConfig, log: logging.Logger) -> int:
    runner = Runner(cfg.duration_s)
    summary = SummaryFile(cfg.summary)
    # The compiled kernels are loaded (or, on a machine's first run, compiled) before the encoder
    # shows up anywhere: no frame waits for them.
    t_warm = time.perf_counter()
    jit.warm_up()
    kernels0 = jit.specializations()  # anything compiled after this was compiled on the live path
    log.info("kernels ready in %.1f s", time.perf_counter() - t_warm)
    # The kernels release the GIL, but fusing and tracking still run Python between them; a short
    # switch interval lets the zenoh callback threads get the GIL promptly for their (tiny) enqueue.
    sys.setswitchinterval(0.001)
    session = open_session(
        topics.zenoh_config("client", connect=cfg.connect, shm=cfg.shm), runner, log, ", ".join(cfg.connect)
    )
    if session is None:  # stopped while waiting for the router
        summary.write(
            {
                "service": "encoder",
                "running": False,
                "site": cfg.site,
                "frames_encoded": 0,
                "steps_dropped": 0,
            }
            | {"steps_incomplete": 0, "missing_cluster_counts": {}, "fps": None}
        )
        return 0
    wake = threading.Event()
    # (key, capture tag, packet) of the newest messages.
    box: list[collections.deque[tuple[str, bytes | None, bytes]]] = [collections.deque(maxlen=64)]
    controls: collections.deque[bytes] = collections.deque(maxlen=64)
    received = [0]

    # The frame the model is built from must survive a burst that overflows the box, or a start
    # waits a whole loop of the capture: its messages get a box of their own. Until the rig says
    # which frame that is, it is taken to be frame 0 (what the replay's rigs say).
    prio: list[Any] = [struct.pack("<I", 0), collections.deque(maxlen=64)]  # [its tag's frame, box]

    def on_capture(sample: zenoh.Sample) -> None:
        att = sample.attachment
        tag = None if att is None else att.to_bytes()
        q = prio[1] if tag is not None and tag[12:] == prio[0] else box[0]
        # Copied here (~0.2 ms a cluster): a payload of the replay's shared memory kept past its
        # callback was seen to block the encoder's later to_bytes() for good (zenoh 1.10).
        q.append((str(sample.key_expr), tag, sample.payload.to_bytes()))
        received[0] += 1
        wake.set()

    def on_control(sample: zenoh.Sample) -> None:
        controls.append(sample.payload.to_bytes())
        wake.set()

    model_bytes: list[bytes] = []  # [current model packet], read by the queryable's callback

    def on_model_query(q: zenoh.Query) -> None:
        if model_bytes:
            q.reply(topics.model(cfg.site), model_bytes[0])

    ctl_sub = session.declare_subscriber(topics.control(cfg.site), on_control)
    model_q = session.declare_queryable(topics.model(cfg.site), on_model_query)
    model_pub = session.declare_publisher(topics.model(cfg.site))
    # Frames BLOCK (a few KB each; DROP lost the frames right behind the 0.7 MB model packet in
    # the same queue), the cameras' side DROPs; a blocked put only delays the newest-step logic.
    frame_pub = session.declare_publisher(
        topics.frame(cfg.site), congestion_control=zenoh.CongestionControl.BLOCK, express=True
    )
    stats_pub = session.declare_publisher(
        topics.stats(cfg.site), congestion_control=zenoh.CongestionControl.DROP
    )

    # Packed frames come back from the worker on its reader thread: published there at once, then
    # handed to the main thread for the books.
    done: collections.deque[tuple[Packed, float, float, float, float]] = collections.deque()
    failed: collections.deque[tuple[int, str]] = collections.deque()

    def on_packed(p: Packed) -> None:
        t = time.perf_counter()
        frame_pub.put(p.data)
        t2 = time.perf_counter()
        done.append((p, 1e3 * (t2 - t), t2, time.monotonic(), time.time()))
        wake.set()

    def on_pack_error(seq_: int, why: str) -> None:
        failed.append((seq_, why))
        wake.set()

    worker = PackWorker(on_packed, on_pack_error, log) if cfg.pipeline else None
    if worker is not None and not worker.wait_ready(60.0, runner.should_stop):
        if not runner.should_stop():
            log.warning("the packing worker did not start; packing in the encoder process")
        worker.close(timeout_s=1.0)
        worker = None
    # Live only now, kernels loaded here and in the worker: the cameras' frames (a replay starts
    # with frame 0 once someone subscribes), then the token.
    sub = session.declare_subscriber(topics.capture_all(cfg.site), on_capture)
    token = session.liveliness().declare_token(topics.alive(cfg.site, "encoder"))

    epoch = int(time.time() * 1000) % U32
    level = cfg.residuals
    live = True
    enc: StreamEncoder | None = None
    waiting_logged = False
    last_frame = -1
    last_tracked_step = 0  # the publisher's step number of the last tracked time step
    gaps = 0  # restarts because too many steps passed since the last tracked one
    steps_sparse = 0  # steps skipped because most of their clusters had not arrived
    share = ClusterShare()
    seq = 0
    frames_encoded = steps_incomplete = steps_waiting = steps_paused = rejected = capture_loops = 0
    epochs: list[int] = []
    missing: dict[str, int] = {}
    stats = _Stats()
    stats_seq = 0
    frames_failed = 0
    packed_by_worker = 0
    next_stats = time.monotonic() + cfg.stats_period_s
    raw_bytes = 0
    assembler: StepAssembler | None = None
    t_first = t_last = 0.0
    init_s: list[float] = []
    dense0: FusedCloud | None = None  # the model frame's fused cloud, from the last start
    # (epoch, seq, D1 PSNR dB, Y PSNR dB, capture loop) of the frames the worker measured, newest last.
    quality: collections.deque[tuple[int, int, float, float, int]] = collections.deque(maxlen=2000)
    next_quality = 0.0
    publisher_restarts = 0
    restart = False  # the capture looped: start over from the model frame's pose

    def state(final: bool = False) -> dict[str, Any]:
        span = t_last - t_first
        med_bytes = median(list(stats.bytes))
        out: dict[str, Any] = {
            "service": "encoder",
            "running": not final,
            "site": cfg.site,
            "frames_encoded": frames_encoded,
            "steps_received": (assembler.taken + assembler.dropped) if assembler else 0,
            "publisher_restarts": assembler.restarts if assembler else 0,
            "steps_dropped": assembler.dropped if assembler else 0,
            "steps_incomplete": steps_incomplete,
            "steps_waiting": steps_waiting,
            "steps_paused": steps_paused,
            "capture_loops": capture_loops,
            "gap_restarts": gaps,
            "steps_sparse": steps_sparse,
            "missing_cluster_counts": dict(missing),
            "messages_received": received[0],
            "rejected": rejected + (assembler.rejected if assembler else 0),
            "frames_failed": frames_failed,
            "frames_packed_by_worker": packed_by_worker,
            "stale_messages": assembler.stale if assembler else 0,
            "fps": round((frames_encoded - 1) / span, 3) if frames_encoded > 1 and span > 0 else None,
            "bytes_per_frame_median": med_bytes,
            "ratio": round(raw_bytes / med_bytes, 1) if med_bytes and raw_bytes else None,
            "residual_level": level,
            "live": live,
            "epoch": epoch if epochs else None,
            "epochs": epochs,
            "init_s": [round(v, 3) for v in init_s],
            "quality_frames": len(quality),
            "d1_psnr_db_median": rounded(median([q[2] for q in quality])),
            "y_psnr_db_median": rounded(median([q[3] for q in quality])),
            "quality_by_loop": _by_loop(quality),
            "kernels_compiled_live": jit.new_specializations(kernels0),
        }
        for k in _Stats.KEYS:
            out[f"{k}_median"] = rounded(median(list(stats.ms[k])))
        out["latency_ms_p95"] = rounded(percentile(list(stats.ms["latency_ms"]), 95))
        return out

    def publish_model(reason: str) -> None:
        assert enc is not None
        data = encode(enc.model)
        model_bytes[:] = [data]
        model_pub.put(data)
        log.info(
            "model of epoch %d (%s): %d points, %d bytes", epoch, reason, len(enc.model.colors), len(data)
        )

    def publish_stats() -> None:
        nonlocal stats_seq
        s = state()
        vals = {
            "fps": stats.recent_fps(max(cfg.stats_period_s, 2.0)),
            "frames_encoded": float(frames_encoded),
            "steps_dropped": float(s["steps_dropped"]),
            "steps_incomplete": float(steps_incomplete),
            "queue_depth": float(
                len(box[0]) + (assembler.queued() if assembler else 0) + (worker.in_flight if worker else 0)
            ),
            "residual_level": float(level),
            "live": 1.0 if live else 0.0,
            "epoch": float(epoch),
            "rejected": float(s["rejected"]),
        }
        if s["bytes_per_frame_median"] is not None:
            vals["bytes_per_frame"] = float(s["bytes_per_frame_median"])
        if s["ratio"] is not None:
            vals["ratio"] = float(s["ratio"])
        for k in _Stats.KEYS:
            v = s[f"{k}_median"]
            if v is not None:
                vals[k] = float(v)
        if quality:  # the newest measured frame: the decoder plots it at that frame
            q_epoch, q_seq, d1, y, _ = quality[-1]
            vals |= {"quality_epoch": float(q_epoch), "quality_seq": float(q_seq)}
            vals |= {"d1_psnr_db": d1, "y_psnr_db": y}
        stats_pub.put(encode(StatsMessage(cfg.site, stats_seq, vals)))
        stats_seq += 1

    def record(size: int, t_done: float, capture_time_s: float, **ms: float) -> None:
        nonlocal frames_encoded, t_first, t_last
        frames_encoded += 1
        t_last = t_done
        if frames_encoded == 1:
            t_first = t_last
        stats.add(size, latency_ms=1e3 * (time.time() - capture_time_s), **ms)

    def drain() -> None:
        """Book the frames the worker packed (and published) since the last call."""
        nonlocal frames_failed, packed_by_worker
        while done:
            p, publish_ms, t_perf, t_done, wall = done.popleft()
            packed_by_worker += 1
            j = p.job
            if p.quality is not None and all(math.isfinite(v) for v in p.quality[1:]):
                quality.append((p.quality[0], j.seq, p.quality[1], p.quality[2], j.loop))
            record(
                len(p.data),
                t_done,
                j.capture_time_s + (time.time() - wall),  # latency as of the publish
                fuse_ms=j.fuse_ms,
                track_ms=j.track_ms,
                residual_ms=p.residual_ms,
                pack_ms=p.pack_ms,
                publish_ms=publish_ms,
                step_ms=1e3 * (t_perf - j.t_start),
            )
        while failed:
            seq_, why = failed.popleft()
            frames_failed += 1
            log.warning("frame %d was not packed (%d so far): %s", seq_, frames_failed, why)

    try:
        rig = _fetch_rig(session, cfg.site, runner, log)
        if rig is None:
            return _finish(cfg, summary, state, log, session, token, frames_encoded)
        cameras = _cameras(rig)
        fuser = Fuser(cameras)
        skel = _skeleton(rig)
        names = [c.name for c in cameras]
        assembler = StepAssembler(names, cfg.step_timeout_ms / 1e3, keep=STEPS_KEPT)
        shapes = {c.name: (c.intrinsics.height, c.intrinsics.width) for c in cameras}
        # Hold the assembler's STEPS_KEPT time steps of payloads (copies: zenoh's shared-memory pool
        # of the publisher is not pinned by them): the steps that arrive while the model is built
        # are there to catch up on.
        box[0] = collections.deque(box[0], maxlen=STEPS_KEPT * len(names))
        prio[1] = collections.deque(prio[1], maxlen=2 * len(names))
        prio[0] = struct.pack("<I", rig.skeleton_frame)  # the frame field of a capture tag
        raw_bytes = sum(c.intrinsics.width * c.intrinsics.height * 5 for c in cameras)
        log.info(
            "rig of %s: %d clusters at %.1f fps; waiting for frame %d",
            cfg.site,
            len(names),
            rig.fps,
            rig.skeleton_frame,
        )

        while not runner.should_stop():
            wake.wait(0.05)
            wake.clear()
            drain()
            now = time.monotonic()
            while prio[1] or box[0]:
                part = part_of(*(prio[1] or box[0]).popleft())
                if isinstance(part, ProtocolError):
                    rejected += 1
                    log.warning("rejected a capture packet (%d so far): %s", rejected, part)
                    continue
                assembler.add(part, now, rig.skeleton_frame)
            while controls:
                level, live, want_model = _apply_control(controls.popleft(), cfg.site, level, live, log)
                if enc is not None:
                    enc.level = level
                    if want_model:
                        publish_model("requested")
            if now >= next_stats:
                publish_stats()
                next_stats = now + cfg.stats_period_s
            summary.maybe_write(state)

            need_init = enc is None
            # The model frame's step is awaited (its clusters all in, or its timeout) whenever the
            # tracker must start there: to build the model, after a loop, or as a loop begins.
            loop_begins = (
                enc is not None and last_frame > rig.skeleton_frame and assembler.holds(rig.skeleton_frame)
            )
            behind = (last_tracked_step, MAX_TRACK_GAP, CATCH_UP_STRIDE)
            step = assembler.take(
                now,
                rig.skeleton_frame,
                wait_for_priority=need_init or restart or loop_begins,
                patient=need_init,
                catch_up=None if need_init or restart else behind,
            )
            if step is None:
                continue
            frames, bad = materialize(step, shapes)
            rejected += len(bad)
            for e in bad:
                log.warning("rejected a capture packet (%d so far): %s", rejected, e)
            if not frames:
                continue
            miss = tuple(n for n in names if n not in frames)
            if share.sparse(len(frames)) and enc is not None and not restart:
                # A step the timeout closed with most of its clusters still out (a stalled machine):
                # a fit to a small part of the body goes astray; the next step is better.
                steps_sparse += 1
                continue
            new_publisher, publisher_restarts = assembler.restarts != publisher_restarts, assembler.restarts
            if enc is not None and new_publisher:
                # Perhaps another capture: its model must come from its own model frame.
                log.info("the replay restarted: waiting for frame %d", rig.skeleton_frame)
                enc = None
                need_init = True
            elif enc is not None and step.frame < last_frame:
                capture_loops += 1
                log.info(
                    "the capture went back from frame %d to %d: tracking starts over at frame %d",
                    last_frame,
                    step.frame,
                    rig.skeleton_frame,
                )
                restart = True  # kept until done (a paused encoder restarts once it is live again)
            elif enc is not None and not restart and step.step - last_tracked_step > MAX_TRACK_GAP:
                # Too long since the last tracked step (a pause, a stalled machine, a slow start):
                # its pose no longer belongs near this frame, so start over at the model frame.
                gaps += 1
                log.info(
                    "%d steps since the last tracked one (> %d): tracking starts over at frame %d",
                    step.step - last_tracked_step,
                    MAX_TRACK_GAP,
                    rig.skeleton_frame,
                )
                restart = True
            last_frame = step.frame
            if not live:
                steps_paused += 1
                continue
            t_init = time.perf_counter()
            if need_init:
                if step.frame != rig.skeleton_frame or miss:
                    steps_waiting += 1
                    if not waiting_logged:
                        log.info(
                            "waiting for a complete step of frame %d to build the model", rig.skeleton_frame
                        )
                        waiting_logged = True
                    continue
                dense0 = fuser.fuse(
                    [frames[n].depth_mm for n in names],
                    [frames[n].color_rgb for n in names],
                    cfg.model_stride,
                    normals=True,
                )
            elif restart:
                # After a loop the tracker starts over at the model frame, the one frame whose pose
                # it knows: no other frame may be tracked from that pose (the assembler hands out
                # that frame's step first; its clusters wait in a box of their own).
                if step.frame != rig.skeleton_frame:
                    steps_waiting += 1
                    continue
                assert enc is not None
                enc.tracker.restart()
                restart = False
            if need_init:
                restart = False
                assert dense0 is not None
                ccfg = CompressConfig(
                    level=level, input_stride=cfg.input_stride, model_stride=cfg.model_stride, site=cfg.site
                )
                new = StreamEncoder(
                    skel, dense0, raw_bytes_per_frame=raw_bytes, fps=rig.fps, cfg=ccfg, epoch=epoch
                )
                same = bool(model_bytes) and encode(new.model) == model_bytes[0]
                if model_bytes and not same:
                    epoch = (epoch + 1) % U32
                    new.set_epoch(epoch)
                enc = new
                t_built = time.perf_counter()
                if worker is not None:
                    worker.set_model(enc.model, ccfg)
                init_s.append(time.perf_counter() - t_init)
                log.info(
                    "model built in %.2f s (%.2f s of it the encoder, %.2f s handing it to the worker)",
                    init_s[-1], t_built - t_init, time.perf_counter() - t_built,
                )  # fmt: skip
                if not same:
                    seq = 0
                    epochs.append(epoch)
                    publish_model("new" if len(epochs) == 1 else "changed")
                waiting_logged = False
            if miss:
                steps_incomplete += 1
                for n in miss:
                    missing[n] = missing.get(n, 0) + 1
            assert enc is not None
            t0 = time.perf_counter()
            depths = [frames[n].depth_mm if n in frames else None for n in names]
            colors = [frames[n].color_rgb if n in frames else None for n in names]
            capture_time_s = next(iter(frames.values())).capture_time_s
            # The residual grids are sampled from a denser fuse than the tracker reads (+2 dB).
            dense_i = None
            if enc.level > 0:
                cloud, dense_i = fuser.fuse_pair(depths, colors, cfg.input_stride, enc.cfg.residual_stride)
            else:
                cloud = fuser.fuse(depths, colors, cfg.input_stride, normals=True)
            t1 = time.perf_counter()
            res = enc.tracker.track(cloud, miss)
            last_tracked_step = step.step
            t2 = time.perf_counter()
            src, labels = (cloud, res.labels) if dense_i is None else (dense_i, None)
            # About once a second the worker also measures the frame as the remote site rebuilds it.
            want_quality = t0 >= next_quality
            if want_quality:
                next_quality = t0 + QUALITY_PERIOD_S
            job = PackJob(
                seq, res.T_world_link, capture_time_s, enc.level, res.degraded, src.points_world,
                src.colors, labels, 1e3 * (t1 - t0), 1e3 * (t2 - t1), t0, want_quality, capture_loops,
            )  # fmt: skip
            if worker is None or not worker.alive or not worker.submit(job):
                fp, residual_ms = enc.pack(cloud, res, seq, capture_time_s, residual_cloud=dense_i)
                t3 = time.perf_counter()
                data = encode(fp)
                t4 = time.perf_counter()
                frame_pub.put(data)
                t5 = time.perf_counter()
                record(
                    len(data),
                    time.monotonic(),
                    capture_time_s,
                    fuse_ms=job.fuse_ms,
                    track_ms=job.track_ms,
                    residual_ms=residual_ms,
                    pack_ms=1e3 * (t4 - t3),
                    publish_ms=1e3 * (t5 - t4),
                    step_ms=1e3 * (t5 - t0),
                )
            log.debug("frame %d (step %d, capture frame %d) tracked", seq, step.step, step.frame)
            seq = (seq + 1) % U32
            if res.degraded:
                log.debug("frame %d degraded: %s", step.frame, res.reason)
    finally:
        if worker is not None:
            worker.close()  # publishes the frames it still holds
        drain()
        for ent in (sub, ctl_sub, model_q, model_pub, frame_pub, stats_pub):
            ent.undeclare()
    return _finish(cfg, summary, state, log, session, token, frames_encoded)


def _finish(
    cfg: EncoderConfig,
    summary: SummaryFile,
    state: Any,
    log: logging.Logger,
    session: zenoh.Session,
    token: zenoh.LivelinessToken,
    frames_encoded: int,
) -> int:
    token.undeclare()
    session.close()
    final = state(final=True)
    summary.write(final)
    print(
        f"encoder {cfg.site}: {frames_encoded} frames at {final['fps']} fps, "
        f"{final['steps_dropped']} steps dropped, {final['steps_incomplete']} incomplete, "
        f"step {final['step_ms_median']} ms median",
        file=sys.stderr,
    )
    return 0


def _by_loop(quality: collections.deque[tuple[int, int, float, float, int]]) -> list[dict[str, Any]]:
    """The measured frames' D1 PSNR per loop of the capture: frames, median and minimum (dB)."""
    loops: dict[int, list[float]] = {}
    for _, _, d1, _, loop in quality:
        loops.setdefault(loop, []).append(d1)
    return [
        {
            "loop": k,
            "frames": len(v),
            "d1_psnr_db_median": rounded(median(v)),
            "d1_psnr_db_min": rounded(min(v)),
        }
        for k, v in sorted(loops.items())
    ]


def _apply_control(
    data: bytes, site: str, level: float, live: bool, log: logging.Logger
) -> tuple[float, bool, bool]:
    """(residual level, live, model requested) after one control packet."""
    try:
        msg = decode(data)
    except ProtocolError as e:
        log.warning("rejected a control packet: %s", e)
        return level, live, False
    if not isinstance(msg, ControlMessage) or msg.site not in ("", site):
        return level, live, False
    log.info("control: %s %s", msg.command, msg.value)
    if msg.command == "set_residual_level" and isinstance(msg.value, float):
        return msg.value, live, False
    if msg.command == "set_live" and isinstance(msg.value, bool):
        return level, msg.value, False
    return level, live, msg.command == "request_model"
