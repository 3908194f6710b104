"""Packet encoding and decoding.

Packet layout (protocol version 5; version 4 is the same bytes)::

    offset  size  field
    0       4     magic     b"SKC\\0"
    4       2     version   u16 little-endian, PROTOCOL_VERSION
    6       1     kind      u8, MessageKind
    7       1     reserved  u8, must be 0
    8       ...   body      one msgpack map (string keys = dataclass field names), nothing after it

except a CaptureFrame (version 4), whose two images follow a short msgpack map instead of inside it,
so that a sender writes them once and a receiver reads them where they are (no copy)::

    8       4     meta_len  u32 little-endian
    12      ...   meta      msgpack map: the fields, the images as {"dtype", "shape"} only
    12+n    ...   depth_mm  the (H, W) depth image's bytes, then color_rgb's (H, W, 3), nothing after

Arrays travel as ``{"dtype": "<i2", "shape": [M, 3], "codec": "raw" | "zlib", "data": <bin>}``:
``data`` is the C-order little-endian bytes, deflated (zlib) when that is smaller, which the encoder
decides per array.  The dtype must be in :data:`ALLOWED_ARRAY_DTYPES` *and* equal the field's wire
dtype.  No pickle, no msgpack ext types.  Inflation is bounded by the declared size (no zip bombs).

Version 2 quantizes on the wire (:mod:`protocol.quant`): the model's points travel as ``points_q``
(M, 3) int16 in 2^-12 m steps and its normals as ``normals_oct`` (M, 2) int8 octahedral codes; a
frame's poses as ``rotations_q`` (L, 4) int16 quaternions (largest component +32767) and
``translations_q`` (L, 3) int32 in 2^-16 m steps.  Messages hold the dequantized values, so the round
trip is exact.  Decoding is defensive: sizes are checked against the limits before allocating,
msgpack runs with explicit ``max_*_len`` limits, and every failure is a :class:`ProtocolError`:

* short header / incomplete msgpack body -> :class:`Truncated`
* bytes after the msgpack body           -> :class:`InvalidField` ("trailing bytes")
* declared lengths over the limits       -> :class:`LimitExceeded`
* anything else malformed                -> :class:`InvalidField`

Decoded arrays are read-only zero-copy views into the body bytes (see :mod:`protocol.messages`).
The body map must have exactly the expected keys: unknown keys are rejected, since adding a field
requires a version bump.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Callable
from typing import Any, TypeVar

import msgpack
import numpy as np
from numpy.typing import NDArray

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
    HEADER_SIZE,
    MAGIC,
    MAX_LINKS,
    MAX_MAP_BYTES,
    MAX_PACKET_BYTES,
    MAX_POINTS,
    PROTOCOL_VERSION,
    READABLE_VERSIONS,
)
from .messages import (
    F64,
    U8,
    U16,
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
from .quant import (
    dequantize_normals,
    dequantize_points,
    dequantize_poses,
    quantize_normals,
    quantize_points,
)

__all__ = ["CAPTURE_TAG_SIZE", "capture_tag", "decode", "encode", "parse_capture_tag", "peek_kind"]

_HEADER = struct.Struct("<4sHBB")
assert _HEADER.size == HEADER_SIZE

# msgpack-level limits: generous relative to the message limits so that most violations reach the
# field validators (clearer messages), yet small enough that no declared length can blow up memory.
_MP_MAX_STR = 256  # bytes; 64 chars of 4-byte UTF-8
_MP_MAX_BIN = MAX_MAP_BYTES  # largest single blob (the biggest point array, 500k x 3 x f4, is 6 MB)
_MP_MAX_ARRAY = 1024
_MP_MAX_MAP = 256
_MAX_NDIM = 3
_M = TypeVar("_M", ModelPacket, FramePacket, ControlMessage, StatsMessage, CaptureFrame, RigInfo)
_MAX_DIM = max(MAX_POINTS, MAX_MAP_BYTES)
_ZLIB_LEVEL = 9  # arrays are small or sent once (the model), so the best ratio is affordable
I8: np.dtype[np.int8] = np.dtype("|i1")
I16: np.dtype[np.int16] = np.dtype("<i2")
I32: np.dtype[np.int32] = np.dtype("<i4")


# --------------------------------------------------------------------------------------------------
# Header
# --------------------------------------------------------------------------------------------------


def _header_kind(data: object) -> int:
    """Validate the 8-byte header of ``data`` and return the raw kind byte."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise InvalidField(f"packet: expected bytes, got {type(data).__name__}")
    if len(data) < HEADER_SIZE:
        raise Truncated(f"packet: {len(data)} bytes is shorter than the {HEADER_SIZE}-byte header")
    magic, version, kind, reserved = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise BadMagic(f"packet: bad magic {bytes(magic)!r}, expected {MAGIC!r}")
    if version not in READABLE_VERSIONS:
        raise UnsupportedVersion(
            f"packet: protocol version {version} is not supported (this reader reads "
            f"{', '.join(map(str, READABLE_VERSIONS))})",
            version=version,
        )
    if reserved != 0:
        raise InvalidField(f"packet: reserved header byte is {reserved}, expected 0")
    return int(kind)


def peek_kind(data: bytes | bytearray | memoryview) -> MessageKind | int:
    """Return the message kind from the header only (no body parsing).

    Returns a :class:`MessageKind` for known kinds and the raw ``int`` for kinds this version does not
    know.  Raises :class:`Truncated`, :class:`BadMagic`, :class:`UnsupportedVersion` or
    :class:`InvalidField` for a bad header.
    """
    kind = _header_kind(data)
    try:
        return MessageKind(kind)
    except ValueError:
        return kind


# --------------------------------------------------------------------------------------------------
# Encoding
# --------------------------------------------------------------------------------------------------


def _enc_array(arr: NDArray[Any]) -> dict[str, Any]:
    # Messages only hold canonical little-endian C-contiguous arrays, so tobytes() is the wire format.
    raw = np.ascontiguousarray(arr, dtype=arr.dtype.newbyteorder("<")).tobytes(order="C")
    packed = zlib.compress(raw, _ZLIB_LEVEL)
    codec, data = ("zlib", packed) if len(packed) < len(raw) else ("raw", raw)
    return {"dtype": arr.dtype.str, "shape": list(arr.shape), "codec": codec, "data": data}


def _enc_link(link: LinkSpec, array: Callable[[NDArray[Any]], dict[str, Any]] = _enc_array) -> dict[str, Any]:
    return {
        "name": link.name,
        "parent": link.parent,
        "joint_m": array(link.joint_m),
        "axis": array(link.axis),
        "length_m": link.length_m,
        "radius_m": link.radius_m,
    }


def _enc_model(msg: ModelPacket) -> dict[str, Any]:
    return {
        "epoch": msg.epoch,
        "site": msg.site,
        "fps": msg.fps,
        "raw_bytes_per_frame": msg.raw_bytes_per_frame,
        "links": [_enc_link(link) for link in msg.links],
        "point_link": _enc_array(msg.point_link),
        "points_q": _enc_array(quantize_points("ModelPacket.points_link", msg.points_link)),
        "colors": _enc_array(msg.colors),
        "normals_oct": _enc_array(quantize_normals(msg.normals_link)),
    }


def _enc_residual(rmap: ResidualMap) -> dict[str, Any]:
    return {
        "link": rmap.link,
        "channel": rmap.channel,
        "codec": rmap.codec,
        "height": rmap.height,
        "width": rmap.width,
        "dtype": rmap.dtype,
        "channels": rmap.channels,
        "scale": rmap.scale,
        "data": rmap.data,
    }


def _enc_frame(msg: FramePacket) -> dict[str, Any]:
    rot_q, trans_q = msg.pose_codes()
    return {
        "epoch": msg.epoch,
        "seq": msg.seq,
        "capture_time_s": msg.capture_time_s,
        "rotations_q": _enc_array(rot_q),
        "translations_q": _enc_array(trans_q),
        "residual_level": msg.residual_level,
        "flags": msg.flags,
        "residuals": [_enc_residual(r) for r in msg.residuals],
    }


def _enc_control(msg: ControlMessage) -> dict[str, Any]:
    return {"command": msg.command, "value": msg.value, "site": msg.site}


def _enc_stats(msg: StatsMessage) -> dict[str, Any]:
    # Sorted keys make the bytes independent of dict insertion order (deterministic golden files).
    return {"site": msg.site, "seq": msg.seq, "values": {k: msg.values[k] for k in sorted(msg.values)}}


# Live capture side (issue 5): CaptureFrame and RigInfo.  Their arrays always travel raw (no
# deflate): a 640x480 depth + colour frame is 1.5 MB that must be packed ~150 times a second, and
# zlib costs ~20 ms per MB; these helpers are private to the two kinds so the stream kinds' array
# encoding can evolve on its own.


def _enc_raw(arr: NDArray[Any]) -> dict[str, Any]:
    # msgpack packs any buffer as bin: a flat view of the (C-contiguous) array saves one copy.
    return {"dtype": arr.dtype.str, "shape": list(arr.shape), "data": arr.data.cast("B")}


_U32 = struct.Struct("<I")


def _enc_capture_frame(msg: CaptureFrame) -> bytes:
    """Version 4: meta_len, the msgpack map of the fields, then both images' bytes (one copy)."""
    meta = msgpack.packb(
        {
            "cluster": msg.cluster,
            "frame": msg.frame,
            "step": msg.step,
            "capture_time_s": msg.capture_time_s,
            "depth_mm": {"dtype": msg.depth_mm.dtype.str, "shape": list(msg.depth_mm.shape)},
            "color_rgb": {"dtype": msg.color_rgb.dtype.str, "shape": list(msg.color_rgb.shape)},
        },
        use_bin_type=True,
    )
    header = _HEADER.pack(MAGIC, PROTOCOL_VERSION, int(msg.kind), 0)
    return b"".join(
        (header, _U32.pack(len(meta)), meta, msg.depth_mm.data.cast("B"), msg.color_rgb.data.cast("B"))
    )


def _enc_rig(msg: RigInfo) -> dict[str, Any]:
    cams = [
        {
            "name": c.name,
            "fx": c.fx,
            "fy": c.fy,
            "cx": c.cx,
            "cy": c.cy,
            "width": c.width,
            "height": c.height,
            "T_world_camera": _enc_raw(c.T_world_camera),
        }
        for c in msg.cameras
    ]
    return {
        "site": msg.site,
        "fps": msg.fps,
        "frame_count": msg.frame_count,
        "cameras": cams,
        "skeleton": [_enc_link(link, _enc_raw) for link in msg.skeleton],
        "skeleton_frame": msg.skeleton_frame,
    }


def encode(msg: Message) -> bytes:
    """Serialise ``msg`` to one packet (header + msgpack body).

    Re-validates the message first.  Raises :class:`InvalidField` for a non-message or invalid field and
    :class:`LimitExceeded` if the packet would exceed :data:`MAX_PACKET_BYTES`.
    """
    body: dict[str, Any]
    if isinstance(msg, ModelPacket):
        msg.validate()
        body = _enc_model(msg)
    elif isinstance(msg, FramePacket):
        msg.validate()
        body = _enc_frame(msg)
    elif isinstance(msg, ControlMessage):
        msg.validate()
        body = _enc_control(msg)
    elif isinstance(msg, StatsMessage):
        msg.validate()
        body = _enc_stats(msg)
    elif isinstance(msg, CaptureFrame):
        msg.validate()
        packet = _enc_capture_frame(msg)
        if len(packet) > MAX_PACKET_BYTES:
            raise LimitExceeded(f"CaptureFrame: packet of {len(packet)} bytes exceeds {MAX_PACKET_BYTES}")
        return packet
    elif isinstance(msg, RigInfo):
        msg.validate()
        body = _enc_rig(msg)
    else:
        raise InvalidField(f"encode: expected a protocol message, got {type(msg).__name__}")
    payload: bytes = msgpack.packb(body, use_bin_type=True)
    size = HEADER_SIZE + len(payload)
    if size > MAX_PACKET_BYTES:
        raise LimitExceeded(f"{type(msg).__name__}: packet of {size} bytes exceeds {MAX_PACKET_BYTES}")
    return _HEADER.pack(MAGIC, PROTOCOL_VERSION, int(msg.kind), 0) + payload


# --------------------------------------------------------------------------------------------------
# Decoding
# --------------------------------------------------------------------------------------------------


def _unpack_body(body: bytes | bytearray | memoryview) -> Any:
    try:
        return msgpack.unpackb(
            body,
            raw=False,
            strict_map_key=True,
            use_list=True,
            max_str_len=_MP_MAX_STR,
            max_bin_len=_MP_MAX_BIN,
            max_array_len=_MP_MAX_ARRAY,
            max_map_len=_MP_MAX_MAP,
            max_ext_len=0,
        )
    except msgpack.ExtraData:
        raise InvalidField("packet: trailing bytes after the msgpack body") from None
    except msgpack.OutOfData:
        raise Truncated("packet: msgpack body is incomplete") from None
    except UnicodeDecodeError:
        raise InvalidField("packet: msgpack string is not valid UTF-8") from None
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        text = str(exc)
        if "incomplete" in text:
            raise Truncated("packet: msgpack body is incomplete") from None
        if "exceeds max_" in text:
            raise LimitExceeded(f"packet: msgpack {text}") from None
        raise InvalidField(
            f"packet: malformed msgpack body ({type(exc).__name__}: {text or 'no detail'})"
        ) from None


def _fields(obj: Any, where: str, keys: tuple[str, ...]) -> dict[str, Any]:
    """Return ``obj`` as a dict after checking it is a map with exactly ``keys``."""
    if not isinstance(obj, dict):
        raise InvalidField(f"{where}: expected a map, got {type(obj).__name__}")
    if obj.keys() != set(keys):
        missing = sorted(set(keys) - obj.keys())
        extra = sorted(str(k) for k in obj.keys() - set(keys))
        raise InvalidField(f"{where}: missing keys {missing}, unexpected keys {extra}")
    return obj


def _element_count(shape: Any, where: str) -> int:
    """The element count of a wire shape: a list of at most _MAX_NDIM ints in [0, _MAX_DIM]."""
    if not isinstance(shape, list) or len(shape) > _MAX_NDIM:
        raise InvalidField(f"{where}.shape: expected a list of at most {_MAX_NDIM} ints")
    count = 1
    for dim in shape:
        if not isinstance(dim, int) or isinstance(dim, bool) or dim < 0:
            raise InvalidField(f"{where}.shape: {shape!r} must contain non-negative ints")
        if dim > _MAX_DIM:
            raise LimitExceeded(f"{where}.shape: dimension {dim} exceeds {_MAX_DIM}")
        count *= dim
    return count


def _dec_array(obj: Any, where: str, dtype: np.dtype[Any]) -> NDArray[Any]:
    """Decode an array map into a read-only view, checking dtype allow-list and byte length."""
    d = _fields(obj, where, ("dtype", "shape", "codec", "data"))
    dt, shape, codec, data = d["dtype"], d["shape"], d["codec"], d["data"]
    if not isinstance(dt, str) or dt not in ALLOWED_ARRAY_DTYPES:
        raise InvalidField(f"{where}.dtype: {dt!r} is not an allowed array dtype")
    if dt != dtype.str:
        raise InvalidField(f"{where}.dtype: {dt!r}, expected {dtype.str!r}")
    count = _element_count(shape, where)
    if not isinstance(data, bytes):
        raise InvalidField(f"{where}.data: expected bin, got {type(data).__name__}")
    # Python ints: no overflow, and the check happens before numpy touches the buffer.
    want = count * dtype.itemsize
    if codec == "zlib":
        if want > _MP_MAX_BIN:
            raise LimitExceeded(f"{where}: {want} inflated bytes exceed {_MP_MAX_BIN}")
        inflater = zlib.decompressobj()
        try:
            # At most want + 1 bytes come out, so a hostile stream cannot inflate beyond the limit.
            data = inflater.decompress(data, want + 1)
        except zlib.error as exc:
            raise InvalidField(f"{where}.data: corrupt zlib data ({exc})") from None
        if not inflater.eof or inflater.unconsumed_tail or inflater.unused_data:
            raise InvalidField(f"{where}.data: zlib data does not inflate to exactly {want} bytes")
    elif codec != "raw":
        raise InvalidField(f"{where}.codec: {codec!r}, expected 'raw' or 'zlib'")
    if len(data) != want:
        raise InvalidField(
            f"{where}.data: {len(data)} bytes, expected {count} x {dtype.itemsize} for shape {shape}"
        )
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def _list(obj: Any, where: str) -> list[Any]:
    if not isinstance(obj, list):
        raise InvalidField(f"{where}: expected a list, got {type(obj).__name__}")
    return obj


def _dec_model(body: Any) -> ModelPacket:
    w = "ModelPacket"
    d = _fields(
        body,
        w,
        (
            "epoch",
            "site",
            "fps",
            "raw_bytes_per_frame",
            "links",
            "point_link",
            "points_q",
            "colors",
            "normals_oct",
        ),
    )
    links = []
    for i, item in enumerate(_list(d["links"], f"{w}.links")):
        lw = f"{w}.links[{i}]"
        ld = _fields(item, lw, ("name", "parent", "joint_m", "axis", "length_m", "radius_m"))
        links.append(
            LinkSpec(
                name=ld["name"],
                parent=ld["parent"],
                joint_m=_dec_array(ld["joint_m"], f"{lw}.joint_m", F64),
                axis=_dec_array(ld["axis"], f"{lw}.axis", F64),
                length_m=ld["length_m"],
                radius_m=ld["radius_m"],
            )
        )
    return ModelPacket(
        epoch=d["epoch"],
        site=d["site"],
        fps=d["fps"],
        raw_bytes_per_frame=d["raw_bytes_per_frame"],
        links=tuple(links),
        point_link=_dec_array(d["point_link"], f"{w}.point_link", U8),
        points_link=dequantize_points(_points_q(d["points_q"], w)),
        colors=_dec_array(d["colors"], f"{w}.colors", U8),
        normals_link=dequantize_normals(_normals_oct(d["normals_oct"], w)),
    )


def _points_q(obj: Any, w: str) -> NDArray[np.int16]:
    q = _dec_array(obj, f"{w}.points_q", I16)
    if q.ndim != 2 or q.shape[1] != 3:
        raise InvalidField(f"{w}.points_q: shape {q.shape}, expected (*, 3)")
    if q.shape[0] > MAX_POINTS:
        raise LimitExceeded(f"{w}.points_q: {q.shape[0]} points exceed the maximum {MAX_POINTS}")
    return q


def _normals_oct(obj: Any, w: str) -> NDArray[np.int8]:
    q = _dec_array(obj, f"{w}.normals_oct", I8)
    if q.ndim != 2 or q.shape[1] != 2:
        raise InvalidField(f"{w}.normals_oct: shape {q.shape}, expected (*, 2)")
    if q.size and int(np.abs(q.astype(np.int16)).max()) > 127:
        raise InvalidField(f"{w}.normals_oct: code -128 is outside [-127, 127]")
    return q


def _poses(rot: Any, trans: Any, w: str) -> NDArray[np.float32]:
    rq = _dec_array(rot, f"{w}.rotations_q", I16)
    tq = _dec_array(trans, f"{w}.translations_q", I32)
    if rq.ndim != 2 or rq.shape[1] != 4 or tq.ndim != 2 or tq.shape[1] != 3 or len(rq) != len(tq):
        raise InvalidField(f"{w}.poses: rotations_q {rq.shape} and translations_q {tq.shape} do not match")
    if len(rq) > MAX_LINKS:
        raise LimitExceeded(f"{w}.poses: {len(rq)} poses exceed the maximum {MAX_LINKS}")
    return dequantize_poses(f"{w}.poses", rq, tq)


def _dec_frame(body: Any) -> FramePacket:
    w = "FramePacket"
    keys = ("epoch", "seq", "capture_time_s", "rotations_q", "translations_q", "residual_level", "flags")
    d = _fields(body, w, (*keys, "residuals"))
    residuals = []
    for i, item in enumerate(_list(d["residuals"], f"{w}.residuals")):
        rd = _fields(
            item,
            f"{w}.residuals[{i}]",
            ("link", "channel", "codec", "height", "width", "dtype", "channels", "scale", "data"),
        )
        residuals.append(ResidualMap(**rd))
    return FramePacket(
        epoch=d["epoch"],
        seq=d["seq"],
        capture_time_s=d["capture_time_s"],
        poses=_poses(d["rotations_q"], d["translations_q"], w),
        residual_level=d["residual_level"],
        flags=d["flags"],
        residuals=tuple(residuals),
    )


def _dec_control(body: Any) -> ControlMessage:
    d = _fields(body, "ControlMessage", ("command", "value", "site"))
    return ControlMessage(**d)


def _dec_stats(body: Any) -> StatsMessage:
    d = _fields(body, "StatsMessage", ("site", "seq", "values"))
    return StatsMessage(**d)


def _dec_raw(obj: Any, where: str, dtype: np.dtype[Any]) -> NDArray[Any]:
    """Decode a raw array map into a read-only view: exact dtype, shape and byte length."""
    d = _fields(obj, where, ("dtype", "shape", "data"))
    dt, shape, data = d["dtype"], d["shape"], d["data"]
    if dt != dtype.str:
        raise InvalidField(f"{where}.dtype: {dt!r}, expected {dtype.str!r}")
    count = _element_count(shape, where)
    if not isinstance(data, bytes):
        raise InvalidField(f"{where}.data: expected bin, got {type(data).__name__}")
    if len(data) != count * dtype.itemsize:
        raise InvalidField(
            f"{where}.data: {len(data)} bytes, expected {count} x {dtype.itemsize} for shape {shape}"
        )
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def _dec_capture_packet(data: memoryview) -> CaptureFrame:
    """Version 4's CaptureFrame: the meta map, then the images as read-only views of `data`."""
    w = "CaptureFrame"
    if len(data) < HEADER_SIZE + _U32.size:
        raise Truncated(f"{w}: {len(data)} bytes hold no meta length")
    (n,) = _U32.unpack_from(data, HEADER_SIZE)
    start = HEADER_SIZE + _U32.size
    if n > len(data) - start:
        raise Truncated(f"{w}: a meta map of {n} bytes does not fit in {len(data) - start}")
    d = _fields(_unpack_body(data[start : start + n]), w, _CAPTURE_KEYS)
    offset = start + n
    images = {}
    for key, dtype in (("depth_mm", U16), ("color_rgb", U8)):
        spec = _fields(d[key], f"{w}.{key}", ("dtype", "shape"))
        if spec["dtype"] != dtype.str:
            raise InvalidField(f"{w}.{key}.dtype: {spec['dtype']!r}, expected {dtype.str!r}")
        count = _element_count(spec["shape"], f"{w}.{key}")
        size = count * dtype.itemsize
        if size > len(data) - offset:
            raise Truncated(f"{w}.{key}: {size} bytes declared, {len(data) - offset} left in the packet")
        images[key] = np.frombuffer(data, dtype=dtype, count=count, offset=offset).reshape(spec["shape"])
        offset += size
    if offset != len(data):
        raise InvalidField(f"{w}: {len(data) - offset} trailing bytes after the images")
    try:
        return CaptureFrame(
            cluster=d["cluster"], frame=d["frame"], step=d["step"], capture_time_s=d["capture_time_s"],
            depth_mm=images["depth_mm"], color_rgb=images["color_rgb"],
        )  # fmt: skip
    except ProtocolError:
        raise
    except (TypeError, ValueError, OverflowError) as exc:  # defence in depth: never leak a raw error
        raise InvalidField(f"{w}: invalid body ({type(exc).__name__}: {exc})") from None


_CAPTURE_KEYS = ("cluster", "frame", "step", "capture_time_s", "depth_mm", "color_rgb")


def _dec_rig(body: Any) -> RigInfo:
    w = "RigInfo"
    d = _fields(body, w, ("site", "fps", "frame_count", "cameras", "skeleton", "skeleton_frame"))
    cams = []
    for i, item in enumerate(_list(d["cameras"], f"{w}.cameras")):
        cw = f"{w}.cameras[{i}]"
        cd = _fields(item, cw, ("name", "fx", "fy", "cx", "cy", "width", "height", "T_world_camera"))
        cd["T_world_camera"] = _dec_raw(cd["T_world_camera"], f"{cw}.T_world_camera", F64)
        cams.append(RigCamera(**cd))
    links = []
    for i, item in enumerate(_list(d["skeleton"], f"{w}.skeleton")):
        lw = f"{w}.skeleton[{i}]"
        ld = _fields(item, lw, ("name", "parent", "joint_m", "axis", "length_m", "radius_m"))
        ld["joint_m"] = _dec_raw(ld["joint_m"], f"{lw}.joint_m", F64)
        ld["axis"] = _dec_raw(ld["axis"], f"{lw}.axis", F64)
        links.append(LinkSpec(**ld))
    return RigInfo(
        site=d["site"],
        fps=d["fps"],
        frame_count=d["frame_count"],
        cameras=tuple(cams),
        skeleton=tuple(links),
        skeleton_frame=d["skeleton_frame"],
    )


_DECODERS: dict[MessageKind, Callable[[Any], Message]] = {
    MessageKind.MODEL: _dec_model,
    MessageKind.FRAME: _dec_frame,
    MessageKind.CONTROL: _dec_control,
    MessageKind.STATS: _dec_stats,
    MessageKind.RIG: _dec_rig,
}


def decode_as(data: bytes | bytearray | memoryview, kind: type[_M]) -> _M:
    """:func:`decode`, then check the message is a ``kind``: :class:`InvalidField` if it is not (a
    valid packet on the wrong topic)."""
    msg = decode(data)
    if not isinstance(msg, kind):
        raise InvalidField(f"a {type(msg).__name__} where a {kind.__name__} was expected")
    return msg


def decode(data: bytes | bytearray | memoryview) -> Message:
    """Parse one packet into its message.

    Raises a :class:`ProtocolError` subclass (and nothing else) for any invalid input; a valid header
    with a kind unknown to this version raises :class:`UnknownKind` (catch it to skip the packet).
    """
    kind = _header_kind(data)
    if len(data) > MAX_PACKET_BYTES:
        raise LimitExceeded(f"packet: {len(data)} bytes exceed the maximum {MAX_PACKET_BYTES}")
    try:
        mkind = MessageKind(kind)
    except ValueError:
        raise UnknownKind(f"packet: unknown message kind {kind}", kind=kind) from None
    if mkind == MessageKind.CAPTURE_FRAME:
        return _dec_capture_packet(memoryview(data))
    body = _unpack_body(memoryview(data)[HEADER_SIZE:])
    try:
        msg = _DECODERS[mkind](body)
    except ProtocolError:
        raise
    except (TypeError, ValueError, OverflowError) as exc:  # defence in depth: never leak a raw error
        raise InvalidField(f"{mkind.name.title()}: invalid body ({type(exc).__name__}: {exc})") from None
    version = _HEADER.unpack_from(data)[1]
    if version < 6 and isinstance(msg, FramePacket) and msg.flags & FrameFlags.DELTA:
        raise InvalidField(
            f"FramePacket.flags: DELTA in a version-{version} packet (delta frames are version 6)"
        )
    if version < 6 and isinstance(msg, FramePacket) and any(r.channel == "delta" for r in msg.residuals):
        raise InvalidField(f"ResidualMap.channel: a delta map in a version-{version} packet")
    if version < 6 and isinstance(msg, ControlMessage) and msg.command == "request_keyframe":
        raise InvalidField(f"ControlMessage.command: request_keyframe in a version-{version} packet")
    return msg


# --------------------------------------------------------------------------------------------------
# Capture tag: a CaptureFrame's time step and frame in 16 bytes, sent beside the packet (as the
# transport's attachment) so a receiver can group and drop frames without copying or parsing the
# 1.5 MB packets it will not use.  The packet stays authoritative: receivers check that it agrees.
# --------------------------------------------------------------------------------------------------

_TAG = struct.Struct("<4sQI")
_TAG_MAGIC = b"SKCT"
CAPTURE_TAG_SIZE = _TAG.size


def capture_tag(msg: CaptureFrame) -> bytes:
    """16 bytes: magic ``SKCT``, ``step`` u64, ``frame`` u32 (little-endian)."""
    return _TAG.pack(_TAG_MAGIC, msg.step, msg.frame)


def parse_capture_tag(data: bytes | bytearray | memoryview) -> tuple[int, int]:
    """``(step, frame)`` of a capture tag; :class:`Truncated`/:class:`BadMagic` for anything else."""
    if len(data) != _TAG.size:
        raise Truncated(f"capture tag: {len(data)} bytes, expected {_TAG.size}")
    magic, step, frame = _TAG.unpack(data)
    if magic != _TAG_MAGIC:
        raise BadMagic(f"capture tag: bad magic {bytes(magic)!r}")
    return int(step), int(frame)
