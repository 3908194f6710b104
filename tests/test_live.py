"""The live services end to end: real Zenoh routers, each service its own OS process, a real .rrd.

Every process is ``python -m services.cli <service> ...`` in its own process group on free 127.0.0.1
ports; a fixture kills whatever is left in ``finally``.  Waits are on conditions (summary files the
services rewrite about once a second, liveliness tokens) with generous timeouts, never bare sleeps.
The capture is small (4 clusters of 320x240, 24 frames at 15 fps) so the slow tracker still
encodes a handful of frames per second on a loaded 2-core machine.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from protocol import ControlMessage, FramePacket, ModelPacket, StatsMessage, decode, encode
from tests.conftest import given_skeleton

ROOT = Path(__file__).resolve().parents[1]
FRAMES = 24
CLUSTERS = 4
DROPPED = "c01"

# Whole sites of processes on loopback: seconds to tens of seconds a test.
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def live_capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from services.tools.synth import SynthConfig, synthesize
    from tests.conftest import require_cmu

    out = tmp_path_factory.mktemp("live") / "cap"
    cfg = SynthConfig(
        motion=str(require_cmu()), out=out, frames=FRAMES, clusters=CLUSTERS, width=320, height=240
    )
    synthesize(cfg, progress=False)
    return out


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def port_is_free(port: int) -> bool:
    """No process listens on it any more (TIME_WAIT leftovers of closed connections are fine)."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
            s.listen()
        except OSError:
            return False
        return True


class Service:
    """One ``skelcomp`` service process in its own process group, logging to a file."""

    def __init__(self, name: str, args: list[str], workdir: Path) -> None:
        self.name = name
        self.log = workdir / f"{name}.log"
        self.summary = workdir / f"{name}.json"
        env = {**os.environ, "CI": "true", "PYTHONUNBUFFERED": "1"}
        with self.log.open("wb") as log:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "services.cli", *args, "--summary", str(self.summary)],
                cwd=ROOT,
                env=env,
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )

    def state(self) -> dict[str, Any] | None:
        try:
            out: dict[str, Any] = json.loads(self.summary.read_text())
            return out
        except (OSError, ValueError):
            return None

    def alive(self) -> bool:
        return self.proc.poll() is None

    def signal(self, sig: int) -> None:
        if self.alive():
            os.killpg(self.proc.pid, sig)

    def stop(self, timeout_s: float = 30.0) -> int:
        """SIGTERM, then the exit code (SIGKILL and a failure if it does not exit in time)."""
        self.signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.signal(signal.SIGKILL)
            self.proc.wait(10)
            raise AssertionError(f"{self.name} did not exit on SIGTERM:\n{self.tail()}") from None

    def tail(self, n: int = 25) -> str:
        try:
            lines = self.log.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(f"  {self.name}| {line}" for line in lines[-n:])


class Site:
    """Starts services and owns their cleanup."""

    def __init__(self, workdir: Path) -> None:
        self.workdir = workdir
        self.services: list[Service] = []

    def start(self, name: str, *args: str) -> Service:
        svc = Service(name, list(args), self.workdir)
        self.services.append(svc)
        return svc

    def logs(self) -> str:
        return "\n".join(s.tail() for s in self.services)

    def wait(self, what: str, cond: Callable[[], Any], timeout_s: float = 60.0) -> Any:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            value = cond()
            if value:
                return value
            dead = [s.name for s in self.services if not s.alive() and s.proc.returncode not in (0, -9)]
            if dead:
                raise AssertionError(f"{dead} died while waiting for {what}:\n{self.logs()}")
            time.sleep(0.1)
        raise AssertionError(f"timed out after {timeout_s} s waiting for {what}:\n{self.logs()}")

    def kill_all(self) -> None:
        for s in self.services:
            if s.alive():
                s.signal(signal.SIGKILL)
                s.proc.wait(10)


@pytest.fixture
def site(tmp_path: Path) -> Iterator[Site]:
    s = Site(tmp_path)
    try:
        yield s
    finally:
        s.kill_all()


def ep(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def zenoh_client(port: int) -> Any:
    import zenoh

    from services.live.topics import zenoh_config

    return zenoh.open(zenoh_config("client", connect=[ep(port)]))


def tokens(session: Any) -> set[str]:
    return {str(r.ok.key_expr) for r in session.liveliness().get("ti/**", timeout=1.0) if r.ok is not None}


def query_model(session: Any, site: str) -> ModelPacket | None:
    for r in session.get(f"ti/{site}/skc/model", timeout=2.0):
        if r.ok is not None:
            m = decode(r.ok.payload.to_bytes())
            assert isinstance(m, ModelPacket)
            return m
    return None


def field(svc: Service, key: str, default: Any = 0) -> Any:
    s = svc.state()
    return default if s is None or s.get(key) is None else s[key]


ENCODER_ARGS = ("--input-stride", "2", "--model-stride", "1")


# One long scenario on purpose: the five processes start once, and every check reads that one run.
def test_end_to_end_two_linked_sites(live_capture: Path, site: Site, tmp_path: Path) -> None:
    from services.tools.certs import create_federation

    pa, pb, ta = free_port(), free_port(), free_port()
    # The sites link over mTLS (B's router dials A's tls/ endpoint), under both routers' access
    # control: the whole stream below crosses it.
    certs = tmp_path / "certs"
    create_federation(certs, [("A", ["127.0.0.1"]), ("B", ["127.0.0.1"])])
    tls = f"tls/127.0.0.1:{ta}"
    ra = site.start(
        "router-a", "router", "--listen", tls, "--listen", ep(pa), "--site", "A", "--peer", "B",
        "--certs", str(certs),
    )  # fmt: skip
    rb = site.start(
        "router-b", "router", "--listen", ep(pb), "--connect", tls, "--site", "B", "--peer", "A",
        "--certs", str(certs),
    )  # fmt: skip
    # A generous step timeout: every step must close complete even when a loaded machine delays
    # the replay between two clusters of a step (the missing-cluster test covers the timeout).
    enc = site.start(
        "encoder", "encoder", "--site", "A", "--connect", ep(pa), "--residuals", "0",
        "--step-timeout-ms", "500", *ENCODER_ARGS,
    )  # fmt: skip
    rrd = tmp_path / "b-watches-a.rrd"
    dec = site.start(
        "decoder", "decoder", "--watch", "A", "--site", "B", "--connect", ep(pb), "--rerun", f"save:{rrd}"
    )
    probe = zenoh_client(pa)
    try:
        # Both sites' services are routed to each other once router A sees B's decoder token.
        want = {"ti/A/alive/router", "ti/B/alive/router", "ti/A/alive/encoder", "ti/B/alive/decoder-A"}
        site.wait("all liveliness tokens on router A", lambda: want <= tokens(probe))
        rep = site.start(
            "replay",
            "replay",
            str(live_capture),
            *given_skeleton(live_capture),
            "--site",
            "A",
            "--connect",
            ep(pa),
        )
        assert rep.proc.wait(60) == 0, rep.tail()
        r = rep.state()
        # A replay a whole period late skips that step rather than fall behind, and counts it (seen
        # once in CI: one step of 24). Every step is published or counted late; the ones downstream
        # are the published ones.
        assert r is not None and r["frames_published"] + r["late_frames"] == FRAMES and r["late_frames"] <= 2
        published = r["frames_published"]
        assert r["rig_queries"] >= 1
        site.wait("the encoder to take the last step", lambda: field(enc, "steps_received") == published)
        model = site.wait("an answer to a model query", lambda: query_model(probe, "A"))
        assert len(model.links) == 15
        # About once a second the encoder's worker measures a rebuilt frame; the stats carry it to
        # the decoder, which plots it at that frame.
        site.wait("a quality figure at the decoder", lambda: field(dec, "quality_frames") >= 1)
    finally:
        probe.close()
    assert enc.stop() == 0
    e = enc.state()
    assert e is not None and not e["running"]
    n = e["frames_encoded"]
    # Every step was either encoded, dropped for being stale, or kept small for the bridge while
    # the model was built.
    assert n >= 2 and n + e["steps_dropped"] + e["steps_kept"] == published, e
    # The replay publishes with congestion control DROP: a loaded machine may lose a capture
    # message on the way (seen once in CI: the last step, which no newer complete step closes,
    # then times out incomplete). A step may be encoded incomplete only for a message lost so.
    lost = published * CLUSTERS - e["messages_received"]
    assert lost >= 0 and e["steps_incomplete"] <= lost, e
    assert e["rejected"] == 0 and len(e["epochs"]) == 1
    # Packed in the worker process while the next step was tracked, and none lost on the way.
    assert e["frames_packed_by_worker"] == n and e["frames_failed"] == 0
    site.wait(f"the decoder to rebuild all {n} frames", lambda: field(dec, "frames_decoded") == n)
    assert dec.stop() == 0
    d = dec.state()
    assert d is not None
    assert d["site"] == "A" and d["frames_decoded"] == n and d["frames_lost"] == 0 and d["rejected"] == 0
    assert d["epochs"] == 1 and d["epoch_ids"] == e["epochs"] and d["rrd"] == str(rrd)
    assert e["kernels_compiled_live"] == [] and d["kernels_compiled_live"] == []  # all warmed up
    assert 0 < d["latency_ms_p50"] <= d["latency_ms_p95"] < 10_000
    assert d["ratio"] > 1 and d["mbit_s"] > 0
    assert ra.stop() == 0 and rb.stop() == 0
    assert not [s.name for s in site.services if s.alive()]
    assert port_is_free(pa) and port_is_free(pb)

    from rerun.chunk import RrdReader

    reader = RrdReader(rrd)
    # Each frame's cloud and skeleton share one row: no viewer can draw one frame's skeleton on
    # another frame's cloud.
    rows = [
        (frame, points, strips)
        for chunk in reader.stream().filter(content="/world/person")
        for batch in [chunk.to_record_batch()]
        for frame, points, strips in zip(
            batch.column("frame").to_pylist(),
            batch.column("Points3D:positions").to_pylist(),
            batch.column("LineStrips3D:strips").to_pylist(),
            strict=True,
        )
    ]
    assert [f for f, _, _ in rows] == list(range(n))
    # Motion only (--residuals 0): every rebuilt frame is the whole model, moved; 15 links.
    assert [len(p) for _, p, _ in rows] == [len(model.colors)] * n
    assert [len(s) for _, _, s in rows] == [15] * n
    summary = reader.store().summary()
    assert "/plots/latency_ms" in summary and "/plots/bytes" in summary
    psnr = {
        name: [
            float(np.asarray(row).ravel()[0])
            for chunk in reader.stream().filter(
                content=f"/plots/psnr_db/{name}", components="Scalars:scalars"
            )
            for row in chunk.to_record_batch().column("Scalars:scalars")
        ]
        for name in ("d1", "y")
    }
    # Motion only: the model moved onto the frame, against the frame's own fused cloud.
    assert len(psnr["d1"]) == len(psnr["y"]) == d["quality_frames"] >= 1
    assert all(25.0 < v < 120.0 for v in psnr["d1"]) and all(8.0 < v < 60.0 for v in psnr["y"]), psnr
    assert e["quality_frames"] >= d["quality_frames"] and e["d1_psnr_db_median"] is not None


def rejected_by(dec: Service, enc: Service) -> bool:
    return bool(field(dec, "rejected") >= 2 and field(enc, "rejected") >= 1)


def test_late_join_corrupt_packets_and_decoder_kill(live_capture: Path, site: Site) -> None:
    p = free_port()
    site.start("router", "router", "--listen", ep(p))
    enc = site.start("encoder", "encoder", "--site", "L", "--connect", ep(p), *ENCODER_ARGS)
    rep = site.start(
        "replay",
        "replay",
        str(live_capture),
        *given_skeleton(live_capture),
        "--site",
        "L",
        "--connect",
        ep(p),
        "--loop",
    )
    site.wait("the encoder to encode", lambda: field(enc, "frames_encoded") >= 3, 90)
    # Late join: the stream is well under way; the decoder gets the model by query.
    d1 = site.start("decoder-1", "decoder", "--watch", "L", "--connect", ep(p), "--rerun", "none")
    site.wait("the late decoder to rebuild frames", lambda: field(d1, "frames_decoded") >= 3)
    probe = zenoh_client(p)
    try:
        bad = [
            b"not a packet",
            encode(FramePacket(1, 0, 0.0, np.eye(4, dtype=np.float32)[None], 0.0, 0, ()))[:-3],
        ]

        def send_bad() -> None:
            # Repeated until counted: a put from a session this young may precede its routes.
            for data in bad:
                probe.put("ti/L/skc/frame", data)
            probe.put("ti/L/capture/c00", b"\x00" * 64)

        site.wait("the services to count corrupt packets", lambda: send_bad() or rejected_by(d1, enc))
        before = field(d1, "frames_decoded")
        site.wait("the decoder to go on decoding", lambda: field(d1, "frames_decoded") >= before + 2)
        # Stats on ti/L/skc/stats; control messages obeyed.
        stats: list[StatsMessage] = []
        sub = probe.declare_subscriber(
            "ti/L/skc/stats", lambda smp: stats.append(decode(smp.payload.to_bytes()))
        )
        site.wait("a stats message", lambda: stats)
        assert {"fps", "bytes_per_frame", "ratio", "queue_depth", "track_ms", "fuse_ms"} <= set(
            stats[-1].values
        )
        sub.undeclare()

        def control(command: str, value: float | bool | None) -> Callable[[], None]:
            return lambda: probe.put("ti/L/skc/control", encode(ControlMessage(command, value, "L")))

        site.wait(
            "residual level 0",
            lambda: control("set_residual_level", 0.0)() or field(enc, "residual_level") == 0,
        )
        site.wait(
            "the encoder to pause", lambda: control("set_live", False)() or field(enc, "steps_paused") >= 3
        )
        p0 = site.wait("a summary", enc.state)
        site.wait(
            "steps discarded while paused", lambda: field(enc, "steps_paused") >= p0["steps_paused"] + 3
        )
        p1 = site.wait("a summary", enc.state)
        assert not p1["live"] and p1["frames_encoded"] == p0["frames_encoded"]
        paused = p1["frames_encoded"]
        site.wait(
            "the encoder to resume",
            lambda: control("set_live", True)() or field(enc, "frames_encoded") > paused + 1,
        )
    finally:
        probe.close()
    assert field(d1, "epochs") == 1
    # Killing the decoder leaves the rest running.
    d1.signal(signal.SIGKILL)
    d1.proc.wait(10)
    e0 = field(enc, "frames_encoded")
    site.wait("the encoder to go on without a decoder", lambda: field(enc, "frames_encoded") >= e0 + 3)
    assert rep.alive() and enc.alive()
    d2 = site.start("decoder-2", "decoder", "--watch", "L", "--connect", ep(p), "--rerun", "none")
    site.wait("a new decoder to rebuild frames", lambda: field(d2, "frames_decoded") >= 2)
    assert {s.name: s.stop() for s in site.services if s.alive()} == {
        "router": 0,
        "encoder": 0,
        "replay": 0,
        "decoder-2": 0,
    }
    assert field(d2, "rejected") == 0 and len(field(enc, "epochs")) == 1


def test_a_decoder_joining_a_delta_chain_asks_for_a_keyframe_and_gets_one(
    live_capture: Path, site: Site
) -> None:
    """With inter-frame residuals and keyframes far apart, a decoder that joins late shows rigid
    motion alone until the keyframe it asks for (request_keyframe) arrives: within 1 s."""
    p = free_port()
    site.start("router", "router", "--listen", ep(p))
    enc = site.start(
        "encoder", "encoder", "--site", "L", "--connect", ep(p), *ENCODER_ARGS, "--keyframe-every", "100000"
    )
    site.start(
        "replay", "replay", str(live_capture), *given_skeleton(live_capture),
        "--site", "L", "--connect", ep(p), "--loop",
    )  # fmt: skip
    site.wait("the encoder to send delta frames", lambda: field(enc, "delta_frames") >= 3, 90)
    d = site.start("decoder", "decoder", "--watch", "L", "--connect", ep(p), "--rerun", "none")
    site.wait("the late decoder to get its keyframe", lambda: field(d, "keyframe_waits") >= 1)
    n = field(d, "frames_decoded")
    site.wait("frames after it", lambda: field(d, "frames_decoded") >= n + 5)
    dec, e = d.state(), enc.state()
    assert dec is not None and e is not None
    assert dec["frames_motion_only"] >= 1 and dec["keyframe_requests"] >= 1
    print(f"late decoder: motion only until its keyframe, {dec['keyframe_wait_s_max']} s")
    assert dec["keyframe_wait_s_max"] <= 1.0
    # Once in its chain, it stays there, but for a frame the transport dropped: frames go with
    # congestion control DROP, and on a loaded machine one may be lost (CI lost one, 2026-12-25);
    # then the decoder waits once more, again within 1 s.
    lost = dec["frames_lost"]
    assert dec["rejected"] == 0 and lost <= 2, dec
    assert dec["keyframe_waits"] <= 1 + lost, dec
    assert e["keyframe_requests"] >= 1
    assert 0 < e["delta_frames"] < e["frames_encoded"]
    assert {s.name: s.stop() for s in site.services if s.alive()} == {
        "router": 0, "encoder": 0, "replay": 0, "decoder": 0,
    }  # fmt: skip


def test_encoder_restart_starts_a_new_epoch_the_decoder_follows(live_capture: Path, site: Site) -> None:
    p = free_port()
    site.start("router", "router", "--listen", ep(p))
    rep = site.start(
        "replay",
        "replay",
        str(live_capture),
        *given_skeleton(live_capture),
        "--site",
        "R",
        "--connect",
        ep(p),
        "--loop",
        # Half the capture's rate: frames go with congestion control DROP, which a loaded 2-core host
        # triggers more often at full rate.
        "--fps",
        "8",
    )
    # The first encoder waits for its model (built in 0.03-0.1 s here): the model's own step is its
    # first frame, and no step is kept for a bridge.
    e1 = site.start(
        "encoder-1", "encoder", "--site", "R", "--connect", ep(p), "--build-wait-ms", "5000", *ENCODER_ARGS
    )
    dec = site.start("decoder", "decoder", "--watch", "R", "--connect", ep(p), "--rerun", "none")
    site.wait("frames of the first epoch", lambda: field(dec, "frames_decoded") >= 3, 90)
    assert field(e1, "steps_kept") == 0
    first = field(dec, "epoch_ids")[0]
    e1.signal(signal.SIGKILL)
    e1.proc.wait(10)
    n1 = field(dec, "frames_decoded")
    e2 = site.start("encoder-2", "encoder", "--site", "R", "--connect", ep(p), *ENCODER_ARGS)
    site.wait("the decoder to follow the new epoch", lambda: field(dec, "epochs") == 2, 90)
    site.wait("frames of the new epoch", lambda: field(dec, "frames_decoded") >= n1 + 3)
    ids = field(dec, "epoch_ids")
    assert ids[0] == first and ids[1] != first
    site.wait("the new encoder's summary to name its epoch", lambda: field(e2, "epochs") == [ids[1]])
    assert rep.alive() and dec.alive()
    for s in (rep, e2, dec):
        assert s.stop() == 0, s.tail()
    d = dec.state()
    assert d is not None and d["rejected"] == 0
    # Frames go with DROP: on a loaded host (beside a synthesis, 2026-12-25) 2 runs of 5 lost one
    # frame (the one with the decoder's log: seq 2 of the first epoch, not at the restart), and the
    # decoder asked for a keyframe. More than one lost, or one not healed by a keyframe, is a fault.
    assert d["frames_lost"] == 0 or (d["frames_lost"] == 1 and d["keyframe_requests"] >= 1), d


def test_a_cluster_that_stops_degrades_the_encoder_not_stalls_it(live_capture: Path, site: Site) -> None:
    p = free_port()
    site.start("router", "router", "--listen", ep(p))
    enc = site.start(
        "encoder", "encoder", "--site", "M", "--connect", ep(p), "--step-timeout-ms", "40", *ENCODER_ARGS
    )
    dec = site.start("decoder", "decoder", "--watch", "M", "--connect", ep(p), "--rerun", "none")
    rep = site.start(
        "replay",
        "replay",
        str(live_capture),
        *given_skeleton(live_capture),
        *("--site", "M", "--connect", ep(p), "--loop", "--drop-cluster", DROPPED, "--after", "12"),
    )
    site.wait(
        "the encoder to see the cluster missing",
        lambda: field(enc, "missing_cluster_counts", {}).get(DROPPED, 0) >= 3,
        90,
    )
    e0 = field(enc, "frames_encoded")
    site.wait("the encoder to keep encoding", lambda: field(enc, "frames_encoded") >= e0 + 3)
    site.wait("degraded frames at the decoder", lambda: field(dec, "frames_degraded") >= 2)
    # The capture loops; its model frame never comes round complete again, so the tracker starts
    # over at that frame's incomplete step (waited for until its timeout), never on another frame.
    site.wait("the capture to loop twice", lambda: field(enc, "capture_loops") >= 2, 90)
    e1 = field(enc, "frames_encoded")
    site.wait("the encoder to encode after the loops", lambda: field(enc, "frames_encoded") >= e1 + 3)
    for s in (rep, enc, dec):
        assert s.stop() == 0, s.tail()
    e = enc.state()
    assert e is not None
    # Every step after the drop misses DROPPED. With a 40 ms step timeout, another cluster that is
    # merely late (a busy machine) is counted too, rightly, but only now and then.
    missing = e["missing_cluster_counts"]
    others = sum(n for c, n in missing.items() if c != DROPPED)
    assert missing[DROPPED] >= 3 and others < missing[DROPPED]
    assert missing[DROPPED] <= e["steps_incomplete"] <= missing[DROPPED] + others
    # Incomplete steps are encoded with the clusters that did report: the frame count keeps growing.
    assert e["frames_encoded"] >= e1 + 3 and len(e["epochs"]) == 1
    assert e["capture_loops"] >= 2 and e["gap_restarts"] == 0


def test_without_ground_truth_the_encoder_estimates_the_skeleton(
    live_capture: Path, site: Site, tmp_path: Path
) -> None:
    """A capture with no truth/ (as a real recording): the replay serves a rig without a skeleton,
    the encoder estimates one from frame 0 by itself (the median of frames 0, 3 and 6's estimates,
    each carried back to frame 0 along the bridge), and the stream runs."""
    bare = tmp_path / "bare"
    shutil.copytree(live_capture, bare, ignore=shutil.ignore_patterns("truth"))
    p = free_port()
    site.start("router", "router", "--listen", ep(p))
    # Three estimates (frames 0, 3, 6), not the default six (0-15), at 8 fps: this capture loops every
    # 24 frames, and an estimate that ends after the loop has no path back to frame 0 (the tracker
    # then starts at the next loop's frame 0 on the first frame's estimate alone: tests/test_site.py's
    # 12-frame capture takes that path). At 15 fps the loop is 1.6 s, and a clean clone's CI once
    # took 1.6 s over frame 0's estimate (2026-12-25 13:54).
    enc = site.start("encoder", "encoder", "--site", "N", "--connect", ep(p), "--init-frames", "3")
    dec = site.start("decoder", "decoder", "--watch", "N", "--connect", ep(p), "--rerun", "none")
    site.start("replay", "replay", str(bare), "--site", "N", "--connect", ep(p), "--loop", "--fps", "8")
    site.wait("frames from the estimated skeleton", lambda: field(dec, "frames_decoded") >= 5, 120)
    probe = zenoh_client(p)
    try:
        model = site.wait("an answer to a model query", lambda: query_model(probe, "N"))
    finally:
        probe.close()
    assert [lk.name for lk in model.links][:2] == ["pelvis", "chest"] and len(model.links) == 15
    # The encoder writes its summary once a second: wait for one written after the model was built.
    site.wait("the encoder's summary of it", lambda: field(enc, "frames_encoded") >= 5)
    e = enc.state()
    assert e is not None and e["skeleton"] == "estimated" and e["init_failures"] == 0, e
    assert 0.3 < e["init_confidence"] <= 1.0
    # Three estimates, or fewer where a step on the way arrived incomplete (none is kept then).
    assert 2 <= e["init_frames_used"] <= 3, e
    assert len(e["epochs"]) == 1  # later loops reuse the estimate: the same model
    # The estimate ran in the background while the encoder kept (small) the steps that came in,
    # and the tracker caught up along them: it did not wait for the replay to loop back.
    assert e["steps_bridged"] >= 1 and e["gap_restarts"] == 0, e
    # With the pose model loaded, the encoder still stops cleanly on SIGTERM.
    assert enc.stop() == 0, enc.tail()


def test_a_model_built_slowly_is_caught_up_on_not_waited_a_loop_for(live_capture: Path, site: Site) -> None:
    """A given skeleton's model is built in the background too, not waited for (on a loaded host
    the build took 2 s, and the steps after the model frame left the inbox meanwhile): the steps
    that come in are kept small and the tracker catches up along them. The one pass of the capture
    is followed from frame 0, with no loop to wait for."""
    p = free_port()
    site.start("router", "router", "--listen", ep(p))
    enc = site.start("encoder", "encoder", "--site", "W", "--connect", ep(p), *ENCODER_ARGS)
    dec = site.start("decoder", "decoder", "--watch", "W", "--connect", ep(p), "--rerun", "none")
    rep = site.start(
        "replay",
        "replay",
        str(live_capture),
        *given_skeleton(live_capture),
        "--site",
        "W",
        "--connect",
        ep(p),
    )
    assert rep.proc.wait(60) == 0, rep.tail()
    r = rep.state()
    assert r is not None
    site.wait(
        "the encoder to take the last step", lambda: field(enc, "steps_received") == r["frames_published"]
    )
    assert enc.stop() == 0, enc.tail()
    e = enc.state()
    assert e is not None and e["skeleton"] == "rig" and len(e["epochs"]) == 1, e
    assert e["steps_bridged"] >= 1 and e["gap_restarts"] == 0 and e["capture_loops"] == 0, e
    n = e["frames_encoded"]
    assert n >= 2 and e["frames_failed"] == 0, e
    site.wait(f"the decoder to rebuild all {n} frames", lambda: field(dec, "frames_decoded") == n)
    assert dec.stop() == 0
    d = dec.state()
    assert d is not None and d["frames_lost"] == 0 and d["rejected"] == 0 and d["epochs"] == 1


def test_a_given_skeleton_is_built_at_its_own_frame_when_the_steps_after_it_are_lost(
    live_capture: Path, site: Site
) -> None:
    """A given skeleton's pose is its frame's alone: wherever the steps after that frame go while its
    model is built (here: replayed at 20x speed, so most are dropped and
    the bridge breaks and starts over at each loop), the model is built at that frame and the
    tracker starts from it, never from that pose at a later frame. A clean clone's first demo once
    did build it at a later frame (after the steps 1-12 were lost): the model segmented no point and
    the packer refused every frame. Whether this run takes that exact path depends on timing (the
    bridge across a loop is the usual one); the model and the frames are checked either way."""
    p = free_port()
    site.start("router", "router", "--listen", ep(p))
    enc = site.start("encoder", "encoder", "--site", "G", "--connect", ep(p), *ENCODER_ARGS)
    dec = site.start("decoder", "decoder", "--watch", "G", "--connect", ep(p), "--rerun", "none")
    site.start(
        "replay", "replay", str(live_capture), *given_skeleton(live_capture),
        "--site", "G", "--connect", ep(p), "--loop", "--fps", "300",
    )  # fmt: skip
    site.wait("frames decoded", lambda: field(dec, "frames_decoded") >= 10, 90)
    probe = zenoh_client(p)
    try:
        model = site.wait("an answer to a model query", lambda: query_model(probe, "G"))
    finally:
        probe.close()
    assert len(model.colors) > 1000  # the whole person segmented at frame 0
    assert enc.stop() == 0, enc.tail()
    e = enc.state()
    assert e is not None and e["frames_failed"] == 0 and len(e["epochs"]) == 1, e
    assert e["skeleton"] == "rig" and e["init_retries"] == 0, e


def test_nobody_in_the_first_frame_builds_the_model_at_the_next_complete_step(
    live_capture: Path, site: Site, tmp_path: Path
) -> None:
    """Frame 0 shows nobody (its depth blanked; no truth/): the estimate fails there, and the
    encoder builds the model from the next complete step instead of waiting for a whole loop of the
    capture (a live camera has none); loops then start over at that frame. (The next complete step
    after a failure can be frame 0 of a later loop of this short capture, so it may fail there more
    than once; or its last frame, whose cloud is near the least a person needs: in one CI run frame
    23 fused to 1470 points, under the 1500, and was refused too. Every failure is counted.)"""
    bare = tmp_path / "empty-start"
    shutil.copytree(live_capture, bare, ignore=shutil.ignore_patterns("truth"))
    for cluster in (bare / "clusters").iterdir():
        depth = np.load(cluster / "depth_mm.npy")
        depth[0] = 0
        np.save(cluster / "depth_mm.npy", depth)
    p = free_port()
    site.start("router", "router", "--listen", ep(p))
    enc = site.start("encoder", "encoder", "--site", "N", "--connect", ep(p))
    dec = site.start("decoder", "decoder", "--watch", "N", "--connect", ep(p), "--rerun", "none")
    site.start("replay", "replay", str(bare), "--site", "N", "--connect", ep(p), "--loop")
    # More than a loop's worth of frames: tracking went on through the loop back to frame 0.
    site.wait("frames past a loop", lambda: field(dec, "frames_decoded") >= FRAMES + 5, 120)
    site.wait("the encoder's summary of them", lambda: field(enc, "frames_encoded") >= FRAMES + 5)
    e = enc.state()
    assert e is not None and e["skeleton"] == "estimated", e
    assert 1 <= e["model_frame"] < FRAMES, e
    failed = re.findall(r"no skeleton from frame (\d+)", enc.log.read_text(errors="replace"))
    assert e["init_failures"] == len(failed) >= 1 and failed[0] == "0", (failed, enc.tail())
    assert set(failed) <= {"0", str(FRAMES - 1)}, (failed, enc.tail())
    assert len(e["epochs"]) == 1 and e["capture_loops"] >= 1, e


def test_a_lost_person_is_estimated_again_in_a_new_epoch_the_decoder_follows(
    live_capture: Path, site: Site, tmp_path: Path
) -> None:
    """From frame 8 on, a box in front of each camera puts about a quarter of the points where no
    link is (the model's frame, 0, whose unexplained share is the baseline, shows none). After
    --reinit-after's 3 frames of that, the encoder estimates the skeleton again, though the stream
    began from a given one, and starts a new epoch there, which the decoder follows. Once a model is
    built from a frame that shows the box, the box is in that epoch's baseline: no more
    re-initializations, through the replay's loops (they start over at that frame). (A re-estimate
    that finishes after the replay looped is made again at the next complete step, which may be a
    frame without the box: then the box is lost once more, hence "at least one".)"""
    cap = tmp_path / "box"
    shutil.copytree(live_capture, cap)
    for cluster in (cap / "clusters").iterdir():
        depth = np.load(cluster / "depth_mm.npy")
        depth[8:, 5:29, 5:29] = 2000
        np.save(cluster / "depth_mm.npy", depth)
    p = free_port()
    site.start("router", "router", "--listen", ep(p))
    enc = site.start(
        "encoder", "encoder", "--site", "N", "--connect", ep(p), "--reinit-after", "0.2",
        *given_skeleton(cap), *ENCODER_ARGS,
    )  # fmt: skip
    dec = site.start("decoder", "decoder", "--watch", "N", "--connect", ep(p), "--rerun", "none")
    site.start("replay", "replay", str(cap), "--site", "N", "--connect", ep(p), "--loop")
    site.wait("the decoder on a second epoch", lambda: field(dec, "epochs") >= 2, 120)
    site.wait("a model of a frame with the box", lambda: field(enc, "model_frame") >= 8, 120)
    e0 = enc.state()
    assert e0 is not None
    n, loops = field(dec, "frames_decoded"), e0["capture_loops"]
    site.wait("two loops' frames of it", lambda: field(dec, "frames_decoded") >= n + 2 * FRAMES, 120)
    site.wait("the encoder's summary of them", lambda: field(enc, "capture_loops") >= loops + 2)
    e, d = enc.state(), dec.state()
    assert e is not None and d is not None
    assert e["reinits"] == e0["reinits"] >= 1 and e["skeleton"] == "estimated", (e0, e)
    assert e["init_failures"] == 0 and e["model_frame"] == e0["model_frame"], (e0, e)
    assert len(e["epochs"]) == e["reinits"] + 1 and d["epoch_ids"] == e["epochs"], (e, d)
    assert 0.1 < e["unexplained"] < 0.4, e
    assert d["rejected"] == 0


def test_after_a_gap_the_model_frame_does_not_come_back_for_the_person_is_found_again(
    live_capture: Path, site: Site
) -> None:
    """A pause of 3 s (6 steps at 2 fps) is a gap the tracker cannot follow across: it starts over
    at the model frame, the one frame whose pose it knows. A live camera never shows that frame
    again; once it has not come round for --gap-wait, the encoder estimates the skeleton on the
    current step and starts a new epoch there, which the decoder follows (before, the stream
    stopped until the replay looped, and on a camera for good). The replay loops every 12 s here:
    the pause ends long before frame 0 comes back."""
    p = free_port()
    site.start("router", "router", "--listen", ep(p))
    enc = site.start(
        "encoder", "encoder", "--site", "G", "--connect", ep(p), "--gap-wait", "0.3",
        *given_skeleton(live_capture), *ENCODER_ARGS,
    )  # fmt: skip
    dec = site.start("decoder", "decoder", "--watch", "G", "--connect", ep(p), "--rerun", "none")
    replay_args = ("--site", "G", "--connect", ep(p), "--loop", "--fps", "2")
    site.start("replay", "replay", str(live_capture), *replay_args)
    site.wait("the encoder to encode", lambda: field(enc, "frames_encoded") >= 2, 90)
    # Pause early in a loop (the summary is up to 1 s, 2 frames, old): the gap and the estimate after
    # it must end before the loop does (frame 23, 12 s after frame 0).
    site.wait("an early frame of a loop", lambda: 0 < field(enc, "last_frame", -1) <= 6, 60)
    probe = zenoh_client(p)
    try:

        def live(on: bool) -> Callable[[], None]:
            return lambda: probe.put("ti/G/skc/control", encode(ControlMessage("set_live", on, "G")))

        site.wait("the encoder to pause", lambda: live(False)() or not field(enc, "live", True))
        time.sleep(3.0)
        site.wait("the encoder to resume", lambda: live(True)() or field(enc, "live", False))
    finally:
        probe.close()
    site.wait("the decoder on a second epoch", lambda: field(dec, "epochs") >= 2, 60)
    n = field(dec, "frames_decoded")
    site.wait("frames of the new epoch", lambda: field(dec, "frames_decoded") >= n + 2, 60)
    e, d = enc.state(), dec.state()
    assert e is not None and d is not None
    assert e["gap_restarts"] == 1 and e["gap_reinits"] == 1 and e["reinits"] == 0, e
    assert e["capture_loops"] == 0 and e["skeleton"] == "estimated" and e["model_frame"] > 6, e
    assert len(e["epochs"]) == 2 and d["epoch_ids"] == e["epochs"] and d["frames_lost"] == 0, (e, d)
    assert d["rejected"] == 0


def test_the_steps_after_a_slow_frame_0_are_delayed_not_skipped(
    live_capture: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Frame 0's puts block (encoders build their model from it): when they take 0.3 s, 4.5 periods
    at 15 fps, the replay moves its schedule on (`held_s`) instead of skipping the steps due
    meanwhile, which an encoder following on from frame 0 needs. A later slow step still skips the
    steps due meanwhile. On a clock of the test's own: only the puts and the replay's waits move it."""
    import logging
    import types

    from services.live import replay
    from services.live.replay import Replay, ReplayConfig

    now = [100.0]
    clock = types.SimpleNamespace(
        monotonic=lambda: now[0], time=time.time, time_ns=time.time_ns, perf_counter=time.perf_counter
    )
    monkeypatch.setattr(replay, "time", clock)
    rep = Replay(ReplayConfig(live_capture, "A", frames=FRAMES, fps=15.0, wait_s=0), logging.getLogger("t"))
    sent: list[int] = []

    def wait(seconds: float) -> bool:
        now[0] += seconds
        return False

    def publish(frame: int, step: int) -> None:
        now[0] += 0.3 if frame in (0, 7) else 0.001
        sent.append(frame)
        rep.counts.frames_published += 1
        rep.counts.t_last = now[0]

    rep.runner.wait = wait  # type: ignore[method-assign]
    rep._publish_step = publish  # type: ignore[method-assign]
    rep._stream()
    assert sent == [f for f in range(FRAMES) if f not in (8, 9, 10)]  # 1-7 all sent after frame 0
    assert rep.counts.held_s == pytest.approx(0.3 - 1 / 15)
    assert rep.counts.late_frames == 3  # 0.3 s after frame 7 was due: frames 8-10 skipped


@pytest.mark.parametrize(
    ("args", "text"),
    [
        (["router", "--listen", "bogus"], "tcp/HOST:PORT"),
        (["replay", "/nonexistent/capture", "--site", "A", "--wait", "0"], "not a capture directory"),
        (["replay", "/nonexistent", "--site", "a/b"], "site name"),
        (["decoder", "--watch", "A", "--rerun", "nowhere"], "--rerun"),
        (["encoder", "--site", "A", "--residuals", "150"], "0..100"),
        (["encoder", "--site", "A", "--skeleton", "/nonexistent.json"], "--skeleton"),
        (["encoder", "--site", "A", "--reinit-after", "-1"], "--reinit-after"),
    ],
)
def test_bad_arguments_are_one_line_exit_2(args: list[str], text: str) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "services.cli", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "CI": "true"},
    )
    assert r.returncode == 2
    assert text in r.stderr and "Traceback" not in r.stderr


def test_router_on_a_busy_port_is_a_clear_error() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        r = subprocess.run(
            [sys.executable, "-m", "services.cli", "router", "--listen", ep(port), "--duration", "5"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=60,
        )
    assert r.returncode == 2 and "cannot start the router" in r.stderr and "Traceback" not in r.stderr


def test_decoder_on_a_busy_viewer_port_is_a_clear_error() -> None:
    """A taken --web-port is bad input (exit 2: a site stops rather than restarting it)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        args = ["decoder", "--watch", "A", "--connect", ep(free_port()), "--rerun", "serve"]
        r = subprocess.run(
            [sys.executable, "-m", "services.cli", *args, "--web-port", str(port), "--duration", "5"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=60,
            env={**os.environ, "CI": "true"},
        )
    assert r.returncode == 2 and f"--web-port {port}" in r.stderr and "Traceback" not in r.stderr


def test_a_service_waiting_for_its_router_still_stops_on_sigterm(site: Site) -> None:
    dec = site.start("decoder", "decoder", "--watch", "A", "--connect", ep(free_port()), "--rerun", "none")
    site.wait("the decoder to wait for its router", lambda: "waiting for the router" in dec.log.read_text())
    assert dec.stop() == 0
    s = dec.state()
    assert s is not None and s["frames_decoded"] == 0 and not s["running"]


def test_rerun_serve_listens_and_leaves_no_server_behind(site: Site) -> None:
    web, grpc = free_port(), free_port()
    dec = site.start(
        "decoder",
        "decoder",
        *("--watch", "A", "--connect", ep(free_port()), "--rerun", "serve"),
        *("--web-port", str(web), "--grpc-port", str(grpc)),
    )
    site.wait("the web viewer to listen", lambda: not port_is_free(web) and not port_is_free(grpc))
    with socket.create_connection(("127.0.0.1", web), timeout=10):
        pass
    assert dec.stop() == 0
    site.wait("the viewer's ports to be released", lambda: port_is_free(web) and port_is_free(grpc), 20)
