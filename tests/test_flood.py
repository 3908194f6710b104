"""A flood of garbage on the watched site's frame topic while the real stream runs (issue 15, sec. 5).

Real processes on loopback: a router, the site's encoder and replay, a decoder watching it, and
`tests.flood_publisher` putting 10,000 garbage packets a second on ``ti/F/skc/frame`` as a
client of that site's own router. Behaviour, not timing (the rates are benchmarks/bench_flood.py's):
the garbage is counted as rejected, every real frame is decoded, none lost, the decoder logs about
one line a second about it and stays up.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import given_skeleton
from tests.test_live import (  # noqa: F401  (live_capture and site are fixtures)
    ENCODER_ARGS,
    FRAMES,
    ROOT,
    Site,
    ep,
    field,
    free_port,
    live_capture,
    site,
    tokens,
    zenoh_client,
)

pytestmark = pytest.mark.slow


def test_a_flood_on_the_frame_topic_is_counted_and_the_real_frames_all_decoded(
    live_capture: Path,  # noqa: F811
    site: Site,  # noqa: F811
    tmp_path: Path,
) -> None:
    p = free_port()
    site.start("router", "router", "--listen", ep(p), "--site", "F")
    enc = site.start(
        "encoder", "encoder", "--site", "F", "--connect", ep(p), "--residuals", "100",
        "--step-timeout-ms", "500", *ENCODER_ARGS,
    )  # fmt: skip
    dec = site.start("decoder", "decoder", "--watch", "F", "--connect", ep(p), "--rerun", "none")
    probe = zenoh_client(p)
    try:
        want = {"ti/F/alive/router", "ti/F/alive/encoder", "ti/F/alive/decoder-F"}
        site.wait("the liveliness tokens", lambda: want <= tokens(probe))
    finally:
        probe.close()
    flood_json = tmp_path / "flood.json"
    flood_log = (tmp_path / "flood.log").open("wb")
    flood = subprocess.Popen(
        [sys.executable, "-m", "tests.flood_publisher", "--connect", ep(p), "--key", "ti/F/skc/frame",
         "--rate", "10000", "--summary", str(flood_json)],
        cwd=ROOT, stdout=flood_log, stderr=subprocess.STDOUT, start_new_session=True,
    )  # fmt: skip
    try:
        site.wait("the decoder to reject the flood", lambda: field(dec, "rejected") >= 1000)
        t_flood = time.monotonic()
        rep = site.start(
            "replay",
            "replay",
            str(live_capture),
            *given_skeleton(live_capture),
            "--site",
            "F",
            "--connect",
            ep(p),
        )
        assert rep.proc.wait(90) == 0, rep.tail()
        site.wait("the encoder to take the last step", lambda: field(enc, "steps_received") == FRAMES, 90)
        try:
            site.wait(
                "the decoder to rebuild every encoded frame",
                lambda: (
                    field(enc, "frames_encoded") >= 2
                    and field(dec, "frames_decoded") == field(enc, "frames_encoded")
                ),
                90,
            )
        except AssertionError as e:  # say where the frames went
            keys = ("frames_decoded", "frames_lost", "queue_overflow", "rejected")
            counts = {k: field(dec, k, None) for k in keys}
            raise AssertionError(
                f"{e}\nencoder frames_encoded {field(enc, 'frames_encoded', None)}, decoder {counts}"
            ) from None
        # The flood goes on a little after the stream: the decoder still up and rejecting.
        r0 = field(dec, "rejected")
        site.wait("more rejections", lambda: field(dec, "rejected") >= r0 + 1000)
        assert dec.alive() and flood.poll() is None
    finally:
        flood.terminate()
        try:
            flood.wait(30)
        except subprocess.TimeoutExpired:
            flood.kill()
            flood.wait(10)
            raise
        finally:
            flood_log.close()
    flood_s = time.monotonic() - t_flood
    sent = json.loads(flood_json.read_text())["sent"]
    assert enc.stop() == 0 and dec.stop() == 0
    e, d = enc.state(), dec.state()
    assert e is not None and d is not None
    n = e["frames_encoded"]
    assert n >= 2 and e["frames_failed"] == 0
    assert d["frames_decoded"] == n and d["frames_lost"] == 0 and d["epochs"] == 1
    # Each garbage packet that reached the decoder is one rejection; a loaded machine may let some
    # fall off the decoder's full queue (counted apart), or the router drop some (congestion: DROP).
    assert 0.5 * sent <= d["rejected"] + d["queue_overflow"] <= sent, (sent, d)
    lines = [ln for ln in dec.log.read_text().splitlines() if "rejected" in ln and "WARNING" in ln]
    # About one line a second (the wait for the first 1000 before t_flood adds a second or two).
    assert 1 <= len(lines) <= flood_s + 4, (len(lines), flood_s)
