"""skelcomp wire protocol: the one place that turns messages into bytes and back.

Version 5 (PROTOCOL_VERSION; it also reads version 4, the same bytes: READABLE_VERSIONS).  Public API::

    encode(msg) -> bytes            decode(data) -> Message          peek_kind(data) -> MessageKind | int
    decode_as(data, FramePacket) -> FramePacket  (InvalidField for a valid packet of another kind)
    ModelPacket / LinkSpec          FramePacket / ResidualMap        ControlMessage   StatsMessage
    CaptureFrame / RigInfo / RigCamera   (the live capture side: one cluster's images, the rig)
    StreamWriter / StreamReader     (``.skc`` files, see protocol.stream)
    ProtocolError > BadMagic, UnsupportedVersion, UnknownKind, Truncated, LimitExceeded, InvalidField

See :mod:`protocol.codec` for the byte layout and :mod:`protocol.limits` for every limit.
Only numpy and msgpack are imported here (no skelcomp_core, no transport).
"""

from __future__ import annotations

from .codec import CAPTURE_TAG_SIZE, capture_tag, decode, decode_as, encode, parse_capture_tag, peek_kind
from .errors import (
    BadMagic,
    InvalidField,
    LimitExceeded,
    ProtocolError,
    Truncated,
    UnknownKind,
    UnsupportedVersion,
)
from .limits import (
    ALLOWED_ARRAY_DTYPES,
    ATLAS_LINK,
    CONTROL_COMMANDS,
    HEADER_SIZE,
    MAGIC,
    MAX_CODEC_LEN,
    MAX_LINK_NAME_LEN,
    MAX_LINKS,
    MAX_MAP_BYTES,
    MAX_MAP_CELLS,
    MAX_MAP_DIM,
    MAX_MAPS,
    MAX_PACKET_BYTES,
    MAX_POINTS,
    MAX_SITE_LEN,
    MAX_STATS_KEY_LEN,
    MAX_STATS_KEYS,
    PROTOCOL_VERSION,
    READABLE_VERSIONS,
    RESIDUAL_CHANNELS,
    RESIDUAL_DTYPES,
    STREAM_MAGIC,
)
from .messages import (
    CaptureFrame,
    ControlMessage,
    FrameFlags,
    FramePacket,
    LinkSpec,
    Message,
    MessageKind,
    ModelPacket,
    ResidualMap,
    RigCamera,
    RigInfo,
    StatsMessage,
)
from .stream import StreamReader, StreamWriter

__all__ = [
    "ALLOWED_ARRAY_DTYPES",
    "ATLAS_LINK",
    "CAPTURE_TAG_SIZE",
    "CONTROL_COMMANDS",
    "HEADER_SIZE",
    "MAGIC",
    "MAX_CODEC_LEN",
    "MAX_LINKS",
    "MAX_LINK_NAME_LEN",
    "MAX_MAPS",
    "MAX_MAP_BYTES",
    "MAX_MAP_CELLS",
    "MAX_MAP_DIM",
    "MAX_PACKET_BYTES",
    "MAX_POINTS",
    "MAX_SITE_LEN",
    "MAX_STATS_KEYS",
    "MAX_STATS_KEY_LEN",
    "PROTOCOL_VERSION",
    "READABLE_VERSIONS",
    "RESIDUAL_CHANNELS",
    "RESIDUAL_DTYPES",
    "STREAM_MAGIC",
    "BadMagic",
    "CaptureFrame",
    "ControlMessage",
    "FrameFlags",
    "FramePacket",
    "InvalidField",
    "LimitExceeded",
    "LinkSpec",
    "Message",
    "MessageKind",
    "ModelPacket",
    "ProtocolError",
    "ResidualMap",
    "RigCamera",
    "RigInfo",
    "StatsMessage",
    "StreamReader",
    "StreamWriter",
    "Truncated",
    "UnknownKind",
    "UnsupportedVersion",
    "capture_tag",
    "decode",
    "decode_as",
    "encode",
    "parse_capture_tag",
    "peek_kind",
]
