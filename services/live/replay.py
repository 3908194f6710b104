"""`skelcomp replay`: a capture played back as a live TI site's cameras.

Each cluster's depth + colour of a time step goes out as one :class:`protocol.CaptureFrame` on
``ti/<site>/capture/<cluster>``, with congestion control DROP (a slow receiver loses frames, the
cameras never stall), except capture frame 0, which encoders build their model from: it is sent
with BLOCK, so a burst of load cannot leave an encoder waiting a whole loop for it.  Time steps
are paced against the monotonic clock: step n is due at
``t0 + n / fps``; when the replay is a whole period or more late it skips the missed steps (counted
as ``late_frames``) instead of falling behind, so the capture's motion stays in real time. Only
frame 0's blocking puts move the schedule on instead (``held_s``): the steps right after the model
frame are the ones an encoder must follow on from it.

``capture_time_s`` of every message of a step is the wall clock (``time.time()``) when that step's
publication began: the other site's decoder, on the same machine (or an NTP-synced one), measures its
end-to-end latency against it.

The rig (cameras, calibration, the initial skeleton of frame 0) is served as a
:class:`protocol.RigInfo` on the queryable ``ti/<site>/rig``, so an encoder learns it whenever it
starts.  By default the replay waits (up to ``--wait`` seconds) until something subscribes to its
cluster topics, so the encoder sees frame 0, the frame the initial skeleton describes.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from protocol import CaptureFrame, LinkSpec, RigCamera, RigInfo, capture_tag, encode
from services.args import (
    DEFAULT_ROUTER,
    Subcommands,
    add_common,
    nonneg_float,
    positive_float,
    positive_int,
    skeleton_file,
)
from services.errors import ServiceError
from services.live import topics
from services.runtime import Service, SummaryFile, setup_logging
from skelcomp_core.capture import Capture
from skelcomp_core.skeleton import Skeleton

#: Time steps of raw frames the replay's shared-memory pool holds by default: the encoder keeps up
#: to five (its newest three, two of the model frame) and the router's queues a few more. A full
#: pool is not an error (zenoh then copies the messages through TCP), only slower.
SHM_POOL_STEPS = 8


#: Seconds of the capture read ahead into the page cache first, at start (`Capture.prefetch`).
PREFETCH_S = 3.0


@dataclass(frozen=True)
class ReplayConfig:
    capture: Path
    site: str
    connect: tuple[str, ...] = (DEFAULT_ROUTER,)
    loop: bool = False
    frames: int | None = None  # use only the first N frames of the capture
    fps: float | None = None  # pace at this rate instead of the capture's
    drop_cluster: str | None = None  # stop publishing this cluster ...
    drop_after: int = 0  # ... after this many published time steps
    wait_s: float = 10.0  # wait this long for a subscriber before starting (0 = do not wait)
    shm: bool = True
    shm_pool_mb: int | None = None  # the shared-memory pool; None: SHM_POOL_STEPS time steps' worth
    steps_out: Path | None = None  # write (step, frame, capture time) of every published step here
    duration_s: float = 0.0
    summary: Path | None = None
    skeleton: Path | None = None  # the site's initial skeleton, served in the rig; None: none


def add_parser(sub: Subcommands) -> None:
    p = sub.add_parser(
        "replay",
        help="publish a capture's cluster frames live, paced in real time",
        description=(
            "Publish every cluster's depth and colour frames of a capture on ti/SITE/capture/CLUSTER at "
            "the capture's frame rate, paced against a monotonic clock (late steps are skipped, never "
            "queued), and serve the rig (calibration, and the initial skeleton if --skeleton gives "
            "one) on ti/SITE/rig. The capture's truth/ is never read."
        ),
    )
    p.add_argument("capture", type=Path, help="capture directory")
    p.add_argument("--site", required=True, help="site name (the topic namespace ti/SITE/)")
    p.add_argument("--loop", action="store_true", help="start over after the last frame")
    p.add_argument("--frames", type=positive_int, default=None, help="replay only the first N frames")
    p.add_argument("--fps", type=positive_float, default=None, help="pace at FPS instead of the capture's")
    p.add_argument("--drop-cluster", default=None, metavar="NAME", help="stop publishing this cluster ...")
    p.add_argument(
        "--after", type=int, default=0, metavar="N", help="... after N published time steps (default 0)"
    )
    p.add_argument(
        "--wait",
        type=nonneg_float,
        default=10.0,
        metavar="SECONDS",
        help="wait up to SECONDS for a subscriber before the first frame (default 10; 0 = start at once)",
    )
    p.add_argument(
        "--shm-pool-mb",
        type=positive_int,
        default=None,
        metavar="MB",
        help=(
            f"shared-memory pool for the frames, MiB (default: {SHM_POOL_STEPS} time steps of the capture, "
            "at least 16; /dev/shm must hold it). Below a few time steps frames are copied through TCP"
        ),
    )
    p.add_argument(
        "--skeleton",
        type=Path,
        default=None,
        metavar="PATH",
        help="serve this initial skeleton of frame 0 in the rig (JSON, as `skelcomp init --out` writes); "
        "default: none, and the encoder estimates one",
    )
    p.add_argument(
        "--steps-out",
        type=Path,
        default=None,
        metavar="JSON",
        help="on exit, write every published time step's step number, capture frame and capture time "
        "here (what a benchmark needs to score the decoded frames against the capture)",
    )
    add_common(p)
    p.set_defaults(func=_cmd)


def _cmd(a: argparse.Namespace) -> int:
    topics.check_name("site", a.site)
    if a.after < 0:
        raise ServiceError(f"--after must be >= 0, got {a.after}")
    if a.drop_cluster is None and a.after:
        raise ServiceError("--after needs --drop-cluster")
    cfg = ReplayConfig(
        capture=a.capture,
        site=a.site,
        connect=tuple(a.connect or [DEFAULT_ROUTER]),
        loop=a.loop,
        frames=a.frames,
        fps=a.fps,
        drop_cluster=a.drop_cluster,
        drop_after=a.after,
        wait_s=a.wait,
        shm=not a.no_shm,
        shm_pool_mb=a.shm_pool_mb,
        steps_out=a.steps_out,
        duration_s=a.duration,
        summary=a.summary,
        skeleton=a.skeleton,
    )
    return Replay(cfg, setup_logging("replay", a.log_level)).run()


def rig_info(cap: Capture, site: str, skeleton: Skeleton | None = None) -> RigInfo:
    """The capture's cameras, and the site's initial skeleton of frame 0 if it gives one, as the
    protocol's RigInfo."""
    cams = tuple(
        RigCamera(
            c.name,
            c.intrinsics.fx,
            c.intrinsics.fy,
            c.intrinsics.cx,
            c.intrinsics.cy,
            c.intrinsics.width,
            c.intrinsics.height,
            c.T_world_camera,
        )
        for c in cap.cameras
    )
    links = tuple(
        LinkSpec(lk.name, lk.parent, lk.joint_m, lk.axis, lk.length_m, lk.radius_m)
        for lk in (skeleton.links if skeleton is not None else ())
    )
    return RigInfo(site, cap.fps, cap.frame_count, cams, links, 0)


def _matching(pub: zenoh.Publisher) -> bool:
    """Does anything subscribe to `pub`? (zenoh 1.10's stub types `matching_status` as a bool; it is
    an object, always truthy, whose `.matching` says.)"""
    status: Any = pub.matching_status
    return bool(status.matching)


def _shm_free_bytes(path: str = "/dev/shm") -> int | None:
    try:
        st = os.statvfs(path)
    except OSError:
        return None
    return st.f_bavail * st.f_frsize


def shm_pool_mb(asked: int | None, step_bytes: int, free_bytes: int | None, log: logging.Logger) -> int:
    """The replay's shared-memory pool in MiB: `asked`, or SHM_POOL_STEPS time steps (at least 16).

    /dev/shm is a tmpfs: a mapping larger than its free space can kill the process (SIGBUS) when
    the pages are touched, so an asked pool that does not fit in half of it is an error, and the
    default is cut to half of what is free, with a warning (never below zenoh's own 16 MiB)."""
    want = asked if asked is not None else max(16, -(-SHM_POOL_STEPS * step_bytes // (1 << 20)))
    if free_bytes is None or want << 20 <= free_bytes // 2:
        return want
    if asked is not None:
        raise ServiceError(
            f"--shm-pool-mb {asked}: /dev/shm has only {free_bytes >> 20} MiB free "
            "(give the container a larger --shm-size, or ask for less)"
        )
    cut = max(16, (free_bytes // 2) >> 20)
    log.warning(
        "/dev/shm has %d MiB free: a shared-memory pool of %d MiB instead of %d (frames beyond it go "
        "through TCP, slower; give the container a larger --shm-size)",
        free_bytes >> 20,
        cut,
        want,
    )
    return cut


@dataclass
class ReplayCounts:
    """What the replay counts (its summary's keys of the same names, mostly)."""

    frames_published: int = 0  # time steps
    late_frames: int = 0  # time steps skipped because the replay was a period or more late
    held_s: float = 0.0  # how far the schedule was moved on after frame 0's steps took too long
    bytes_out: int = 0
    rig_queries: int = 0
    t_first: float = 0.0  # monotonic seconds of the first and the last published step
    t_last: float = 0.0
    put_ms: list[float] = field(default_factory=list)  # a step's puts, the newest up to 1000


class Replay(Service):
    """A capture played back as a live site's cameras (see the module docstring):
    ``Replay(cfg, log).run()`` -> exit code."""

    queryable: zenoh.Queryable[None]  # made by _declare
    pubs: list[zenoh.Publisher]

    def __init__(self, cfg: ReplayConfig, log: logging.Logger) -> None:
        self.cfg = cfg
        self.cap = Capture(cfg.capture)
        self.names = self.cap.cluster_names
        for n in self.names:
            topics.check_name("cluster", n)
        if cfg.drop_cluster is not None and cfg.drop_cluster not in self.names:
            raise ServiceError(
                f"--drop-cluster {cfg.drop_cluster!r} is not a cluster of {cfg.capture} {self.names}"
            )
        cap = self.cap
        self.n_frames = cap.frame_count if cfg.frames is None else min(cfg.frames, cap.frame_count)
        self.fps = cfg.fps or cap.fps
        self.rig_bytes = encode(rig_info(cap, cfg.site, skeleton_file(cfg.skeleton)))
        super().__init__(cfg.duration_s, cfg.summary, log)
        self.raw = cap.raw_bytes_per_frame()
        self.counts = ReplayCounts()
        self.steps_log: dict[str, list[float]] = {"step": [], "frame": [], "capture_time_s": []}

    def run(self) -> int:
        # The capture read into the page cache in the background, its first seconds first, while
        # the router and a subscriber are awaited: from a cold cache, the first frames came late
        # (1-13 steps skipped) and the encoders' bridge from frame 0 could break.
        threading.Thread(target=self._prefetch, name="prefetch", daemon=True).start()
        session = self._open()
        if session is None:  # stopped while waiting for the router
            self.summary.write(
                {"service": "replay", "running": False, "site": self.cfg.site, "frames_published": 0}
                | {"achieved_fps": None, "mb_s": None, "late_frames": 0}
            )
            return 0
        self.session = session
        self._declare()
        try:
            self._wait_for_subscriber()
            self._stream()
        finally:
            for p in self.pubs:
                p.undeclare()
            self.queryable.undeclare()
            self.token.undeclare()
            session.close()
        return self._finish()

    def _prefetch(self) -> None:
        self.cap.prefetch(round(PREFETCH_S * self.fps))
        self.cap.prefetch(self.n_frames)

    def _open(self) -> zenoh.Session | None:
        cfg = self.cfg
        pool_bytes = None
        if cfg.shm:
            pool_mb = shm_pool_mb(cfg.shm_pool_mb, self.raw, _shm_free_bytes(), self.log)
            steps = (pool_mb << 20) / max(self.raw, 1)
            self.log.info("shared-memory pool of %d MiB (%.1f time steps)", pool_mb, steps)
            pool_bytes = pool_mb << 20
        return self.open_client(cfg.connect, cfg.shm, pool_bytes)

    def _declare(self) -> None:
        s, site = self.session, self.cfg.site
        self.token = s.liveliness().declare_token(topics.alive(site, "replay"))
        self.queryable = s.declare_queryable(topics.rig(site), self._on_rig_query)
        self.pubs = [
            s.declare_publisher(
                topics.capture(site, n), congestion_control=zenoh.CongestionControl.DROP, express=True
            )
            for n in self.names
        ]

    def _on_rig_query(self, q: zenoh.Query) -> None:
        q.reply(topics.rig(self.cfg.site), self.rig_bytes)
        self.counts.rig_queries += 1

    def _wait_for_subscriber(self) -> None:
        cfg = self.cfg
        if cfg.wait_s > 0:
            self.log.info(
                "waiting up to %.0f s for a subscriber of %s", cfg.wait_s, topics.capture_all(cfg.site)
            )
            t_wait = time.monotonic() + cfg.wait_s
            while not any(_matching(p) for p in self.pubs) and time.monotonic() < t_wait:
                if self.runner.wait(0.05):
                    break
        self.log.info(
            "replaying %d frames of %s at %.2f fps%s",
            self.n_frames,
            cfg.capture,
            self.fps,
            " (loop)" if cfg.loop else "",
        )

    def _stream(self) -> None:
        """Publish a time step every 1/fps s against the monotonic clock, skipping the late ones."""
        t0 = time.monotonic()
        tick = 0
        next_report = t0 + 10.0
        # Steps count on from the wall clock's milliseconds, so a restarted replay's steps are newer.
        step_base = time.time_ns() // 1_000_000
        while not self.runner.should_stop():
            due = t0 + tick / self.fps
            now = time.monotonic()
            if now < due:
                self.runner.wait(due - now)
                continue
            behind = int((now - due) * self.fps)
            if behind:  # a whole period or more late: skip ahead, never queue
                self.counts.late_frames += behind
                tick += behind
            if not self.cfg.loop and tick >= self.n_frames:
                break
            frame = tick % self.n_frames
            self._publish_step(frame, step_base + self.counts.frames_published)
            tick += 1
            late = time.monotonic() - (t0 + tick / self.fps)
            if frame == 0 and late > 0:
                # Frame 0's puts block (it is the encoders' model frame), and at the start they took
                # 250-350 ms: the steps due meanwhile were skipped, and an encoder, which follows on
                # from the model frame only within a few steps, waited for the next loop (docs/live.md,
                # "A slow start"). The steps after frame 0 are delayed instead.
                t0 += late
                self.counts.held_s += late
            self.summary.maybe_write(self.state)
            if self.counts.t_last >= next_report:
                st = self.state()
                self.log.info(
                    "%d steps, %s fps, %s MB/s, %d late",
                    self.counts.frames_published,
                    st["achieved_fps"],
                    st["mb_s"],
                    self.counts.late_frames,
                )
                next_report = self.counts.t_last + 10.0

    def _publish_step(self, frame: int, step: int) -> None:
        """Every cluster's images of capture frame `frame` as time step `step`."""
        c, cfg = self.counts, self.cfg
        images = self.cap.frame(frame)  # memory-mapped views, no copy
        stamp = time.time()
        t_pub = time.perf_counter()
        for k, (name, pub) in enumerate(zip(self.names, self.pubs, strict=True)):
            if cfg.drop_cluster == name and c.frames_published >= cfg.drop_after:
                continue
            msg = CaptureFrame(name, frame, step, stamp, images.depth_mm[k], images.color_rgb[k])
            data = encode(msg)
            if frame == 0:
                # Frame 0 is what encoders build their model from: never drop it under load.
                self.session.put(
                    topics.capture(cfg.site, name),
                    data,
                    attachment=capture_tag(msg),
                    congestion_control=zenoh.CongestionControl.BLOCK,
                    express=True,
                )
            else:
                pub.put(data, attachment=capture_tag(msg))
            c.bytes_out += len(data)
        c.put_ms.append(1e3 * (time.perf_counter() - t_pub))
        if len(c.put_ms) > 1000:
            del c.put_ms[:500]
        if cfg.steps_out is not None and len(self.steps_log["step"]) < 10_000_000:
            for key, v in (("step", step), ("frame", frame), ("capture_time_s", stamp)):
                self.steps_log[key].append(v)
        c.t_last = time.monotonic()
        if c.frames_published == 0:
            c.t_first = c.t_last
        c.frames_published += 1

    def _finish(self) -> int:
        final = self.state(final=True)
        self.summary.write(final)
        if self.cfg.steps_out is not None:
            SummaryFile(self.cfg.steps_out).write(self.steps_log)
        print(
            f"replay {self.cfg.site}: {self.counts.frames_published} time steps at {final['achieved_fps']} "
            f"fps (target {self.fps:g}), {final['mb_s']} MB/s, {self.counts.late_frames} late steps skipped",
            file=sys.stderr,
        )
        return 0

    def state(self, final: bool = False) -> dict[str, Any]:
        """The summary (the same keys running and final)."""
        c = self.counts
        span = c.t_last - c.t_first
        published = c.frames_published
        return {
            "service": "replay",
            "running": not final,
            "site": self.cfg.site,
            "capture": str(self.cfg.capture),
            "clusters": len(self.names),
            "fps_target": self.fps,
            "frames_published": published,
            "achieved_fps": round((published - 1) / span, 3) if published > 1 and span > 0 else None,
            "mb_s": round(c.bytes_out / span / 1e6, 2) if published > 1 and span > 0 else None,
            "late_frames": c.late_frames,
            "held_s": round(c.held_s, 3),
            "put_ms_median": round(sorted(c.put_ms)[len(c.put_ms) // 2], 3) if c.put_ms else None,
            "raw_bytes_per_frame": self.raw,
            "rig_queries": c.rig_queries,
        }
