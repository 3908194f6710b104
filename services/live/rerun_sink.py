"""The decoder's view of a stream: a Rerun recording (saved, sent to a viewer, or served to a web
viewer on 127.0.0.1), or nothing at all.

Layout: ``world/person``, one row per frame holding both the rebuilt cloud (Points3D, colours) and
the skeleton (LineStrips3D, one strip per link from its joint to its end), on the ``frame``
sequence timeline and the ``capture_time`` timestamp timeline; scalar plots ``plots/bytes``,
``plots/latency_ms``, ``plots/residual_level``, ``plots/points``, and ``plots/psnr_db/d1`` and
``plots/psnr_db/y`` where known.

A saved recording is written in parts of `part_s` seconds: PATH, then PATH's stem + ``.part2``,
``.part3``... (one recording id; ``rerun PATH-stem*.rrd`` opens them as one recording). Rerun's
file sink keeps an index entry in memory for every chunk it wrote, until its file is closed (about
5 MB a minute at 15 fps: measured in docs/benchmarks.md, Soak), so one file for a long session
grows the decoder without bound.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import socket
import subprocess
import time
import uuid
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import quote

import numpy as np

from protocol import ModelPacket
from services.args import parse_sink
from services.errors import ServiceError
from services.runtime import die_with_parent

if TYPE_CHECKING:
    import rerun.blueprint as rrb


def viewer_url(web_port: int, grpc_port: int) -> str:
    """The bundled web viewer's page, opened straight on the decoder's stream: the stream's URL
    percent-encoded (a bare '+' in a query is a space) and no welcome screen (it fetches the
    examples from the internet, and shows "Failed to load examples" until the stream arrives)."""
    stream = quote(f"rerun+http://127.0.0.1:{grpc_port}/proxy", safe="")
    return f"http://127.0.0.1:{web_port}/?url={stream}&hide_welcome_screen"


def _require_free_port(flag: str, port: int) -> None:
    """A taken viewer port is bad input (exit 2), not a crash the site should retry."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError as exc:
            raise ServiceError(f"{flag} {port}: 127.0.0.1:{port} is not free ({exc.strerror})") from None


PART_S = 120.0  # a saved recording's part length (about 360 MB of a full rig's frames)


def _trim_heap() -> None:
    """Give the C heap's free pages back to the system (glibc's malloc_trim; nothing elsewhere).
    The frames' point arrays pass through the heap between long-lived small allocations, and
    without this the freed space of a closed part stays mapped."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
        if libc is not None and hasattr(libc, "malloc_trim"):
            libc.malloc_trim(0)
    except OSError:
        pass


def part_path(path: str, k: int) -> str:
    """The k-th part (1-based) of the recording `path`: the first is `path` itself."""
    if k == 1:
        return path
    p = Path(path)
    return str(p.with_name(f"{p.stem}.part{k}{p.suffix}"))


class RerunSink:
    """The decoder's view: a Rerun recording, or nothing at all for ``none`` (a null sink)."""

    def __init__(
        self,
        spec: str,
        watch: str,
        web_port: int,
        grpc_port: int,
        log: logging.Logger,
        part_s: float = PART_S,
        clock: Any = time.monotonic,
    ) -> None:
        self.kind, arg = parse_sink(spec)
        self.path: str | None = arg if self.kind in ("save", "serve") else None
        self.parts: list[str] = [] if self.path is None else [self.path]
        self.rec: Any = None
        self.server: subprocess.Popen[bytes] | None = None
        # Only `save` is split into parts: serve's file sink shares the recording stream with the
        # viewer's gRPC sink, and replacing both would reconnect the viewer.
        self.part_s = part_s if self.kind == "save" else 0.0
        self.clock = clock
        self._part_t0 = clock()
        self._log = log
        if self.kind == "none":
            return
        # Only a sink that logs loads rerun: it takes about a second to import.
        import rerun as rr
        import rerun.blueprint as rrb

        self.rr = rr
        self.rec = rr.RecordingStream(f"skelcomp-{watch}", recording_id=str(uuid.uuid4()))
        bp = rrb.Blueprint(
            rrb.Horizontal(
                rrb.Spatial3DView(origin="/world", name=f"site {watch}"),
                rrb.Vertical(
                    rrb.TimeSeriesView(origin="/plots/latency_ms", name="latency (ms)"),
                    rrb.TimeSeriesView(origin="/plots/bytes", name="bytes per frame"),
                    rrb.TimeSeriesView(origin="/plots/residual_level", name="residual level (%)"),
                    rrb.TimeSeriesView(origin="/plots/points", name="points"),
                    rrb.TimeSeriesView(origin="/plots/psnr_db", name="PSNR at the sender (dB)"),
                ),
                column_shares=[3, 1],
            ),
            rrb.TimePanel(timeline="frame"),
            collapse_panels=True,
        )
        self._bp = bp
        if self.kind == "save":
            assert self.path is not None
            Path(self.path).parent.mkdir(parents=True, exist_ok=True)
            self.rec.save(self.path, default_blueprint=bp)
        elif self.kind == "connect":
            if arg:
                self.rec.connect_grpc(arg, default_blueprint=bp)
            else:
                self.rec.connect_grpc(default_blueprint=bp)
        else:  # serve: the bundled web viewer and a gRPC proxy, on 127.0.0.1 only
            self._serve(bp, web_port, grpc_port, log)
        self.rec.send_blueprint(bp)
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    def _next_part(self) -> None:
        """Close the current part (Rerun writes its footer and frees its index) and go on in the next
        one, which gets the blueprint and the static data again: each part opens on its own."""
        assert self.path is not None
        self.rec.flush()
        path = part_path(self.path, len(self.parts) + 1)
        self.rec.save(path, default_blueprint=self._bp)
        self.rec.log("world", self.rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        _trim_heap()
        self.parts.append(path)
        self._part_t0 = self.clock()
        self._log.info("recording: part %d, %s", len(self.parts), path)

    def _serve(self, bp: rrb.Blueprint, web_port: int, grpc_port: int, log: logging.Logger) -> None:
        """Start the rerun binary serving a web viewer and a gRPC proxy on 127.0.0.1, and stream
        (and, with a path, record) to it."""
        # rr.serve_grpc / serve_web_viewer bind 0.0.0.0 and take no address (Rerun 0.46), so
        # the real rerun binary (not the Python wrapper, which orphans it on SIGTERM) serves.
        # rerun_cli (part of rerun-sdk) is loaded only to find that binary.
        import rerun_cli

        for flag, port in (("--grpc-port", grpc_port), ("--web-port", web_port)):
            _require_free_port(flag, port)
        exe = os.path.join(os.path.dirname(rerun_cli.__file__), "rerun")
        args = ["--serve-web", "--bind", "127.0.0.1", "--port", str(grpc_port)]
        args += ["--web-viewer-port", str(web_port), "--server-memory-limit", "1GB"]
        self.server = subprocess.Popen(
            [exe, *args],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            start_new_session=True,
            preexec_fn=die_with_parent,
        )
        url = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
        if self.path is None:
            self.rec.connect_grpc(url, default_blueprint=bp)
        else:  # and a recording of it, as `save` writes
            Path(self.path).parent.mkdir(parents=True, exist_ok=True)
            self.rec.set_sinks(self.rr.GrpcSink(url), self.rr.FileSink(self.path), default_blueprint=bp)
        log.info("watch live: %s", viewer_url(web_port, grpc_port))

    def log_frame(
        self,
        n: int,
        capture_time_s: float,
        points: np.ndarray,
        colors: np.ndarray,
        strips: np.ndarray,
        nbytes: int,
        latency_ms: float,
        level: float,
    ) -> None:
        if self.rec is None:
            return
        if self.part_s and self.clock() - self._part_t0 >= self.part_s:
            self._next_part()
        rr, rec = self.rr, self.rec
        rec.set_time("frame", sequence=n)
        rec.set_time("capture_time", timestamp=capture_time_s)
        # The cloud and its skeleton in one row of one entity: a viewer that lags behind the stream
        # can only ever draw them together, never one frame's skeleton on another frame's cloud.
        rec.log(
            "world/person",
            rr.Points3D(points, colors=colors, radii=0.004),
            rr.LineStrips3D(strips, radii=0.01, colors=[255, 200, 0]),
        )
        rec.log("plots/bytes", rr.Scalars(float(nbytes)))
        rec.log("plots/latency_ms", rr.Scalars(latency_ms))
        rec.log("plots/residual_level", rr.Scalars(level))
        rec.log("plots/points", rr.Scalars(float(len(points))))

    def log_quality(self, n: int, capture_time_s: float, d1_db: float, y_db: float) -> None:
        if self.rec is None:
            return
        rr, rec = self.rr, self.rec
        rec.set_time("frame", sequence=n)
        rec.set_time("capture_time", timestamp=capture_time_s)
        rec.log("plots/psnr_db/d1", rr.Scalars(d1_db))
        rec.log("plots/psnr_db/y", rr.Scalars(y_db))

    def close(self) -> None:
        if self.rec is not None:
            self.rec.flush()
            self.rec.disconnect()  # writes the .rrd footer
        if self.server is not None:
            self.server.terminate()
            try:
                self.server.wait(5)
            except subprocess.TimeoutExpired:
                self.server.kill()
                self.server.wait(5)


def skeleton_strips(model: ModelPacket, poses: np.ndarray) -> np.ndarray:
    """(L, 2, 3) float32: each link from its joint (link origin) to its end (length along link z)."""
    T = poses.astype(np.float64)
    lengths = np.array([lk.length_m for lk in model.links])
    start = T[:, :3, 3]
    end = start + T[:, :3, 2] * lengths[:, None]
    return np.stack([start, end], axis=1).astype(np.float32)
