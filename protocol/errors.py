"""Typed error family of the skelcomp wire protocol.

Every failure to encode, decode or frame a packet raises a subclass of :class:`ProtocolError`, so a
reader can guard a network loop with a single ``except ProtocolError`` and never see a raw
``msgpack``/``numpy``/``struct`` exception.  ``ProtocolError`` derives from ``ValueError`` because all of
these are "bad value" conditions from the caller's point of view.
"""

from __future__ import annotations

__all__ = [
    "BadMagic",
    "InvalidField",
    "LimitExceeded",
    "ProtocolError",
    "Truncated",
    "UnknownKind",
    "UnsupportedVersion",
]


class ProtocolError(ValueError):
    """Base class of every error raised by :mod:`protocol`."""


class BadMagic(ProtocolError):
    """The packet (or ``.skc`` stream file) does not start with the expected magic bytes."""


class UnsupportedVersion(ProtocolError):
    """The header carries a protocol version other than :data:`protocol.PROTOCOL_VERSION`.

    ``version`` is the version found on the wire (older or newer), or ``None`` if unknown.
    """

    def __init__(self, message: str, version: int | None = None) -> None:
        super().__init__(message)
        self.version = version


class UnknownKind(ProtocolError):
    """A well-formed header whose message kind this protocol version does not know.

    Readers that want forward compatibility catch this and skip the packet; ``kind`` is the raw
    kind byte from the header.
    """

    def __init__(self, message: str, kind: int | None = None) -> None:
        super().__init__(message)
        self.kind = kind


class Truncated(ProtocolError):
    """The input ends before the header, the msgpack body or a stream record is complete."""


class LimitExceeded(ProtocolError):
    """A size or count exceeds one of the explicit ``MAX_*`` limits in :mod:`protocol.limits`."""


class InvalidField(ProtocolError):
    """A field has the wrong type, shape, dtype, range or a non-finite value (or the body is malformed)."""
