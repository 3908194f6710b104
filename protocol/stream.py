"""``.skc`` stream files: a recorded sequence of packets.

File layout::

    b"SKCSTRM1"                     8-byte file magic
    repeat:
        u32 little-endian length    byte length of the packet that follows (<= MAX_PACKET_BYTES)
        packet                      exactly as produced by protocol.encode (header + body)

There is no index or footer, so a file being written can be read up to its last complete record and
a crashed writer leaves at worst a truncated final record (reported as :class:`Truncated` naming the
record index).
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterator
from types import TracebackType
from typing import IO, Self

from .codec import decode, encode, peek_kind
from .errors import BadMagic, InvalidField, LimitExceeded, ProtocolError, Truncated, UnknownKind
from .limits import MAX_PACKET_BYTES, STREAM_MAGIC
from .messages import Message

__all__ = ["StreamReader", "StreamWriter"]

_LEN = struct.Struct("<I")

PathOrFile = str | os.PathLike[str] | IO[bytes]


def _open(target: PathOrFile, mode: str) -> tuple[IO[bytes], bool]:
    """Return ``(file, owned)``; we close only files we opened ourselves."""
    if isinstance(target, str | os.PathLike):
        return open(target, mode), True  # closed by close()/__exit__
    return target, False


class StreamWriter:
    """Write packets to a ``.skc`` stream (path or binary file object opened for writing).

    The file magic is written immediately.  Use as a context manager or call :meth:`close`; a file object
    passed in is flushed but not closed.
    """

    def __init__(self, target: PathOrFile) -> None:
        self._file, self._owned = _open(target, "wb")
        self._count = 0
        self._file.write(STREAM_MAGIC)

    @property
    def records_written(self) -> int:
        """Number of records written so far."""
        return self._count

    def write(self, msg: Message) -> None:
        """Encode ``msg`` and append it as one record."""
        self.write_bytes(encode(msg))

    def write_bytes(self, packet: bytes) -> None:
        """Append an already-encoded packet (e.g. forwarded from the network) as one record.

        Only the header is checked (so packets of unknown kinds can be forwarded); raises
        :class:`LimitExceeded` for oversize packets.
        """
        if not isinstance(packet, bytes | bytearray | memoryview):
            raise InvalidField(f"write_bytes: expected bytes, got {type(packet).__name__}")
        if len(packet) > MAX_PACKET_BYTES:
            raise LimitExceeded(f"write_bytes: packet of {len(packet)} bytes exceeds {MAX_PACKET_BYTES}")
        peek_kind(packet)
        self._file.write(_LEN.pack(len(packet)))
        self._file.write(packet)
        self._count += 1

    def close(self) -> None:
        """Flush, and close the file if this writer opened it."""
        if self._file.closed:
            return
        self._file.flush()
        if self._owned:
            self._file.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


class StreamReader:
    """Read a ``.skc`` stream (path or binary file object opened for reading).

    Iterating yields decoded messages; :meth:`iter_bytes` yields raw packets.  Records whose kind this
    version does not know are skipped when ``skip_unknown`` is true (the default), otherwise their
    :class:`UnknownKind` propagates.  Errors inside a record are re-raised as the same
    :class:`ProtocolError` subclass with the record index prefixed.  The file magic is checked on
    construction (:class:`BadMagic`, or :class:`Truncated` if the file is shorter than the magic).
    """

    def __init__(self, source: PathOrFile, *, skip_unknown: bool = True) -> None:
        self._file, self._owned = _open(source, "rb")
        self.skip_unknown = skip_unknown
        try:
            magic = self._file.read(len(STREAM_MAGIC))
            if len(magic) < len(STREAM_MAGIC) and STREAM_MAGIC.startswith(magic):
                raise Truncated(f"stream: {len(magic)} bytes is shorter than the file magic")
            if magic != STREAM_MAGIC:
                raise BadMagic(f"stream: bad file magic {magic!r}, expected {STREAM_MAGIC!r}")
        except BaseException:
            self.close()
            raise

    def iter_bytes(self) -> Iterator[bytes]:
        """Yield each record's packet bytes without decoding them (framing is still checked)."""
        index = 0
        while True:
            head = self._file.read(_LEN.size)
            if not head:
                return
            if len(head) < _LEN.size:
                raise Truncated(
                    f"stream record {index}: length prefix truncated ({len(head)} of {_LEN.size} bytes)"
                )
            (length,) = _LEN.unpack(head)
            if length > MAX_PACKET_BYTES:
                raise LimitExceeded(f"stream record {index}: length {length} exceeds {MAX_PACKET_BYTES}")
            packet = self._file.read(length)
            if len(packet) < length:
                raise Truncated(f"stream record {index}: {len(packet)} of {length} bytes present")
            yield packet
            index += 1

    def __iter__(self) -> Iterator[Message]:
        for index, packet in enumerate(self.iter_bytes()):
            try:
                yield decode(packet)
            except UnknownKind as exc:
                if self.skip_unknown:
                    continue
                raise UnknownKind(f"stream record {index}: {exc}", kind=exc.kind) from exc
            except ProtocolError as exc:
                # Same class so callers can still dispatch on it; the text gains the record index.
                raise _with_prefix(exc, f"stream record {index}: ") from exc

    def close(self) -> None:
        """Close the file if this reader opened it."""
        if self._owned and not self._file.closed:
            self._file.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def _with_prefix(exc: ProtocolError, prefix: str) -> ProtocolError:
    new = exc.__class__.__new__(exc.__class__)
    ProtocolError.__init__(new, prefix + str(exc))
    new.__dict__.update(exc.__dict__)  # keep .version / .kind attributes
    return new
