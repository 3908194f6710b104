"""A hostile publisher: garbage packets at a steady rate on one key, as a site's own client.

    python -m tests.flood_publisher --connect tcp/127.0.0.1:7447 --key ti/A/skc/frame \
        [--rate 10000] [--duration 0] [--summary PATH.json] [--seed 0]

It opens its session exactly as a site-local service does (`topics.zenoh_config("client", ...)`,
the helper `Service.open_client` uses), so a process holding a site's own credentials on that
site's router is what it stands for; when that helper learns TLS, this process follows it (one
place: `_config`). It puts a rotating pool of packets no reader can accept (random bytes, a valid
header over a random or malformed body, truncated and bit-flipped frame packets, a bad version or
kind) on `--key`, paced against the clock (batches every 10 ms), until `--duration` seconds pass
or SIGTERM. The summary (JSON) says how many it put and at what rate. Used by tests/test_flood.py
and benchmarks/bench_flood.py.
"""

from __future__ import annotations

import argparse
import json
import signal
import struct
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import zenoh

from protocol import HEADER_SIZE, MAGIC, PROTOCOL_VERSION, FramePacket, MessageKind, encode
from services.live import topics


def garbage_pool(seed: int = 0, n: int = 256) -> list[bytes]:
    """`n` packets that `protocol.decode` rejects, 16 B to 2 KB, of several kinds."""
    rng = np.random.default_rng(seed)
    header = struct.pack("<4sHBB", MAGIC, PROTOCOL_VERSION, int(MessageKind.FRAME), 0)
    real = encode(FramePacket(1, 0, 1.0, np.eye(4, dtype=np.float32)[None].repeat(15, 0), 0.0, 0, ()))
    out: list[bytes] = []
    for i in range(n):
        size = int(rng.integers(16, 2048))
        noise = rng.integers(0, 256, size, dtype=np.uint8).tobytes()
        kind = i % 6
        if kind == 0:  # noise
            out.append(noise)
        elif kind == 1:  # a frame header over noise
            out.append(header + noise)
        elif kind == 2:  # a frame packet cut short
            out.append(real[: int(rng.integers(HEADER_SIZE, len(real) - 1))])
        elif kind == 3:  # a frame packet's map with a key missing
            body = msgpack.unpackb(real[HEADER_SIZE:], raw=False)
            body.pop(sorted(body)[int(rng.integers(0, len(body)))])
            out.append(header + msgpack.packb(body, use_bin_type=True))
        elif kind == 4:  # another version, or an unknown kind
            bad = struct.pack("<4sHBB", MAGIC, PROTOCOL_VERSION + 1 + i % 3, int(rng.integers(0, 256)), 0)
            out.append(bad + noise)
        else:  # a frame packet with bits flipped in its body and its length kept
            b = bytearray(real)
            for k in rng.integers(HEADER_SIZE, len(b), 4):
                b[k] ^= 0xFF
            b += b"\x00"  # and a trailing byte, so that no flip can leave it valid
            out.append(bytes(b))
    return out


def _config(connect: list[str]) -> zenoh.Config:
    # The config of a site-local client; a TLS switch (the site's certificate) goes here.
    return topics.zenoh_config("client", connect=connect)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--connect", action="append", required=True, metavar="ENDPOINT")
    ap.add_argument("--key", required=True)
    ap.add_argument("--rate", type=float, default=10_000.0, help="packets a second (10000)")
    ap.add_argument("--duration", type=float, default=0.0, help="seconds (0: until SIGTERM)")
    ap.add_argument("--summary", type=Path, default=None)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    pool = garbage_pool(a.seed)
    sent = 0
    with zenoh.open(_config(a.connect)) as session:
        pub = session.declare_publisher(a.key)
        t0 = time.monotonic()
        print(f"flood: {a.rate:g} packets/s on {a.key}", file=sys.stderr, flush=True)
        while not stop.is_set():
            now = time.monotonic()
            if a.duration and now - t0 >= a.duration:
                break
            # At most 50 ms of packets a batch, and the stop flag seen between them: a starved
            # process does not burst its whole backlog (once it kept putting 30 s past SIGTERM).
            due = min(int((now - t0) * a.rate) - sent, max(1, int(0.05 * a.rate)))
            for _ in range(max(0, due)):
                if stop.is_set():
                    break
                pub.put(pool[sent % len(pool)])
                sent += 1
            stop.wait(0.01)
        ran = time.monotonic() - t0
        pub.undeclare()
    summary = {"service": "flood", "key": a.key, "sent": sent, "ran_s": round(ran, 3),
               "rate": round(sent / ran, 1) if ran > 0 else None}  # fmt: skip
    if a.summary is not None:
        a.summary.write_text(json.dumps(summary))
    print(json.dumps(summary), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
