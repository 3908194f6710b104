"""A wide-area link emulator: an asyncio TCP proxy on 127.0.0.1 between two sites' routers.

This kernel has no ``netem`` (PLATFORM.md), so benchmarks and tests put this proxy on the site link:
router B dials the proxy's port, the proxy dials router A's listen port, and each byte in each
direction passes through the same three stages::

    read --> bottleneck (rate cap, bounded buffer) --> delay line (one-way delay, held chunks) --> write

- **rate cap**: a token bucket per direction (``rate_mbit_s``); the bottleneck buffers at most
  ``buffer_bytes`` (beyond it the proxy stops reading, so TCP's window pushes back on the sender as a
  full router queue would);
- **one-way delay** per direction (``delay_to_client_ms``: router A to router B, the direction of A's
  stream; ``delay_to_target_ms``: B to A);
- **loss**, as TCP shows it: a share of chunks (``hold_share``) is held ``hold_ms`` (200) before it goes
  out, and, order being kept within a connection, everything behind a held chunk waits too, as behind
  a retransmission;
- **stall** (a partition): nothing is read or forwarded, sockets stay open; ``resume`` lets it flow;
- **reset**: every connection is closed with a TCP RST; for ``refuse_s`` new connections are reset as
  they arrive, then accepted again.

In-process use (a benchmark or a test): ``WanProxy(target_port).start()`` runs the proxy's event loop
in a daemon thread and returns the listen port; ``shape()``, ``stall()``, ``resume()``, ``reset()``
and ``stats()`` are safe to call from any thread. As a process::

    python -m services.tools.wanproxy --target PORT [--listen PORT] [--control PORT] [--delay-ms 40 ...]

takes one JSON object per line on its control port (``{"cmd": "shape", "delay_ms": 40}``,
``{"cmd": "stall"}``, ``{"cmd": "resume"}``, ``{"cmd": "reset", "refuse_s": 5}``, ``{"cmd": "stats"}``)
and answers each with one JSON line. Not a product service: every address is 127.0.0.1.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import json
import random
import socket
import struct
import sys
import threading
import time
from collections.abc import Coroutine
from dataclasses import dataclass
from typing import Any, TypeVar

HOST = "127.0.0.1"
T = TypeVar("T")


@dataclass(frozen=True)
class LinkShape:
    """What the link does to each byte. Delays and hold in milliseconds; rate in Mbit/s (None: no cap)."""

    delay_to_client_ms: float = 0.0  # target -> client: router A -> router B
    delay_to_target_ms: float = 0.0  # client -> target: router B -> router A
    rate_mbit_s: float | None = None  # both directions, each its own bucket
    hold_share: float = 0.0  # share of chunks held hold_ms, 0..1
    hold_ms: float = 200.0
    buffer_bytes: int = 256 * 1024  # what the bottleneck buffers before the proxy stops reading

    def __post_init__(self) -> None:
        if min(self.delay_to_client_ms, self.delay_to_target_ms, self.hold_ms) < 0:
            raise ValueError("delays must be >= 0 ms")
        if self.rate_mbit_s is not None and self.rate_mbit_s <= 0:
            raise ValueError(f"rate_mbit_s must be > 0 or None, got {self.rate_mbit_s}")
        if not 0.0 <= self.hold_share <= 1.0:
            raise ValueError(f"hold_share must be within 0..1, got {self.hold_share}")
        if self.buffer_bytes < 1:
            raise ValueError("buffer_bytes must be >= 1")

    def delay_s(self, to_client: bool) -> float:
        return (self.delay_to_client_ms if to_client else self.delay_to_target_ms) / 1e3


@dataclass
class DirectionStats:
    bytes_in: int = 0
    bytes_out: int = 0
    chunks: int = 0
    chunks_held: int = 0


CHUNK_BYTES = 16 * 1024  # one read; the unit a hold applies to (about a TCP segment train)
BURST_BYTES = 16 * 1024  # the token bucket's depth


class _Pipe:
    """One direction of one connection: reader -> bottleneck -> delay line -> writer."""

    def __init__(
        self,
        proxy: WanProxy,
        reader: asyncio.StreamReader,
        writer: asyncio.StreamWriter,
        to_client: bool,
    ) -> None:
        self.proxy = proxy
        self.reader = reader
        self.writer = writer
        self.to_client = to_client
        self.stats = proxy.dir_stats[to_client]
        self.bottleneck: asyncio.Queue[bytes] = asyncio.Queue()
        self.queued = 0
        self.space = asyncio.Event()
        self.space.set()
        self.line: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue()
        self.last_exit = 0.0

    async def read(self) -> None:
        p = self.proxy
        while True:
            await p.flowing.wait()
            while self.queued >= p.link.buffer_bytes:
                self.space.clear()
                await self.space.wait()
            data = await self.reader.read(CHUNK_BYTES)
            if not data:
                break
            self.stats.bytes_in += len(data)
            self.queued += len(data)
            self.bottleneck.put_nowait(data)
        self.bottleneck.put_nowait(b"")

    async def shape(self) -> None:
        p = self.proxy
        loop = asyncio.get_running_loop()
        tokens, t_last = float(BURST_BYTES), loop.time()
        while True:
            data = await self.bottleneck.get()
            if not data:
                self.line.put_nowait((0.0, b""))
                return
            await p.flowing.wait()
            link = p.link
            if link.rate_mbit_s is not None:
                rate = link.rate_mbit_s * 1e6 / 8  # bytes per second
                now = loop.time()
                tokens = min(float(BURST_BYTES), tokens + (now - t_last) * rate) - len(data)
                t_last = now
                if tokens < 0:  # in debt: wait until the bucket has refilled what this chunk took
                    await asyncio.sleep(-tokens / rate)
            self.queued -= len(data)
            self.space.set()
            exit_t = loop.time() + link.delay_s(self.to_client)
            self.stats.chunks += 1
            if link.hold_share > 0 and p.rng.random() < link.hold_share:
                exit_t += link.hold_ms / 1e3
                self.stats.chunks_held += 1
            # Order within a connection is kept: nothing overtakes a held chunk.
            self.last_exit = max(exit_t, self.last_exit)
            self.line.put_nowait((self.last_exit, data))

    async def write(self) -> None:
        p = self.proxy
        loop = asyncio.get_running_loop()
        while True:
            exit_t, data = await self.line.get()
            if not data:  # the sender closed its side: pass the FIN on
                with contextlib.suppress(OSError, RuntimeError):
                    self.writer.write_eof()
                return
            wait = exit_t - loop.time()
            if wait > 0:
                await asyncio.sleep(wait)
            await p.flowing.wait()
            self.writer.write(data)
            await self.writer.drain()
            self.stats.bytes_out += len(data)


class WanProxy:
    """The emulator (see the module docstring). Settings are a frozen :class:`LinkShape`, replaced whole."""

    def __init__(self, target_port: int, listen_port: int = 0, link: LinkShape | None = None, seed: int = 0):
        self.target_port = target_port
        self.listen_port = listen_port
        self.link = link or LinkShape()
        self.rng = random.Random(seed)
        self.dir_stats = {True: DirectionStats(), False: DirectionStats()}
        self.connections = 0
        self.resets = 0
        self.refused = 0
        self.loop: asyncio.AbstractEventLoop | None = None
        self.flowing: asyncio.Event  # made on the loop
        self.refuse_until = 0.0  # loop time
        self._conns: set[tuple[asyncio.StreamWriter, asyncio.StreamWriter]] = set()
        self._tasks: set[asyncio.Task[None]] = set()
        self._server: asyncio.Server | None = None
        self._thread: threading.Thread | None = None

    # -- running ---------------------------------------------------------------------------------

    async def serve(self) -> int:
        """Start listening on this loop; the listen port."""
        self.loop = asyncio.get_running_loop()
        self.flowing = asyncio.Event()
        self.flowing.set()
        self._server = await asyncio.start_server(self._accept, HOST, self.listen_port)
        self.listen_port = int(self._server.sockets[0].getsockname()[1])
        return self.listen_port

    def start(self) -> int:
        """Run the proxy's loop in a daemon thread; the listen port once it listens."""
        ready = threading.Event()

        def run() -> None:
            loop = asyncio.new_event_loop()
            asyncio.set_event_loop(loop)
            loop.run_until_complete(self.serve())
            ready.set()
            loop.run_forever()
            loop.run_until_complete(self._aclose())
            loop.close()

        self._thread = threading.Thread(target=run, name="wanproxy", daemon=True)
        self._thread.start()
        if not ready.wait(10.0):
            raise RuntimeError("the proxy did not start listening")
        return self.listen_port

    def close(self) -> None:
        """Stop the thread started by :meth:`start`, closing every connection."""
        if self.loop is not None and self._thread is not None:
            self.loop.call_soon_threadsafe(self.loop.stop)
            self._thread.join(10.0)
            self._thread = None

    async def _aclose(self) -> None:
        if self._server is not None:
            self._server.close()
        self._drop_all()
        for t in list(self._tasks):
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)

    # -- control (any thread) --------------------------------------------------------------------

    def _call(self, coro: Coroutine[Any, Any, T]) -> T:
        assert self.loop is not None, "not started"
        if self._thread is None or threading.current_thread() is self._thread:
            raise RuntimeError("call the async methods from the proxy's own loop")
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(10.0)

    def shape(self, **changes: Any) -> LinkShape:
        """Change some of the link's settings (LinkShape's fields; ``delay_ms`` sets both directions)."""
        if "delay_ms" in changes:
            d = changes.pop("delay_ms")
            changes |= {"delay_to_client_ms": d, "delay_to_target_ms": d}
        self.link = dataclasses.replace(self.link, **changes)  # one assignment: the pipes see it whole
        return self.link

    def stall(self) -> None:
        self._call(self.astall())

    def resume(self) -> None:
        self._call(self.aresume())

    def reset(self, refuse_s: float = 0.0) -> int:
        """Close every connection with a RST (and refuse new ones for ``refuse_s``); how many closed."""
        return self._call(self.areset(refuse_s))

    def stats(self) -> dict[str, Any]:
        d = {("to_client" if k else "to_target"): dataclasses.asdict(v) for k, v in self.dir_stats.items()}
        return {
            **d,
            "connections": self.connections,
            "open": len(self._conns),
            "resets": self.resets,
            "refused": self.refused,
            "link": dataclasses.asdict(self.link),
        }

    async def astall(self) -> None:
        self.flowing.clear()

    async def aresume(self) -> None:
        self.refuse_until = 0.0
        self.flowing.set()

    async def areset(self, refuse_s: float = 0.0) -> int:
        assert self.loop is not None
        n = len(self._conns)
        self.refuse_until = self.loop.time() + refuse_s
        self.resets += 1
        self._drop_all()
        return n

    # -- connections ----------------------------------------------------------------------------

    def _drop_all(self) -> None:
        for a, b in list(self._conns):
            _rst(a)
            _rst(b)
        self._conns.clear()

    async def _accept(self, c_reader: asyncio.StreamReader, c_writer: asyncio.StreamWriter) -> None:
        assert self.loop is not None
        if self.loop.time() < self.refuse_until:
            self.refused += 1
            _rst(c_writer)
            return
        try:
            t_reader, t_writer = await asyncio.open_connection(HOST, self.target_port)
        except OSError:
            self.refused += 1
            _rst(c_writer)
            return
        for w in (c_writer, t_writer):
            sock = w.get_extra_info("socket")
            if sock is not None:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.connections += 1
        pair = (c_writer, t_writer)
        self._conns.add(pair)
        pipes = [_Pipe(self, t_reader, c_writer, True), _Pipe(self, c_reader, t_writer, False)]
        tasks = [asyncio.ensure_future(f()) for p in pipes for f in (p.read, p.shape, p.write)]
        self._tasks.update(tasks)
        try:
            # One direction's end (EOF or an error) ends the connection.
            await asyncio.wait(tasks, return_when=asyncio.FIRST_EXCEPTION)
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            self._tasks.difference_update(tasks)
            if pair in self._conns:
                self._conns.discard(pair)
                for w in pair:
                    w.close()


def _rst(w: asyncio.StreamWriter) -> None:
    """Close a connection with a RST, as a broken link would, rather than an orderly FIN."""
    sock = w.get_extra_info("socket")
    if sock is not None:
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    w.transport.abort()


# --------------------------------------------------------------------------------------------------
# As a process: a JSON-lines control port
# --------------------------------------------------------------------------------------------------


async def _control(proxy: WanProxy, line: bytes) -> dict[str, Any]:
    try:
        req = json.loads(line)
        cmd = req.pop("cmd")
        if cmd == "shape":
            if "delay_ms" in req:
                d = req.pop("delay_ms")
                req |= {"delay_to_client_ms": d, "delay_to_target_ms": d}
            proxy.link = dataclasses.replace(proxy.link, **req)
        elif cmd == "stall":
            await proxy.astall()
        elif cmd == "resume":
            await proxy.aresume()
        elif cmd == "reset":
            await proxy.areset(float(req.get("refuse_s", 0.0)))
        elif cmd != "stats":
            raise ValueError(f"unknown cmd {cmd!r}")
    except (ValueError, TypeError, KeyError, AttributeError) as e:
        return {"ok": False, "error": str(e)}
    return {"ok": True, "t": time.time(), **proxy.stats()}


def control(port: int, cmd: str, **kw: Any) -> dict[str, Any]:
    """Send one command to a proxy process's control port; its answer."""
    with socket.create_connection((HOST, port), timeout=10.0) as s:
        s.sendall(json.dumps({"cmd": cmd, **kw}).encode() + b"\n")
        with s.makefile("rb") as f:
            answer: dict[str, Any] = json.loads(f.readline())
        return answer


async def _main(a: argparse.Namespace) -> None:
    link = LinkShape(
        delay_to_client_ms=a.delay_ms if a.delay_to_client_ms is None else a.delay_to_client_ms,
        delay_to_target_ms=a.delay_ms if a.delay_to_target_ms is None else a.delay_to_target_ms,
        rate_mbit_s=a.rate_mbit_s,
        hold_share=a.hold_share,
    )
    proxy = WanProxy(a.target, a.listen, link, a.seed)
    port = await proxy.serve()

    async def on_control(r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        while line := await r.readline():
            w.write(json.dumps(await _control(proxy, line)).encode() + b"\n")
            await w.drain()
        w.close()

    ctl = await asyncio.start_server(on_control, HOST, a.control) if a.control is not None else None
    ctl_port = ctl.sockets[0].getsockname()[1] if ctl is not None else None
    print(
        f"wanproxy: 127.0.0.1:{port} -> 127.0.0.1:{a.target}, control {ctl_port}", file=sys.stderr, flush=True
    )
    await asyncio.Event().wait()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.tools.wanproxy", description=__doc__.split("\n")[0])
    ap.add_argument("--target", type=int, required=True, help="port of router A on 127.0.0.1")
    ap.add_argument("--listen", type=int, default=0, help="port router B dials (0: a free one)")
    ap.add_argument("--control", type=int, default=None, help="JSON-lines control port")
    ap.add_argument("--delay-ms", type=float, default=0.0, help="one-way delay, each direction")
    ap.add_argument("--delay-to-client-ms", type=float, default=None)
    ap.add_argument("--delay-to-target-ms", type=float, default=None)
    ap.add_argument("--rate-mbit-s", type=float, default=None)
    ap.add_argument("--hold-share", type=float, default=0.0, help="share of chunks held 200 ms")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    with contextlib.suppress(KeyboardInterrupt):
        asyncio.run(_main(a))
    return 0


if __name__ == "__main__":
    sys.exit(main())
