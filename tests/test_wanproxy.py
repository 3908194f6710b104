"""The link emulator itself: measured delay and rate within 10% of those asked for, held chunks, order,
stall, reset, and its control port as a process. Every address is 127.0.0.1."""

from __future__ import annotations

import os
import socket
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from services.tools.wanproxy import HOST, LinkShape, WanProxy, control

ROOT = Path(__file__).resolve().parents[1]


class Sink:
    """A TCP server on 127.0.0.1 recording (perf_counter, bytes) of everything each connection sends,
    and able to send back on the newest connection."""

    def __init__(self) -> None:
        self.srv = socket.create_server((HOST, 0))
        self.port = int(self.srv.getsockname()[1])
        self.conns: list[socket.socket] = []
        self.got: list[list[tuple[float, bytes]]] = []
        self.closed: list[bool] = []
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                c, _ = self.srv.accept()
            except OSError:
                return
            c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.conns.append(c)
            self.got.append([])
            self.closed.append(False)
            threading.Thread(target=self._read, args=(c, len(self.got) - 1), daemon=True).start()

    def _read(self, c: socket.socket, i: int) -> None:
        while True:
            try:
                data = c.recv(1 << 16)
            except OSError:
                data = b""
            if not data:
                self.closed[i] = True
                return
            self.got[i].append((time.perf_counter(), data))

    def received(self, i: int = 0) -> bytes:
        return b"".join(d for _, d in self.got[i]) if i < len(self.got) else b""

    def close(self) -> None:
        self.srv.close()
        for c in self.conns:
            c.close()


@pytest.fixture
def sink() -> Iterator[Sink]:
    s = Sink()
    yield s
    s.close()


@pytest.fixture
def proxy(sink: Sink) -> Iterator[WanProxy]:
    p = WanProxy(sink.port, seed=7)
    p.start()
    yield p
    p.close()


def dial(p: WanProxy) -> socket.socket:
    c = socket.create_connection((HOST, p.listen_port), timeout=5.0)
    c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return c


def wait_for(cond: object, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if callable(cond) and cond():
            return
        time.sleep(0.005)
    raise AssertionError("timed out")


def one_way_ms(p: WanProxy, sink: Sink, n: int = 15) -> list[float]:
    """Send n 8-byte messages 30 ms apart; each one's one-way time through the proxy, ms."""
    c = dial(p)
    wait_for(lambda: len(sink.got) == 1)
    sent = []
    for i in range(n):
        sent.append(time.perf_counter())
        c.sendall(i.to_bytes(8, "little"))
        time.sleep(0.03)
    wait_for(lambda: len(sink.received()) == 8 * n)
    c.close()
    # Each message is its own chunk (30 ms apart, TCP_NODELAY): match arrivals by content.
    arrival: dict[int, float] = {}
    for t, d in sink.got[0]:
        for k in range(0, len(d), 8):
            arrival.setdefault(int.from_bytes(d[k : k + 8], "little"), t)
    return [1e3 * (arrival[i] - sent[i]) for i in range(n)]


def test_one_way_delay_within_10_percent(proxy: WanProxy, sink: Sink) -> None:
    proxy.shape(delay_to_target_ms=80.0, delay_to_client_ms=20.0)
    ms = one_way_ms(proxy, sink)
    assert abs(statistics.median(ms) - 80.0) <= 8.0, ms
    assert min(ms) >= 80.0 - 1.0  # never early


def test_delay_to_client_direction(proxy: WanProxy, sink: Sink) -> None:
    proxy.shape(delay_to_target_ms=0.0, delay_to_client_ms=50.0)
    c = dial(proxy)
    wait_for(lambda: len(sink.conns) == 1)
    ms = []
    c.settimeout(5.0)
    for i in range(10):
        t0 = time.perf_counter()
        sink.conns[0].sendall(i.to_bytes(4, "little"))
        assert c.recv(4) == i.to_bytes(4, "little")
        ms.append(1e3 * (time.perf_counter() - t0))
        time.sleep(0.02)
    c.close()
    assert abs(statistics.median(ms) - 50.0) <= 5.0, ms


def test_rate_cap_within_10_percent(proxy: WanProxy, sink: Sink) -> None:
    proxy.shape(rate_mbit_s=4.0)
    payload = os.urandom(1_000_000)
    c = dial(proxy)
    c.sendall(payload)
    wait_for(lambda: len(sink.received()) == len(payload), timeout_s=10.0)
    c.close()
    times = [t for t, _ in sink.got[0]]
    first = len(sink.got[0][0][1])
    mbit_s = (len(payload) - first) * 8 / (times[-1] - times[0]) / 1e6
    assert abs(mbit_s - 4.0) <= 0.4, mbit_s
    assert sink.received() == payload


def test_held_chunks_add_200_ms_and_keep_order(proxy: WanProxy, sink: Sink) -> None:
    proxy.shape(hold_share=1.0)
    ms = one_way_ms(proxy, sink, n=6)
    assert abs(statistics.median(ms) - 200.0) <= 20.0, ms
    # A share held: every byte still arrives, in order, and some chunks were held.
    proxy.shape(hold_share=0.2)
    payload = os.urandom(400_000)
    c = dial(proxy)
    for k in range(0, len(payload), 4000):
        c.sendall(payload[k : k + 4000])
        time.sleep(0.001)
    wait_for(lambda: len(sink.received(1)) == len(payload), timeout_s=15.0)
    c.close()
    assert sink.received(1) == payload
    st = proxy.stats()["to_target"]
    assert 0 < st["chunks_held"] < st["chunks"]


def test_stall_keeps_the_connection_and_resume_delivers(proxy: WanProxy, sink: Sink) -> None:
    c = dial(proxy)
    c.sendall(b"before")
    wait_for(lambda: sink.received() == b"before")
    proxy.stall()
    c.sendall(b"during")
    time.sleep(0.5)
    assert sink.received() == b"before"
    proxy.resume()
    wait_for(lambda: sink.received() == b"beforeduring")  # what the stall held is delivered
    c.sendall(b"after")
    wait_for(lambda: sink.received() == b"beforeduringafter")
    assert proxy.stats()["connections"] == 1 and not sink.closed[0]
    c.close()


def test_reset_closes_and_refuses_then_accepts(proxy: WanProxy, sink: Sink) -> None:
    c = dial(proxy)
    c.sendall(b"x")
    wait_for(lambda: sink.received() == b"x")
    assert proxy.reset(refuse_s=0.6) == 1
    c.settimeout(2.0)
    with pytest.raises((ConnectionResetError, BrokenPipeError)):
        assert c.recv(1) == b""  # a RST, not an orderly end
        c.sendall(b"y")
    wait_for(lambda: sink.closed[0])
    # Reset at once, or at the first read.
    with pytest.raises(ConnectionResetError), socket.create_connection((HOST, proxy.listen_port), 2.0) as r:
        r.recv(1)
    time.sleep(0.7)
    again = dial(proxy)
    again.sendall(b"z")
    wait_for(lambda: sink.received(1) == b"z")
    assert proxy.stats()["refused"] == 1
    for s in (c, again):
        s.close()


def test_link_shape_validates() -> None:
    with pytest.raises(ValueError):
        LinkShape(hold_share=1.5)
    with pytest.raises(ValueError):
        LinkShape(rate_mbit_s=0.0)


def test_as_a_process_with_a_control_port(sink: Sink) -> None:
    with socket.socket() as s:
        s.bind((HOST, 0))
        listen, ctl = s.getsockname()[1], None
    with socket.socket() as s:
        s.bind((HOST, 0))
        ctl = s.getsockname()[1]
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.tools.wanproxy",
            "--target",
            str(sink.port),
            "--listen",
            str(listen),
            "--control",
            str(ctl),
        ],
        cwd=ROOT,
        stderr=subprocess.PIPE,
    )
    try:
        assert proc.stderr is not None
        assert b"wanproxy: 127.0.0.1:" in proc.stderr.readline()
        assert control(ctl, "shape", delay_ms=30.0, hold_share=0.0)["link"]["delay_to_client_ms"] == 30.0
        assert control(ctl, "nonsense")["ok"] is False
        c = socket.create_connection((HOST, listen), timeout=5.0)
        t0 = time.perf_counter()
        c.sendall(b"hello")
        wait_for(lambda: sink.received() == b"hello")
        assert sink.got[0][0][0] - t0 >= 0.029
        assert control(ctl, "stall")["ok"]
        assert control(ctl, "resume")["ok"]
        assert control(ctl, "stats")["to_target"]["bytes_out"] == 5
        c.close()
    finally:
        proc.terminate()
        proc.wait(10)
        assert proc.stderr is not None
        proc.stderr.close()
