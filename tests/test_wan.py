"""A site link through the link emulator, with real processes: the stream resumes after a stall.

Router B dials the emulator (``services/tools/wanproxy.py``, run in this process) in front of router
A, without shared memory (else payloads would pass over /dev/shm, not the link). A probe in this
process (a zenoh client on router B) timestamps A's frames as they arrive. The link stalls 4 s (a
partition: sockets kept), then flows again: a frame captured after that must arrive within 3 s, in
the same epoch, over the same TCP connection, with no process restarted.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest

from protocol import FramePacket, decode_as
from services.tools.wanproxy import WanProxy
from tests.conftest import given_skeleton
from tests.test_live import CLUSTERS, ENCODER_ARGS, Site, ep, field, free_port

pytestmark = pytest.mark.slow

STALL_S = 4.0


@pytest.fixture(scope="module")
def wan_capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from services.tools.synth import SynthConfig, synthesize
    from tests.conftest import require_cmu

    out = tmp_path_factory.mktemp("wan") / "cap"
    cfg = SynthConfig(motion=str(require_cmu()), out=out, frames=24, clusters=CLUSTERS, width=320, height=240)
    synthesize(cfg, progress=False)
    return out


def test_stream_resumes_after_a_stall_same_epoch_no_restart(wan_capture: Path, tmp_path: Path) -> None:
    import zenoh

    from services.live import topics

    site = Site(tmp_path)
    pa, pb = free_port(), free_port()
    proxy = WanProxy(pa)
    pp = proxy.start()
    arrivals: list[tuple[float, int, float]] = []  # (wall time, epoch, capture time)
    lock = threading.Lock()

    def on_frame(s: zenoh.Sample) -> None:
        fp = decode_as(s.payload.to_bytes(), FramePacket)
        with lock:
            arrivals.append((time.time(), fp.epoch, fp.capture_time_s))

    probe = None
    try:
        site.start("router-a", "router", "--listen", ep(pa), "--site", "A", "--insecure")
        site.start(
            "router-b",
            "router",
            "--listen",
            ep(pb),
            "--connect",
            ep(pp),
            "--site",
            "B",
            "--no-shm",
            "--insecure",
        )
        enc_args = ("--residuals", "50", *ENCODER_ARGS)
        site.start("encoder", "encoder", "--site", "A", "--connect", ep(pa), *enc_args)
        dec = site.start("decoder", "decoder", "--watch", "A", "--site", "B", "--connect", ep(pb))
        site.start(
            "replay",
            "replay",
            str(wan_capture),
            *given_skeleton(wan_capture),
            "--site",
            "A",
            "--connect",
            ep(pa),
            "--loop",
        )
        probe = zenoh.open(topics.zenoh_config("client", connect=[ep(pb)]))
        sub = probe.declare_subscriber(topics.frame("A"), on_frame)
        site.wait("frames through the emulator", lambda: len(arrivals) >= 10, timeout_s=90.0)
        pids = {s.name: s.proc.pid for s in site.services}
        proxy.stall()
        time.sleep(STALL_S)
        proxy.resume()
        t_back = time.time()
        site.wait(
            "a frame captured after the link came back",
            lambda: any(cap >= t_back for _, _, cap in list(arrivals)),
            timeout_s=10.0,
        )
        with lock:
            fresh = next(t for t, _, cap in arrivals if cap >= t_back)
            epochs = {e for _, e, _ in arrivals}
        assert fresh - t_back <= 3.0, f"resumed {fresh - t_back:.2f} s after the link came back"
        assert len(epochs) == 1
        # The decoder rebuilt frames after the stall too, all of one epoch.
        n = field(dec, "frames_decoded")
        site.wait("the decoder goes on", lambda: field(dec, "frames_decoded") > n, timeout_s=10.0)
        assert field(dec, "epochs") == 1
        assert all(s.alive() for s in site.services), site.logs()
        assert {s.name: s.proc.pid for s in site.services} == pids
        assert proxy.stats()["connections"] == 1  # the same site link, never re-dialled
        sub.undeclare()
        for s in reversed(site.services):
            assert s.stop() == 0, site.logs()
    finally:
        if probe is not None:
            probe.close()
        site.kill_all()
        proxy.close()
