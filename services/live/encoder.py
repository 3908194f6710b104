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
(frame 0): the tracker can only start from a pose it knows. That skeleton is `--skeleton PATH`, else
the one the rig carries (the site's choice, `skelcomp replay --skeleton`), else it is estimated from
that step's images (`--init-method`: 2-D keypoints triangulated, `skelcomp_core.track.keypoints`,
about a second; or a template fitted to the fused cloud, `skelcomp_core.track.init`, a few
seconds), and with ``--init-frames`` > 1 from the next steps' too (skelcomp_core/track/refine.py),
once per replay: later loops reuse it.  An encoder that starts late waits for
the next such step, counting ``steps_waiting``. When the replay loops back, the tracker starts over
from that pose at that frame of the new loop (steps before it count as waiting; the model stays
the one built from frame 0): no frame is ever tracked from a pose that belongs to another frame.
When the tracker loses the person (``--reinit-after``: for that long, 10% more of each frame's points
explained by no link than the model's own frame left unexplained; skelcomp_core/track/loss.py), the
skeleton is estimated again on the current frame, in the background as at the start, and a new
model built there starts a new epoch (``reinits``), whatever skeleton the stream began from.
Each encoder process uses a new epoch (milliseconds of the wall clock, mod 2^32), so a restarted
encoder's frames never mix with a previous model; re-initializing on a loop keeps the epoch when the
model is the same bytes.  The model is put on ``ti/<site>/skc/model`` and answered to queries there.

ControlMessages on ``ti/<site>/skc/control`` (and from other sites, rate-limited and without
``set_live``, on ``.../control/remote/<site>``: controls.py): ``set_residual_level``, ``set_live``
(off: steps are taken and discarded, ``steps_paused``), ``request_model`` (re-put the model, and
make the next frame a keyframe), ``request_keyframe`` (a receiver missed a frame of a delta chain:
the next frame is a keyframe). By default a keyframe goes out every ``KEYFRAME_EVERY`` frames (a
second) and delta frames between them (services/stream.py; ``--keyframe-every 1``: every frame a
keyframe, as before 2026-12-25).
A StatsMessage goes to ``ti/<site>/skc/stats`` about once a second.
"""

from __future__ import annotations

import argparse
import collections
import functools
import logging
import math
import struct
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from protocol import (
    CaptureFrame,
    ControlMessage,
    FrameFlags,
    ProtocolError,
    RigInfo,
    StatsMessage,
    decode,
    encode,
)
from services import args, pose2d
from services.args import DEFAULT_ROUTER, Subcommands, add_common
from services.errors import ServiceError
from services.live import controls, topics
from services.live.adapt import AdaptConfig, EncoderAdaptation, feedback_all
from services.live.assembler import ClusterShare, Step, StepAssembler, materialize, part_of
from services.live.packer import Packed, PackJob, PackWorker
from services.runtime import (
    Runner,
    Service,
    median,
    percentile,
    rounded,
    setup_logging,
)
from services.stream import CompressConfig, StreamEncoder
from skelcomp_core.camera import Camera, FusedCloud, Fuser, Intrinsics
from skelcomp_core.skeleton import Link, Skeleton
from skelcomp_core.track.articp import Tracker, TrackResult
from skelcomp_core.track.config import TrackerConfig
from skelcomp_core.track.init import InitError, InitResult
from skelcomp_core.track.loss import LossConfig, LossMonitor
from skelcomp_core.track.refine import EVERY, FRAMES, refined
from skelcomp_core.track.refine import TRACKER as REFINE_TRACKER

U32 = 2**32


#: A model of a given skeleton is built in the background too, and by default not waited for: the
#: bridge keeps the steps that come meanwhile, and the stream's first frame is a step after the
#: model's. Waited for (this long, if it is done by then), the model's own step is the first frame,
#: but the main thread takes no step meanwhile: a 2 s build on a loaded host, or a 0.4 s wait, the
#: worker's 0.15 s and the first frame on a quiet one, let the steps right after the model frame
#: fall out of the 12-step inbox, and the tracker waited for the replay's next loop (10 s).
BUILD_WAIT_S = 0.0

#: More time steps than this since the last tracked one, and the tracker starts over at the model
#: frame rather than track on from a pose that far back (measured offline: every 3rd frame is still
#: followed, every 4th loses the person).
MAX_TRACK_GAP = 4

#: After such a gap, how long the model frame is waited for before the skeleton is estimated again
#: on the current step (a new epoch): longer than a short replayed loop, whose model is kept; a
#: live camera, which never shows the model frame again, is found again a few seconds on.
GAP_WAIT_S = 3.0

#: A keyframe every this many frames, delta frames between (a second at 15 fps). Against every
#: frame a keyframe, on three captures: 32% fewer bits at level 100 for 0.55-0.70 dB of
#: render-PSNR, 0.5-1.1 dB above the intra levels at equal bits (docs/compression.md).
KEYFRAME_EVERY = 15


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
    adapt: bool = True  # lower the residual level while the receivers report a congested link
    adapt_tail_ms: float | None = None  # ...and while their tail latency is this far up (None: off)
    duration_s: float = 0.0
    summary: Path | None = None
    skeleton: Path | None = None  # the initial skeleton; None: the rig's, else estimated
    init_method: str = "auto"  # how it is estimated (services.pose2d.METHODS)
    init_frames: int = FRAMES  # the median of this many frames' estimates, init_every apart (1: one)
    init_every: int = EVERY
    reinit_after_s: float = 1.0  # the person lost this long: estimate the skeleton again (0: never)
    gap_wait_s: float = GAP_WAIT_S  # after a gap, the model frame not back this long: estimate again
    build_wait_s: float = BUILD_WAIT_S
    keyframe_every: int = KEYFRAME_EVERY  # inter-frame residuals (CompressConfig); 1: every frame a keyframe
    hold_depth: int = 8
    hold_color: int = 16
    # Denoised clouds (TrackerConfig.denoise) track better but cost 5-7 ms a frame: two sites on
    # this 2-core machine then encoded 12.3-13.5 fps instead of 14.5-14.7 (docs/tracking.md).
    denoise: bool = False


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
    p.add_argument(
        "--skeleton",
        type=Path,
        default=None,
        metavar="PATH",
        help="the initial skeleton (JSON, as `skelcomp init --out` writes); default: the one the rig "
        "carries, else estimated from the model frame's data (about 3 s, once; the steps that arrive "
        "meanwhile are kept small and tracked after it)",
    )
    p.add_argument("--init-method", choices=pose2d.METHODS, default="auto", help=pose2d.METHOD_HELP)
    p.add_argument(
        "--init-frames",
        type=args.positive_int,
        default=FRAMES,
        metavar="K",
        help=f"an estimated skeleton is the median of K frames' estimates, --init-every apart, each "
        f"carried back to the model frame by the tracked motion, as `skelcomp init` makes it; 1: the "
        f"model frame's alone ({FRAMES})",
    )
    p.add_argument(
        "--init-every",
        type=args.positive_int,
        default=EVERY,
        metavar="S",
        help=f"frames between them ({EVERY})",
    )
    p.add_argument(
        "--reinit-after",
        type=args.nonneg_float,
        default=1.0,
        metavar="SECONDS",
        help="when the tracker has lost the person this long (10%% more of a frame's points explained "
        "by no link than the model's own frame left unexplained), estimate the skeleton again on "
        "the current frame and start a new epoch from it, which the decoders follow, whatever "
        "skeleton the stream started from; 0: never (default 1)",
    )
    p.add_argument(
        "--gap-wait",
        type=args.nonneg_float,
        default=GAP_WAIT_S,
        metavar="SECONDS",
        help=f"after a gap in the stream (more than {MAX_TRACK_GAP} steps not tracked: a pause, a stalled "
        "machine) the tracker starts over at the model frame, the one frame whose pose it knows; when "
        "that frame has not come round again within SECONDS (a replay's loop brings it back, a live "
        "camera never does) and is not due within SECONDS more, estimate the skeleton on the current "
        "step instead and start a new epoch from it, as --reinit-after does (with --reinit-after 0, "
        "wait for the model frame) "
        f"(default {GAP_WAIT_S:g})",
    )
    p.add_argument(
        "--build-wait-ms",
        type=args.nonneg_float,
        default=1e3 * BUILD_WAIT_S,
        metavar="MS",
        help="a given skeleton's model is built in the background while the steps that arrive are "
        "kept small and tracked after it; waited for up to MS, and done by then, its own step is the "
        "stream's first frame instead, but no step is taken meanwhile (default 0: not waited for)",
    )
    p.add_argument(
        "--no-adapt",
        action="store_true",
        help="keep the residual level whatever the receivers report (see services/live/adapt.py)",
    )
    p.add_argument(
        "--denoise",
        action="store_true",
        help="track denoised clouds, each point on its neighbours' plane: better fits, 5-7 ms a frame "
        "more (off by default: two sites on 2 cores then fall below 15 fps; docs/tracking.md)",
    )
    p.add_argument(
        "--adapt-tail-ms",
        type=args.positive_float,
        default=None,
        metavar="MS",
        help="also lower the level whenever one second's tail latency (its second-latest frame) is MS "
        "above the usual: for lossy links, where frames wait behind resent segments and smaller "
        "frames wait less often; costs residual detail (on 40 ms + 1%% loss, 120 met the latency "
        "target at 10%% detail, and also trimmed a clean link to 80%%). Default: off",
    )
    args.add_inter_flags(p, KEYFRAME_EVERY)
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
        adapt=not a.no_adapt,
        adapt_tail_ms=a.adapt_tail_ms,
        duration_s=a.duration,
        summary=a.summary,
        skeleton=a.skeleton,
        init_method=a.init_method,
        init_frames=a.init_frames,
        init_every=a.init_every,
        reinit_after_s=a.reinit_after,
        gap_wait_s=a.gap_wait,
        build_wait_s=a.build_wait_ms / 1e3,
        keyframe_every=a.keyframe_every,
        denoise=a.denoise,
        hold_depth=a.hold_depth,
        hold_color=a.hold_color,
    )
    return Encoder(cfg, setup_logging("encoder", a.log_level)).run()


#: Steps the assembler holds (~15 MB each for a 10-cluster VGA rig): enough for the tracker to
#: catch up, every CATCH_UP_STRIDE-th step, on the steps that arrived while it built its model.
STEPS_KEPT = 12
CATCH_UP_STRIDE = 2
#: An estimate over several frames (--init-frames) waits at most this long for the bridge's next step.
REFINE_WAIT_S = 2.0
#: How often the packing worker measures a rebuilt frame against its input (D1 / Y PSNR, ~50 ms).
QUALITY_PERIOD_S = 1.0


# --------------------------------------------------------------------------------------------------
# The service
# --------------------------------------------------------------------------------------------------


def _skeleton(rig: RigInfo) -> Skeleton | None:
    if not rig.skeleton:
        return None  # the site gives none (protocol version 5)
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


@dataclass
class EncoderCounts:
    """What the encoder counts (its summary's keys of the same names)."""

    frames_encoded: int = 0
    steps_incomplete: int = 0  # encoded without some of their clusters
    steps_waiting: int = 0  # not the model frame's step while the tracker must start there
    steps_paused: int = 0  # taken and discarded while not live
    steps_sparse: int = 0  # skipped: most of their clusters had not arrived
    capture_loops: int = 0
    gap_restarts: int = 0  # restarts because too many steps passed since the last tracked one
    gap_reinits: int = 0  # of those, the ones whose model frame did not come back: estimated again
    rejected: int = 0  # capture packets that did not decode or fit the rig
    init_failures: int = 0  # model frames on which no skeleton could be estimated (no person)
    steps_bridged: int = 0  # of those kept, the ones tracked to catch up (every CATCH_UP_STRIDE-th)
    steps_kept: int = 0  # taken while the model was built or caught up on: the bridge's, never encoded
    init_retries: int = 0  # estimates done again: no steps had been kept from their frame on
    reinits: int = 0  # skeletons estimated again because the tracker had lost the person
    init_frames_used: int = 0  # the last estimated skeleton is the median of this many frames' estimates
    frames_failed: int = 0  # frames the packing worker could not pack
    frames_packed_by_worker: int = 0
    delta_frames: int = 0  # of the frames encoded, the delta frames (--keyframe-every > 1)
    keyframe_requests: int = 0  # request_keyframe controls received (a receiver missed a frame)
    missing_cluster_counts: dict[str, int] = field(default_factory=dict)
    t_first: float = 0.0  # monotonic seconds of the first and the last encoded frame
    t_last: float = 0.0


Message = tuple[str, bytes | None, bytes]  # (key, capture tag, packet) of a capture message


class _Inbox:
    """What the zenoh callbacks hand the main thread; they only enqueue and wake it."""

    def __init__(self) -> None:
        self.wake = threading.Event()
        # Sized for the rig by `fit`, before the encoder subscribes to the cameras: a replay starts
        # once someone subscribes, and its first steps came while the rig was still being fetched
        # (when it subscribed first, a box of 6 steps lost the steps after frame 0; docs/live.md,
        # "A slow start").
        self.captures: collections.deque[Message] = collections.deque(maxlen=0)
        # The frame the model is built from must survive a burst that overflows the box, or a start
        # waits a whole loop of the capture: its messages get a box of their own. Until the rig says
        # which frame that is, it is taken to be frame 0 (what the replay's rigs say).
        self.model_tag = struct.pack("<I", 0)  # the frame field of that frame's capture tags
        self.model_frame: collections.deque[Message] = collections.deque(maxlen=64)
        self.received = 0

    def on_capture(self, sample: zenoh.Sample) -> None:
        att = sample.attachment
        tag = None if att is None else att.to_bytes()
        q = self.model_frame if tag is not None and tag[12:] == self.model_tag else self.captures
        # Copied here (~0.2 ms a cluster): a payload of the replay's shared memory kept past its
        # callback was seen to block the encoder's later to_bytes() for good (zenoh 1.10).
        q.append((str(sample.key_expr), tag, sample.payload.to_bytes()))
        self.received += 1
        self.wake.set()

    def fit(self, clusters: int, model_frame: int) -> None:
        """Size the boxes for the rig. They hold the assembler's STEPS_KEPT time steps of payloads
        (copies: zenoh's shared-memory pool of the publisher is not pinned by them): the steps that
        arrive while the model is built are there to catch up on."""
        self.captures = collections.deque(self.captures, maxlen=STEPS_KEPT * clusters)
        self.model_frame = collections.deque(self.model_frame, maxlen=2 * clusters)
        self.model_tag = struct.pack("<I", model_frame)

    def pop(self) -> Message | None:
        """The oldest queued capture message, the model frame's first."""
        box = self.model_frame or self.captures
        return box.popleft() if box else None


@dataclass(frozen=True)
class _Rig:
    """What the encoder learnt from the replay's rig, and the assembler of its clusters."""

    info: RigInfo
    skeleton: Skeleton | None  # None: the rig carries none
    cameras: list[Camera]
    fuser: Fuser
    names: list[str]
    shapes: dict[str, tuple[int, int]]  # (height, width) of each cluster's images
    raw_bytes: int  # of one time step's raw depth and colour
    assembler: StepAssembler

    @staticmethod
    def learn(info: RigInfo, step_timeout_s: float) -> _Rig:
        cameras = _cameras(info)
        names = [c.name for c in cameras]
        return _Rig(
            info,
            _skeleton(info),
            cameras,
            Fuser(cameras),
            names,
            {c.name: (c.intrinsics.height, c.intrinsics.width) for c in cameras},
            sum(c.intrinsics.width * c.intrinsics.height * 5 for c in cameras),
            StepAssembler(names, step_timeout_s, keep=STEPS_KEPT),
        )

    @property
    def model_frame(self) -> int:
        return self.info.skeleton_frame


def _model_cloud(rig: _Rig, frames: dict[str, CaptureFrame], stride: int) -> FusedCloud:
    """The model step's fused cloud, at the model's stride, with normals."""
    depths: list[Any] = [frames[n].depth_mm for n in rig.names]
    colors: list[Any] = [frames[n].color_rgb for n in rig.names]
    return rig.fuser.fuse(depths, colors, stride, normals=True)


Kept = tuple[int, int, FusedCloud, tuple[str, ...]]  # a bridge's step: (step, frame, cloud, missing)


class _Estimate:
    """A skeleton estimated from a model step in a background thread (`pose2d.estimate`: about a
    second by keypoints, a few by geometry), and the bridge the encoder keeps meanwhile: each later
    step, fused small for the tracker, as (step, frame, cloud, missing clusters). With a `given`
    skeleton the thread builds its stream encoder instead (`build`, `make`; `result` stays None).

    With `frames` > 1 the thread goes on as `skelcomp init` does (track/refine.py): it tracks the
    model step's estimate along the bridge as the steps arrive, estimates the steps `every` frames
    apart that the encoder kept whole for it (`wants`, `keep`), and takes each link's median, carried
    back to the model frame. It stops at the last of them, when the bridge breaks (a loop or a gap
    clears it) or after REFINE_WAIT_S without a new step, with what it has."""

    def __init__(
        self,
        method: str,
        stride: int,
        make: Callable[[Skeleton, FusedCloud], StreamEncoder],
        given: Skeleton | None = None,
        frames: int = 1,
        every: int = EVERY,
    ) -> None:
        self.method, self.stride = method, stride
        self.make, self.given = make, given
        self.frames, self.every = frames, every
        self.built: StreamEncoder | None = None  # the stream encoder of the skeleton, once made
        self.t_built = 0.0  # perf_counter() when it was
        self.dense0: FusedCloud | None = None  # the model step's cloud
        self.frame = self.step = -1  # the model step's capture frame and publisher step number
        self.t_init = 0.0
        self.result: InitResult | BaseException | None = None
        self.bridge: list[Kept] = []
        self.dropped = 0  # steps that did not run on from the bridge (a loop, or a gap)
        self.looped = False  # the capture went back to an earlier frame meanwhile (a replay's loop)
        # The later steps to estimate: frame -> (colours, depths, cloud at the model stride).
        self.kept: dict[int, tuple[list[Any], list[Any], FusedCloud]] = {}
        self._grown = threading.Event()  # set when the bridge grows or breaks
        self._thread: threading.Thread | None = None

    def start(self, rig: _Rig, frames: dict[str, CaptureFrame], step: Step, t_init: float) -> None:
        self.frame, self.step, self.t_init = step.frame, step.step, t_init
        self.dense0 = _model_cloud(rig, frames, self.stride)
        # Copies: the step's buffers are reused while the thread reads them (a build alone needs none).
        want = self.given is None
        colors = [np.array(frames[n].color_rgb) for n in rig.names] if want else []
        depths = [np.array(frames[n].depth_mm) for n in rig.names] if want else []
        self._thread = threading.Thread(
            target=self._run,
            args=(rig.cameras, colors, depths, self.dense0),
            name="skeleton-estimate",
            daemon=True,
        )
        self._thread.start()

    def wants(self, frame: int, miss: tuple[str, ...]) -> bool:
        """Is this bridged step (complete) one the estimate also wants whole?"""
        k = frame - self.frame
        return not miss and 0 < k <= (self.frames - 1) * self.every and k % self.every == 0

    def keep(self, rig: _Rig, frame: int, frames: dict[str, CaptureFrame]) -> None:
        """Keep a wanted step's images (copies) and its cloud at the model stride for the thread."""
        colors = [np.array(frames[n].color_rgb) for n in rig.names]
        depths = [np.array(frames[n].depth_mm) for n in rig.names]
        self.kept[frame] = (colors, depths, _model_cloud(rig, frames, self.stride))

    def _run(self, cameras: list[Camera], colors: list[Any], depths: list[Any], cloud: FusedCloud) -> None:
        try:
            if self.given is None:
                res = pose2d.estimate(cameras, colors, depths, cloud, self.method)
                self.result = self._refined(cameras, res, cloud) if self.frames > 1 else res
            else:
                self.build(self.given)
        except Exception as e:  # handed to the main thread, which logs or raises it
            self.result = e

    def _refined(self, cameras: list[Camera], first: InitResult, cloud: FusedCloud) -> InitResult:
        """`first` refined by the bridge's steps (see the class docstring)."""
        tracker = Tracker(first.skeleton, cloud, REFINE_TRACKER)
        estimates, poses = [first], [np.stack([lk.frame() for lk in first.skeleton.links])]
        last = self.frame + (self.frames - 1) * self.every
        k, seen = 0, self.bridge
        while self.bridge is seen:  # a broken bridge is a new list: the path from the model frame is gone
            self._grown.clear()
            if k == len(seen):
                if not self._grown.wait(REFINE_WAIT_S):
                    break  # no new step for that long
                continue
            _, frame, small, miss = seen[k]
            k += 1
            if frame > last:
                break
            res = tracker.track(small, miss)
            kept = self.kept.get(frame)
            if kept is not None and not res.degraded:
                try:
                    estimates.append(pose2d.estimate(cameras, kept[0], kept[1], kept[2], self.method))
                    poses.append(res.T_world_link)
                except InitError:
                    pass  # nobody in that frame: the others stand
            if frame >= last:
                break
        return refined(first, estimates, poses)

    def extend(self, kept: Kept) -> None:
        """The main thread's next bridged step (the thread, waiting for it, wakes)."""
        self.bridge.append(kept)
        self._grown.set()

    def break_bridge(self, looped: bool) -> None:
        """The steps do not run on from the bridge (a loop, when `looped`, or a gap): drop it, as a
        new list, so that the thread reading the old one sees it."""
        self.dropped += 1
        self.looped |= looped
        self.bridge = []
        self._grown.set()

    def build(self, skeleton: Skeleton) -> StreamEncoder:
        """The stream encoder of `skeleton` on the model step's cloud: in the thread for a given
        skeleton; after an estimate, in the main thread once it has taken it (a short replayed
        loop leaves an estimate little time to spare before it wraps)."""
        assert self.dense0 is not None
        self.built = self.make(skeleton, self.dense0)
        self.t_built = time.perf_counter()
        return self.built

    def wait(self, timeout_s: float) -> bool:
        """Wait up to `timeout_s` for the thread; True if it is done."""
        if self._thread is not None:
            self._thread.join(timeout_s)
        return self.done

    @property
    def done(self) -> bool:
        return self._thread is not None and not self._thread.is_alive()


class Encoder(Service):
    """A site's live encoder (see the module docstring): ``Encoder(cfg, log).run()`` -> exit code."""

    # The session's declarations, made by _declare_outputs and _go_live (the cameras' in run).
    ctl_subs: list[zenoh.Subscriber[None]]
    fb_sub: zenoh.Subscriber[None]
    model_q: zenoh.Queryable[None]
    model_pub: zenoh.Publisher
    frame_pub: zenoh.Publisher
    stats_pub: zenoh.Publisher

    def __init__(self, cfg: EncoderConfig, log: logging.Logger) -> None:
        super().__init__(cfg.duration_s, cfg.summary, log)
        self.cfg = cfg
        self.inbox = _Inbox()
        self.gate = controls.ControlGate(cfg.site, log=log)  # rate limits; set_live from this site only
        self.counts = EncoderCounts()
        self.stats = _Stats()
        self.share = ClusterShare()
        self.worker: PackWorker | None = None
        self.rig: _Rig | None = None
        self.capture_sub: zenoh.Subscriber[None] | None = None  # once the rig is known
        # Frames packed (and published) by the worker's reader thread, for the main thread's books.
        self.done: collections.deque[tuple[Packed, float, float, float, float]] = collections.deque()
        self.failed: collections.deque[tuple[int, str]] = collections.deque()
        # The stream: its model, epoch, residual level, and where the tracker is in the capture.
        self.enc: StreamEncoder | None = None
        self.model_bytes: bytes | None = None  # the current model packet, read by the queryable
        self.epoch = 0
        self.epochs: list[int] = []
        self.init_s: list[float] = []
        self.given = args.skeleton_file(cfg.skeleton)  # --skeleton
        if cfg.init_method == "keypoints" and not pose2d.available():
            if self.given is None:
                raise ServiceError("--init-method keypoints needs the pose model: run scripts/setup.sh")
            if cfg.reinit_after_s > 0:
                raise ServiceError(
                    "--init-method keypoints needs the pose model to estimate the skeleton again when the "
                    "person is lost: run scripts/setup.sh, or turn that off with --reinit-after 0"
                )
        self.estimated: Skeleton | None = None  # estimated from the current replay's model frame
        # Where the model is built: the rig's model frame, or (after an estimate failed there: no
        # person in view) the first complete step after it that showed one. None: the rig's.
        self.model_at: int | None = None
        self.anywhere = False  # the next complete step may build the model (an estimate failed)
        self.skeleton_source = "none yet"
        self.estimate: _Estimate | None = None  # a skeleton being estimated in the background
        # The tracker's loss of the person (`--reinit-after`; its frames set once the rig's fps is
        # known); after one, the skeleton is estimated whatever the stream started from.
        self.loss: LossMonitor | None = None
        self.reestimate = False
        self.init_confidence: float | None = None
        self.level = cfg.residuals  # the user's level: the adaptation's ceiling
        self.adapt = EncoderAdaptation(cfg.residuals, cfg.adapt, AdaptConfig(tail_rise_ms=cfg.adapt_tail_ms))
        self.live = True
        self.want_keyframe = False  # a receiver asked: the next frame packed is a keyframe
        self.seq = 0
        self.last_frame = -1
        self.last_tracked_step = 0  # the publisher's step number of the last tracked time step
        self.publisher_restarts = 0
        self.restart = False  # the capture looped: start over from the model frame's pose
        # The restart is after a gap, not a loop: since when (monotonic s) the model frame has been
        # waited for while live (None: not yet; `--gap-wait`).
        self.gap_restart = False
        self.gap_waiting_since: float | None = None
        self.waiting_logged = False
        self.next_stats = 0.0
        self.stats_seq = 0
        # (epoch, seq, D1 PSNR dB, Y PSNR dB, capture loop) of the frames the worker measured, newest last.
        self.quality: collections.deque[tuple[int, int, float, float, int]] = collections.deque(maxlen=2000)
        self.next_quality = 0.0

    # -- lifecycle -------------------------------------------------------------------------------

    def run(self) -> int:
        self._load_kernels()
        cfg = self.cfg
        session = self.open_client(cfg.connect, cfg.shm)
        if session is None:  # stopped while waiting for the router
            self.summary.write(
                {"service": "encoder", "running": False, "site": cfg.site, "frames_encoded": 0}
                | {"steps_dropped": 0, "steps_incomplete": 0, "missing_cluster_counts": {}, "fps": None}
            )
            return 0
        self.session = session
        self._declare_outputs()
        self._start_worker()
        self._go_live()
        try:
            info = _fetch_rig(session, cfg.site, self.runner, self.log)
            if info is not None:
                rig = self._learn_rig(info)
                # The cameras only now, the boxes sized for the rig (a replay starts with frame 0
                # once someone subscribes).
                self.capture_sub = session.declare_subscriber(
                    topics.capture_all(cfg.site), self.inbox.on_capture
                )
                while not self.runner.should_stop():
                    self._tick(rig)
        finally:
            self._close()
        return self._finish()

    def _load_kernels(self) -> None:
        # The compiled kernels are loaded (or, on a machine's first run, compiled) before the encoder
        # shows up anywhere: no frame waits for them.
        self.log.info("kernels ready in %.1f s", self.warm_up())
        # The kernels release the GIL, but fusing and tracking still run Python between them; a short
        # switch interval lets the zenoh callback threads get the GIL promptly for their (tiny) enqueue.
        sys.setswitchinterval(0.001)

    def _declare_outputs(self) -> None:
        s, site = self.session, self.cfg.site
        self.ctl_subs = self.gate.declare(s, self.inbox.wake)
        self.fb_sub = s.declare_subscriber(
            feedback_all(site), lambda x: self.adapt.on_feedback(str(x.key_expr), x.payload.to_bytes())
        )
        self.model_q = s.declare_queryable(topics.model(site), self._on_model_query)
        self.model_pub = s.declare_publisher(topics.model(site))
        # Frames DROP, so a queue that the site link cannot drain keeps the newest frames instead of
        # growing (under BLOCK a 5 s stall delivered 5 s-old frames after it). They go at DATA_HIGH,
        # a queue of their own: behind the 0.7 MB model packet in one queue, DROP lost them.
        self.frame_pub = s.declare_publisher(
            topics.frame(site),
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.DATA_HIGH,
            express=True,
        )
        self.stats_pub = s.declare_publisher(
            topics.stats(site), congestion_control=zenoh.CongestionControl.DROP
        )

    def _start_worker(self) -> None:
        """The packing worker (unless --no-pipeline), its kernels loaded; None if it did not start."""
        if not self.cfg.pipeline:
            return
        worker = PackWorker(self._on_packed, self._on_pack_error, self.log)
        if worker.wait_ready(60.0, self.runner.should_stop):
            self.worker = worker
            return
        if not self.runner.should_stop():
            self.log.warning("the packing worker did not start; packing in the encoder process")
        worker.close(timeout_s=1.0)

    def _go_live(self) -> None:
        # Live only now, kernels loaded here and in the worker: the token (the cameras are
        # subscribed to once the rig has come, in `run`).
        site = self.cfg.site
        self.token = self.session.liveliness().declare_token(topics.alive(site, "encoder"))
        self.epoch = int(time.time() * 1000) % U32
        self.next_stats = time.monotonic() + self.cfg.stats_period_s

    def _model_frame(self, rig: _Rig) -> int:
        """The frame the model is built from, and the tracker starts over at after a loop."""
        return rig.model_frame if self.model_at is None else self.model_at

    def _learn_rig(self, info: RigInfo) -> _Rig:
        rig = self.rig = _Rig.learn(info, self.cfg.step_timeout_ms / 1e3)
        if self.cfg.reinit_after_s > 0:
            self.loss = LossMonitor(LossConfig(frames=max(1, round(self.cfg.reinit_after_s * info.fps))))
        self.inbox.fit(len(rig.names), self._model_frame(rig))
        self.log.info(
            "rig of %s: %d clusters at %.1f fps; waiting for frame %d",
            self.cfg.site,
            len(rig.names),
            info.fps,
            self._model_frame(rig),
        )
        return rig

    def _close(self) -> None:
        if self.worker is not None:
            self.worker.close()  # publishes the frames it still holds
        self._book_packed()
        if self.capture_sub is not None:
            self.capture_sub.undeclare()
        for sub in self.ctl_subs:
            sub.undeclare()
        self.fb_sub.undeclare()
        self.model_q.undeclare()
        self.model_pub.undeclare()
        self.frame_pub.undeclare()
        self.stats_pub.undeclare()

    def _finish(self) -> int:
        self.token.undeclare()
        self.session.close()
        final = self.state(final=True)
        self.summary.write(final)
        print(
            f"encoder {self.cfg.site}: {self.counts.frames_encoded} frames at {final['fps']} fps, "
            f"{final['steps_dropped']} steps dropped, {final['steps_incomplete']} incomplete, "
            f"step {final['step_ms_median']} ms median",
            file=sys.stderr,
        )
        return 0

    # -- the main loop ---------------------------------------------------------------------------

    def _tick(self, rig: _Rig) -> None:
        """One pass: book packed frames, ingest messages, apply controls, stats, then one time step."""
        self.inbox.wake.wait(0.05)
        self.inbox.wake.clear()
        self._book_packed()
        now = time.monotonic()
        self._ingest(rig, now)
        self._apply_controls()
        if self.enc is not None:  # the user's level, lowered while the link is congested
            self.enc.level = self.adapt.level(now, self.level)
        if now >= self.next_stats:
            self._publish_stats()
            self.next_stats = now + self.cfg.stats_period_s
        self.summary.maybe_write(self.state)
        step = self._take(rig, now)
        if step is not None:
            self._handle(rig, step)

    def _ingest(self, rig: _Rig, now: float) -> None:
        while (msg := self.inbox.pop()) is not None:
            part = part_of(*msg)
            if isinstance(part, ProtocolError):
                self.counts.rejected += 1
                self.log.warning("rejected a capture packet (%d so far): %s", self.counts.rejected, part)
                continue
            rig.assembler.add(part, now, self._model_frame(rig))

    def _apply_controls(self) -> None:
        for packet in self.gate.drain():
            self.level, self.live, request = _apply_control(
                packet, self.cfg.site, self.level, self.live, self.log
            )
            if request is not None:
                # A receiver that asks for the model (it joined late) needs a keyframe after it too.
                self.want_keyframe = True
                self.counts.keyframe_requests += request == "request_keyframe"
            if self.enc is not None:
                self.enc.level = self.level
                if request == "request_model":
                    self._publish_model("requested")

    def _take(self, rig: _Rig, now: float) -> Step | None:
        # While a skeleton is estimated, the newest steps are taken as they come (the bridge).
        need_init = self.enc is None and self.estimate is None
        # The model frame's step is awaited (its clusters all in, or its timeout) whenever the
        # tracker must start there: to build the model, after a loop, or as a loop begins.
        loop_begins = (
            self.enc is not None
            and self.last_frame > self._model_frame(rig)
            and rig.assembler.holds(self._model_frame(rig))
        )
        behind = (self.last_tracked_step, MAX_TRACK_GAP, CATCH_UP_STRIDE)
        return rig.assembler.take(
            now,
            self._model_frame(rig),
            wait_for_priority=need_init or self.restart or loop_begins,
            patient=need_init,
            catch_up=None if need_init or self.restart else behind,
        )

    def _handle(self, rig: _Rig, step: Step) -> None:
        """A taken time step: skipped, waited past, the model built from it, or encoded."""
        frames = self._frames(rig, step)
        if not frames:
            return
        miss = tuple(n for n in rig.names if n not in frames)
        if self.share.sparse(len(frames)) and self.enc is not None and not self.restart:
            # A step the timeout closed with most of its clusters still out (a stalled machine):
            # a fit to a small part of the body goes astray; the next step is better.
            self.counts.steps_sparse += 1
            return
        need_init = self._follow(rig, step)
        self.last_frame = step.frame
        if not self.live:
            self.counts.steps_paused += 1
            return
        if self._ready(rig, step, frames, miss, need_init):
            self._encode(rig, step, frames, miss)

    def _frames(self, rig: _Rig, step: Step) -> dict[str, CaptureFrame]:
        """A step's cluster frames; the packets that do not fit the rig are counted and logged."""
        frames, bad = materialize(step, rig.shapes)
        self.counts.rejected += len(bad)
        for e in bad:
            self.log.warning("rejected a capture packet (%d so far): %s", self.counts.rejected, e)
        return frames

    def _follow(self, rig: _Rig, step: Step) -> bool:
        """Notice a restarted replay, a capture that looped back, or a long gap since the last
        tracked step; True if the model must be (re)built."""
        new_publisher = rig.assembler.restarts != self.publisher_restarts
        self.publisher_restarts = rig.assembler.restarts
        if self.enc is None:
            return True
        if new_publisher:
            # Perhaps another capture: its model (and skeleton) must come from its own model frame.
            self.log.info("the replay restarted: waiting for frame %d", self._model_frame(rig))
            self.enc = None
            self.estimated = self.estimate = None  # an estimate under way is for the old capture
            self.model_at, self.anywhere, self.reestimate = None, False, False
            return True
        if step.frame < self.last_frame:
            self.counts.capture_loops += 1
            self.log.info(
                "the capture went back from frame %d to %d: tracking starts over at frame %d",
                self.last_frame,
                step.frame,
                self._model_frame(rig),
            )
            self.restart = True  # kept until done (a paused encoder restarts once it is live again)
            self.gap_restart = False
        elif not self.restart and step.step - self.last_tracked_step > MAX_TRACK_GAP:
            # Too long since the last tracked step (a pause, a stalled machine, a slow start):
            # its pose no longer belongs near this frame, so start over at the model frame.
            self.counts.gap_restarts += 1
            self.log.info(
                "%d steps since the last tracked one (> %d): tracking starts over at frame %d",
                step.step - self.last_tracked_step,
                MAX_TRACK_GAP,
                self._model_frame(rig),
            )
            self.restart, self.gap_restart, self.gap_waiting_since = True, True, None
        return False

    def _ready(
        self, rig: _Rig, step: Step, frames: dict[str, CaptureFrame], miss: tuple[str, ...], need_init: bool
    ) -> bool:
        """Can this step be tracked? Builds the model from it, or starts the tracker over at it,
        when the tracker must start at the model frame; False while waiting for that frame."""
        t_init = time.perf_counter()
        if need_init and self.estimate is not None:
            self.counts.steps_kept += 1
            return self._bridge(rig, step, frames, miss)
        if need_init:
            if miss or (step.frame != self._model_frame(rig) and not self.anywhere):
                self.counts.steps_waiting += 1
                if not self.waiting_logged:
                    self.log.info(
                        "waiting for a complete step%s to build the model",
                        "" if self.anywhere else f" of frame {self._model_frame(rig)}",
                    )
                    self.waiting_logged = True
                return False
            # The model is built in the background (the skeleton estimated first, if there is none);
            # built soon, this step is the stream's first frame, else the bridge runs on from it.
            est = self._start_estimate(rig, frames, step, t_init)
            if est.given is None or not est.wait(self.cfg.build_wait_s):
                self.counts.steps_kept += 1  # the model's own step, not encoded: the bridge's start
                return False
            self.estimate = None
            if not self._estimated(rig, est):
                return False
            self._build_model(est)
            self._model_built_at(rig, step.frame)
        elif self.restart:
            # After a loop the tracker starts over at the model frame, the one frame whose pose
            # it knows: no other frame may be tracked from that pose (the assembler hands out
            # that frame's step first; its clusters wait in a box of their own).
            if step.frame != self._model_frame(rig):
                self.counts.steps_waiting += 1
                if self.gap_restart and self._waited_out_the_gap(rig, step):
                    self._estimate_again(rig, step, frames, miss)
                return False
            assert self.enc is not None
            self.enc.tracker.restart()
            self.restart = self.gap_restart = False
            if self.loss is not None:
                self.loss.restart()
        return True

    def _waited_out_the_gap(self, rig: _Rig, step: Step) -> bool:
        """After a gap, has the model frame been waited for (live) longer than --gap-wait, with
        re-initialization on, and is it not due within --gap-wait more (were the capture looping)?"""
        if self.loss is None:  # --reinit-after 0: never estimate again, wait for the model frame
            return False
        now = time.monotonic()
        if self.gap_waiting_since is None:
            self.gap_waiting_since = now
        if now - self.gap_waiting_since < self.cfg.gap_wait_s:
            return False
        # A replay's loop brings the model frame back this soon, if it loops: sooner than an estimate
        # would be done, keep the model and wait.
        due_s = ((self._model_frame(rig) - step.frame) % rig.info.frame_count) / rig.info.fps
        if due_s <= self.cfg.gap_wait_s:
            return False
        self.counts.gap_reinits += 1
        self.log.warning(
            "frame %d has not come round again %.1f s after the gap (a live camera never shows it "
            "again): estimating the skeleton again at frame %d (re-initialization after a gap %d)",
            self._model_frame(rig), now - self.gap_waiting_since, step.frame, self.counts.gap_reinits,
        )  # fmt: skip
        return True

    def _start_estimate(
        self, rig: _Rig, frames: dict[str, CaptureFrame], step: Step, t_init: float
    ) -> _Estimate:
        """Build the model from this (complete) step in the background, the skeleton estimated
        first where none is given; the bridge runs on from it (`_take`). The estimate is over
        --init-frames frames at the start; from this step alone after a loss (`_lost`), where the
        person must be found again at once: over several frames, a short replayed loop would wrap
        before the estimate ends, and its bridge with it."""
        cfg = self.cfg
        given = self._initial_skeleton(rig)
        count = 1 if self.reestimate or given is not None else cfg.init_frames
        make = functools.partial(
            StreamEncoder,
            raw_bytes_per_frame=rig.raw_bytes,
            fps=rig.info.fps,
            cfg=CompressConfig(
                level=self.level,
                input_stride=cfg.input_stride,
                model_stride=cfg.model_stride,
                keyframe_every=cfg.keyframe_every,
                hold_depth=cfg.hold_depth,
                hold_color=cfg.hold_color,
                site=cfg.site,
                tracker=live_tracker(cfg.denoise),
            ),
            epoch=self.epoch,
        )
        est = self.estimate = _Estimate(cfg.init_method, cfg.model_stride, make, given, count, cfg.init_every)
        est.start(rig, frames, step, t_init)
        self.last_tracked_step = step.step
        return est

    def _model_built_at(self, rig: _Rig, frame: int) -> None:
        if frame != self._model_frame(rig):  # built at a later step than the rig's frame
            self.model_at = frame
            self.inbox.fit(len(rig.names), frame)
            self.log.info("the model frame is now frame %d (loops start over there)", frame)
        self.anywhere = False

    def _bridge(self, rig: _Rig, step: Step, frames: dict[str, CaptureFrame], miss: tuple[str, ...]) -> bool:
        """A step taken while the model is built in the background (the skeleton estimated first
        where none is given; a given one's build alone took 2 s on a loaded host). Until it is
        done, each later step is fused at the tracker's stride and kept (the bridge: a few seconds
        of small clouds, not of camera frames). Once it is, the model is taken into use and the
        tracker catches up along the bridge (every CATCH_UP_STRIDE-th cloud), this step and the
        ones that arrive meanwhile included (`_extend`): a live camera, which never loops back to
        the model frame, is followed from there. True when this step is to be encoded (never: it
        is the bridge's)."""
        est = self.estimate
        assert est is not None
        if not est.done:
            prev = est.bridge[-1][1] if est.bridge else est.frame
            if not 0 < step.frame - prev <= MAX_TRACK_GAP:
                # The capture looped, or steps were lost: a bridge must run on from the model frame.
                if est.bridge or not est.dropped:
                    self.log.info(
                        "frame %d (step %d) after frame %d while the model is built: no path on "
                        "from the model frame; %d steps kept so far dropped",
                        step.frame, step.step, prev, len(est.bridge),
                    )  # fmt: skip
                est.break_bridge(looped=step.frame < prev)
                return False
            if est.wants(step.frame, miss):
                est.keep(rig, step.frame, frames)
            est.extend((step.step, step.frame, self._small_cloud(rig, frames), miss))
            # `_take` then hands out the held steps at most CATCH_UP_STRIDE apart from here on.
            self.last_tracked_step = step.step
            return False
        self.estimate = None
        pose2d.close()  # its graph's threads stop now: none are left to the process's exit
        if not self._estimated(rig, est):
            return False
        # The bridge must start near the model frame (after a loop, it starts over from it) and end
        # before this step; else it is no path from the model's pose to here.
        bridge = est.bridge
        if bridge and (bridge[0][1] - est.frame > MAX_TRACK_GAP or step.frame <= bridge[-1][1]):
            bridge = []
        if step.step - (bridge[-1][0] if bridge else est.step) > MAX_TRACK_GAP:
            self._no_path(rig, est, step)
            return False
        self._build_model(est)
        self._model_built_at(rig, est.frame)
        bridge.append((step.step, step.frame, self._small_cloud(rig, frames), miss))
        self._catch_up(rig, est, bridge)
        return False

    def _no_path(self, rig: _Rig, est: _Estimate, step: Step) -> None:
        """A finished estimate with no tracked path from its frame to this step."""
        if est.looped or est.given is not None:
            # The replay looped while the model was built (a capture shorter than the estimate),
            # or the steps right after a given skeleton's frame were lost (its pose is that
            # frame's alone: it cannot be built at a later one): build the model at the model
            # frame anyway, and the tracker starts there when the next loop comes to it, as after
            # any loop.
            self._build_model(est)
            self._model_built_at(rig, est.frame)
            self.restart = True
            self.log.info(
                "%s while the model was built: tracking starts at frame %d of the next loop",
                "the capture looped" if est.looped else "the steps after its frame were lost", est.frame,
            )  # fmt: skip
            return
        # The steps right after the model frame's were lost (while it was awaited, they were not
        # kept). Estimate again at the next complete step, and build the model there.
        self.counts.init_retries += 1
        self.estimated, self.anywhere = None, True
        self.log.info(
            "no steps kept from frame %d to frame %d: the skeleton is estimated again at the next "
            "complete step", est.frame, step.frame,
        )  # fmt: skip

    def _catch_up(self, rig: _Rig, est: _Estimate, bridge: list[Kept]) -> None:
        """Track the new model along the bridge, every CATCH_UP_STRIDE-th step and the last, the
        steps that arrive meanwhile joining it (`_extend`)."""
        assert self.enc is not None
        self.last_tracked_step, last_frame = est.step, est.frame
        k = 0
        while k < len(bridge):
            n, frame, cloud, m = bridge[k]
            if frame - last_frame >= CATCH_UP_STRIDE or k == len(bridge) - 1:
                self._extend(rig, bridge)  # before each fit: the inbox holds only STEPS_KEPT steps
                self.enc.tracker.track(cloud, m)
                self.last_tracked_step, last_frame = n, frame
                self.counts.steps_bridged += 1
            k += 1
        self.last_frame = last_frame
        self.log.info(
            "the tracker caught up on %d steps kept while the model was built",
            self.counts.steps_bridged,
        )

    def _small_cloud(self, rig: _Rig, frames: dict[str, CaptureFrame]) -> FusedCloud:
        """A step fused at the tracker's stride, with normals: what the tracker reads."""
        depths = [frames[n].depth_mm if n in frames else None for n in rig.names]
        colors = [frames[n].color_rgb if n in frames else None for n in rig.names]
        return rig.fuser.fuse(depths, colors, self.cfg.input_stride, normals=True)

    def _extend(self, rig: _Rig, bridge: list[Kept]) -> None:
        """The steps that arrived while the tracker caught up along the bridge join it, fused small.
        A long bridge (a slow estimate) takes long enough to track that the steps after it would
        fall out of the inbox, and the tracker, too far behind, start over at the next loop."""
        now = time.monotonic()
        self._ingest(rig, now)
        while True:
            last_step, last_frame = bridge[-1][0], bridge[-1][1]
            if rig.assembler.holds_before(last_frame):
                return  # the capture looped: that step is `_follow`'s, to start over from
            s = rig.assembler.take(now, None, catch_up=(last_step, MAX_TRACK_GAP, 1))
            if s is None:
                return
            self.counts.steps_kept += 1
            frames = self._frames(rig, s)
            if not frames or not 0 < s.frame - last_frame <= MAX_TRACK_GAP:
                return  # a loop or a gap ends the bridge (this step with it); the rest are `_follow`'s
            miss = tuple(n for n in rig.names if n not in frames)
            bridge.append((s.step, s.frame, self._small_cloud(rig, frames), miss))

    def _estimated(self, rig: _Rig, est: _Estimate) -> bool:
        """Take a finished background thread's result: True with a given skeleton's stream encoder
        built, or with self.estimated set; False, counted and logged, when the estimate's frame
        showed no person (the next complete step tries again)."""
        res = est.result
        if isinstance(res, InitError):
            self.counts.init_failures += 1
            self.anywhere = True
            self.log.warning(
                "no skeleton from frame %d (%s); trying again at the next complete step", est.frame, res
            )
            return False
        if isinstance(res, BaseException):
            raise RuntimeError(f"building the model failed: {res}") from res
        if not isinstance(res, InitResult):
            assert est.built is not None  # a given skeleton's, built in the thread
            return True
        self.estimated, self.init_confidence = res.skeleton, res.confidence
        self.skeleton_source = "estimated"
        self.counts.init_frames_used = res.frames_used
        self.log.info(
            "skeleton estimated from frame %d in %.1f s by %s (a %.2f m person, confidence %.2f; the "
            "median of %d frames' estimates)", est.frame, time.perf_counter() - est.t_init, res.method,
            res.height_m, res.confidence, res.frames_used,
        )  # fmt: skip
        return True

    def _build_model(self, est: _Estimate) -> None:
        """Take the stream encoder built in the background from the model frame's step; a new
        epoch if its model differs from the last one sent."""
        if est.built is None:
            assert isinstance(est.result, InitResult)
            est.build(est.result.skeleton)
        new = est.built
        assert new is not None
        self.restart = False
        same = self.model_bytes is not None and encode(new.model) == self.model_bytes
        if self.model_bytes is not None and not same:
            self.epoch = (self.epoch + 1) % U32
            new.set_epoch(self.epoch)
        self.enc = new
        if self.loss is not None:
            self.loss.new_model(new.tracker.unexplained0)
        t_built = time.perf_counter()
        if self.worker is not None:
            self.worker.set_model(new.model, new.cfg)
        self.init_s.append(time.perf_counter() - est.t_init)
        self.log.info(
            "model built in %.2f s (%.2f s of it the encoder, %.2f s handing it to the worker)",
            self.init_s[-1], est.t_built - est.t_init, time.perf_counter() - t_built,
        )  # fmt: skip
        if not same:
            self.seq = 0
            self.epochs.append(self.epoch)
            self._publish_model("new" if len(self.epochs) == 1 else "changed")
        self.waiting_logged = False

    def _initial_skeleton(self, rig: _Rig) -> Skeleton | None:
        """--skeleton, else the rig's, else the one estimated from the model frame (kept for the
        replay's later loops); None while there is none yet (one is to be estimated)."""
        if self.given is not None and not self.reestimate:
            self.skeleton_source = "--skeleton"
            return self.given
        if rig.skeleton is not None and not self.reestimate:
            self.skeleton_source = "rig"
            return rig.skeleton
        if self.estimated is not None:
            self.skeleton_source = "estimated"
        return self.estimated

    def _encode(self, rig: _Rig, step: Step, frames: dict[str, CaptureFrame], miss: tuple[str, ...]) -> None:
        """Fuse and track one time step, then hand it to the packing worker (or pack it here)."""
        enc = self.enc
        assert enc is not None
        if miss:
            self.counts.steps_incomplete += 1
            for n in miss:
                self.counts.missing_cluster_counts[n] = self.counts.missing_cluster_counts.get(n, 0) + 1
        t0 = time.perf_counter()
        depths = [frames[n].depth_mm if n in frames else None for n in rig.names]
        colors = [frames[n].color_rgb if n in frames else None for n in rig.names]
        capture_time_s = next(iter(frames.values())).capture_time_s
        # The residual grids are sampled from a denser fuse than the tracker reads (+2 dB).
        dense_i = None
        if enc.level > 0:
            cloud, dense_i = rig.fuser.fuse_pair(
                depths, colors, self.cfg.input_stride, enc.cfg.residual_stride
            )
        else:
            cloud = rig.fuser.fuse(depths, colors, self.cfg.input_stride, normals=True)
        t1 = time.perf_counter()
        res = enc.tracker.track(cloud, miss)
        self.last_tracked_step = step.step
        t2 = time.perf_counter()
        src, labels = (cloud, res.labels) if dense_i is None else (dense_i, None)
        # About once a second the worker also measures the frame as the remote site rebuilds it.
        want_quality = t0 >= self.next_quality
        if want_quality:
            self.next_quality = t0 + QUALITY_PERIOD_S
        job = PackJob(
            self.seq, res.T_world_link, capture_time_s, enc.level, res.degraded, src.points_world,
            src.colors, labels, 1e3 * (t1 - t0), 1e3 * (t2 - t1), t0, want_quality, self.counts.capture_loops,
            self.want_keyframe,
        )  # fmt: skip
        self.want_keyframe = False
        if self.worker is None or not self.worker.alive or not self.worker.submit(job):
            self._pack_here(enc, cloud, res, job, dense_i)
        self.log.debug("frame %d (step %d, capture frame %d) tracked", self.seq, step.step, step.frame)
        self.seq = (self.seq + 1) % U32
        if res.degraded:
            self.log.debug("frame %d degraded: %s", step.frame, res.reason)
        if self.loss is not None and self.loss.update(res.unexplained):
            self._lost(rig, step, frames, miss)

    def _unexplained(self) -> float | None:
        """The last tracked frame's share of points no link explains (None before one)."""
        last = self.loss.last if self.loss is not None else float("nan")
        return last if math.isfinite(last) else None

    def _lost(self, rig: _Rig, step: Step, frames: dict[str, CaptureFrame], miss: tuple[str, ...]) -> None:
        """The tracker has lost the person: estimate the skeleton again, from this step if it is
        complete (else from the next complete one), build a new model from it (a new epoch, which
        the decoders follow) and track on from there."""
        assert self.loss is not None
        self.counts.reinits += 1
        self.log.warning(
            "tracking lost at frame %d: %.0f%% of the points explained by no link (%.0f%% when the "
            "model was built) for %d frames; estimating the skeleton again (re-initialization %d)",
            step.frame, 100 * self.loss.last, 100 * self.loss.baseline, self.loss.cfg.frames,
            self.counts.reinits,
        )  # fmt: skip
        self._estimate_again(rig, step, frames, miss)

    def _estimate_again(
        self, rig: _Rig, step: Step, frames: dict[str, CaptureFrame], miss: tuple[str, ...]
    ) -> None:
        """Estimate the skeleton again from this step if it is complete (else from the next complete
        one), build a new model from it (a new epoch, which the decoders follow) and track on from
        there: after a loss of the person, or a gap the model frame did not come back after."""
        self.enc = None
        self.restart = self.gap_restart = False
        self.estimated, self.reestimate, self.anywhere = None, True, True
        if not miss:
            self._start_estimate(rig, frames, step, time.perf_counter())

    def _pack_here(
        self,
        enc: StreamEncoder,
        cloud: FusedCloud,
        res: TrackResult,
        job: PackJob,
        dense_i: FusedCloud | None,
    ) -> None:
        """Pack and publish a tracked frame in this process (no packing worker)."""
        fp, residual_ms = enc.pack(
            cloud, res, job.seq, job.capture_time_s, residual_cloud=dense_i, keyframe=job.keyframe
        )
        self.counts.delta_frames += bool(fp.flags & FrameFlags.DELTA)
        t3 = time.perf_counter()
        data = encode(fp)
        t4 = time.perf_counter()
        self.frame_pub.put(data)
        t5 = time.perf_counter()
        self._record(
            len(data),
            time.monotonic(),
            job.capture_time_s,
            fuse_ms=job.fuse_ms,
            track_ms=job.track_ms,
            residual_ms=residual_ms,
            pack_ms=1e3 * (t4 - t3),
            publish_ms=1e3 * (t5 - t4),
            step_ms=1e3 * (t5 - job.t_start),
        )

    # -- publishing and books --------------------------------------------------------------------

    def _on_model_query(self, q: zenoh.Query) -> None:
        if self.model_bytes is not None:
            q.reply(topics.model(self.cfg.site), self.model_bytes)

    def _on_packed(self, p: Packed) -> None:
        """On the worker's reader thread: publish at once, then hand it to the main thread."""
        t = time.perf_counter()
        self.frame_pub.put(p.data)
        t2 = time.perf_counter()
        self.done.append((p, 1e3 * (t2 - t), t2, time.monotonic(), time.time()))
        self.inbox.wake.set()

    def _on_pack_error(self, seq: int, why: str) -> None:
        self.failed.append((seq, why))
        self.inbox.wake.set()

    def _publish_model(self, reason: str) -> None:
        assert self.enc is not None
        data = encode(self.enc.model)
        self.model_bytes = data
        self.model_pub.put(data)
        self.log.info(
            "model of epoch %d (%s): %d points, %d bytes",
            self.epoch,
            reason,
            len(self.enc.model.colors),
            len(data),
        )

    def _record(self, size: int, t_done: float, capture_time_s: float, **ms: float) -> None:
        c = self.counts
        c.frames_encoded += 1
        c.t_last = t_done
        if c.frames_encoded == 1:
            c.t_first = c.t_last
        self.stats.add(size, latency_ms=1e3 * (time.time() - capture_time_s), **ms)

    def _book_packed(self) -> None:
        """Book the frames the worker packed (and published) since the last call."""
        while self.done:
            p, publish_ms, t_perf, t_done, wall = self.done.popleft()
            self.counts.frames_packed_by_worker += 1
            self.counts.delta_frames += p.delta
            j = p.job
            if p.quality is not None and all(math.isfinite(v) for v in p.quality[1:]):
                self.quality.append((p.quality[0], j.seq, p.quality[1], p.quality[2], j.loop))
            self._record(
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
        while self.failed:
            seq, why = self.failed.popleft()
            self.counts.frames_failed += 1
            self.log.warning("frame %d was not packed (%d so far): %s", seq, self.counts.frames_failed, why)

    def _publish_stats(self) -> None:
        s = self.state()
        asm = self.rig.assembler if self.rig is not None else None
        queued = len(self.inbox.captures) + (asm.queued() if asm else 0)
        vals = {
            "fps": self.stats.recent_fps(max(self.cfg.stats_period_s, 2.0)),
            "frames_encoded": float(self.counts.frames_encoded),
            "steps_dropped": float(s["steps_dropped"]),
            "steps_incomplete": float(self.counts.steps_incomplete),
            "queue_depth": float(queued + (self.worker.in_flight if self.worker else 0)),
            "residual_level": float(self.enc.level if self.enc else self.level),
            "live": 1.0 if self.live else 0.0,
            "epoch": float(self.epoch),
            "rejected": float(s["rejected"]),
            "controls_dropped": float(s["controls_dropped"]),
        }
        if s["bytes_per_frame_median"] is not None:
            vals["bytes_per_frame"] = float(s["bytes_per_frame_median"])
        if s["ratio"] is not None:
            vals["ratio"] = float(s["ratio"])
        for k in _Stats.KEYS:
            v = s[f"{k}_median"]
            if v is not None:
                vals[k] = float(v)
        if self.quality:  # the newest measured frame: the decoder plots it at that frame
            q_epoch, q_seq, d1, y, _ = self.quality[-1]
            vals |= {"quality_epoch": float(q_epoch), "quality_seq": float(q_seq)}
            vals |= {"d1_psnr_db": d1, "y_psnr_db": y}
        self.stats_pub.put(encode(StatsMessage(self.cfg.site, self.stats_seq, vals)))
        self.stats_seq += 1

    def state(self, final: bool = False) -> dict[str, Any]:
        """The summary (the same keys running and final)."""
        c, asm = self.counts, self.rig.assembler if self.rig is not None else None
        span = c.t_last - c.t_first
        med_bytes = median(list(self.stats.bytes))
        raw_bytes = self.rig.raw_bytes if self.rig is not None else 0
        out: dict[str, Any] = {
            "service": "encoder",
            "running": not final,
            "site": self.cfg.site,
            "frames_encoded": c.frames_encoded,
            "steps_received": (asm.taken + asm.dropped) if asm else 0,
            "publisher_restarts": asm.restarts if asm else 0,
            "steps_dropped": asm.dropped if asm else 0,
            "steps_incomplete": c.steps_incomplete,
            "steps_waiting": c.steps_waiting,
            "steps_paused": c.steps_paused,
            "capture_loops": c.capture_loops,
            "gap_restarts": c.gap_restarts,
            "gap_reinits": c.gap_reinits,
            "steps_sparse": c.steps_sparse,
            "missing_cluster_counts": dict(c.missing_cluster_counts),
            "messages_received": self.inbox.received,
            "rejected": c.rejected + (asm.rejected if asm else 0),
            "frames_failed": c.frames_failed,
            "frames_packed_by_worker": c.frames_packed_by_worker,
            "delta_frames": c.delta_frames,
            "keyframe_requests": c.keyframe_requests,
            "stale_messages": asm.stale if asm else 0,
            "fps": round((c.frames_encoded - 1) / span, 3) if c.frames_encoded > 1 and span > 0 else None,
            "bytes_per_frame_median": med_bytes,
            "ratio": round(raw_bytes / med_bytes, 1) if med_bytes and raw_bytes else None,
            "residual_level": self.level,
            "live": self.live,
            "epoch": self.epoch if self.epochs else None,
            "epochs": self.epochs,
            "init_s": [round(v, 3) for v in self.init_s],
            "skeleton": self.skeleton_source,
            "init_confidence": rounded(self.init_confidence),
            "init_failures": c.init_failures,
            "steps_bridged": c.steps_bridged,
            "steps_kept": c.steps_kept,
            "init_retries": c.init_retries,
            "reinits": c.reinits,
            "init_frames_used": c.init_frames_used,
            "unexplained": rounded(self._unexplained(), 3),
            "model_frame": None if self.rig is None else self._model_frame(self.rig),
            "last_frame": self.last_frame,
            "quality_frames": len(self.quality),
            "d1_psnr_db_median": rounded(median([q[2] for q in self.quality])),
            "y_psnr_db_median": rounded(median([q[3] for q in self.quality])),
            "quality_by_loop": _by_loop(self.quality),
            "kernels_compiled_live": self.kernels_compiled_live(),
            "adapt": self.adapt.summary(),
            **self.gate.summary(),
        }
        for k in _Stats.KEYS:
            out[f"{k}_median"] = rounded(median(list(self.stats.ms[k])))
        out["latency_ms_p95"] = rounded(percentile(list(self.stats.ms["latency_ms"]), 95))
        return out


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


def live_tracker(denoise: bool) -> TrackerConfig:
    """The live encoder's tracker: the default one, with denoising only if asked for (`--denoise`)."""
    base = TrackerConfig()
    return replace(base, denoise=replace(base.denoise, enabled=denoise))


def _apply_control(
    data: bytes, site: str, level: float, live: bool, log: logging.Logger
) -> tuple[float, bool, str | None]:
    """(residual level, live, "request_model" / "request_keyframe" or None) after one control packet."""
    try:
        msg = decode(data)
    except ProtocolError as e:
        log.warning("rejected a control packet: %s", e)
        return level, live, None
    if not isinstance(msg, ControlMessage) or msg.site not in ("", site):
        return level, live, None
    # A receiver asks for a keyframe at most twice a second: worth a debug line, not an info one.
    (log.debug if msg.command == "request_keyframe" else log.info)("control: %s %s", msg.command, msg.value)
    if msg.command == "set_residual_level" and isinstance(msg.value, float):
        return msg.value, live, None
    if msg.command == "set_live" and isinstance(msg.value, bool):
        return level, msg.value, None
    return level, live, msg.command if msg.command in ("request_model", "request_keyframe") else None
