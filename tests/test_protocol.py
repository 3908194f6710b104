"""Tests of the wire protocol package ``protocol``.

Golden files: ``tests/golden/<kind>.bin`` hold the exact bytes of the deterministic example messages
built by :func:`examples` below.  The golden test asserts ``encode(example) == golden`` and
``decode(golden) == example``.  After an *intentional* wire-format change, regenerate them with::

    SKC_UPDATE_GOLDEN=1 .venv/bin/python -m pytest tests/test_protocol.py -k golden

and bump ``PROTOCOL_VERSION`` if old readers can no longer parse the new bytes.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import struct
import zlib
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

import protocol as p
import protocol.mapcodec as mapcodec
import protocol.quant as q
from protocol import (
    BadMagic,
    ControlMessage,
    FramePacket,
    InvalidField,
    LimitExceeded,
    LinkSpec,
    MessageKind,
    ModelPacket,
    ProtocolError,
    ResidualMap,
    StatsMessage,
    StreamReader,
    StreamWriter,
    Truncated,
    UnknownKind,
    UnsupportedVersion,
    decode,
    decode_as,
    encode,
    peek_kind,
)

GOLDEN_DIR = Path(__file__).parent / "golden"


# --------------------------------------------------------------------------------------------------
# Deterministic example messages
# --------------------------------------------------------------------------------------------------


def _unit_rows(a: np.ndarray) -> np.ndarray:
    out: np.ndarray = a / np.linalg.norm(a, axis=-1, keepdims=True)
    return out


def example_model() -> ModelPacket:
    links = (
        LinkSpec("torso", -1, np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 1.0]), 0.5, 0.15),
        LinkSpec("head", 0, np.array([0.0, 0.0, 1.5]), np.array([0.0, 0.0, 1.0]), 0.25, 0.1),
        LinkSpec("l_upper_arm", 0, np.array([0.2, 0.0, 1.4]), np.array([1.0, 0.0, 0.0]), 0.3, 0.05),
    )
    pts = np.arange(15, dtype=np.float32).reshape(5, 3) * np.float32(0.01)
    normals = _unit_rows(np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [0, 1, 1]], dtype=np.float64))
    return ModelPacket(
        epoch=7,
        site="lab-a",
        fps=30.0,
        raw_bytes_per_frame=640 * 480 * 15,
        links=links,
        point_link=np.array([0, 0, 1, 2, 2], dtype=np.uint8),
        points_link=pts,
        colors=np.array(
            [[255, 0, 0], [0, 255, 0], [0, 0, 255], [10, 20, 30], [200, 100, 50]], dtype=np.uint8
        ),
        normals_link=normals.astype(np.float32),
    )


def _pose(tx: float) -> np.ndarray:
    t = np.eye(4, dtype=np.float32)
    t[:3, 3] = (tx, 0.5, 1.25)
    return t


def example_frame() -> FramePacket:
    depth = np.array([[1, -2, 3], [-4, 5, -6]], dtype="<i2")
    return FramePacket(
        epoch=7,
        seq=1234,
        capture_time_s=1_700_000_000.125,
        poses=np.stack([_pose(0.0), _pose(0.25), _pose(-0.5)]),
        residual_level=37.5,
        flags=int(p.FrameFlags.DEGRADED),
        residuals=(
            ResidualMap(0, "depth", "raw", 2, 3, "<i2", 1, 0.001, depth.tobytes()),
            ResidualMap(2, "color", "png", 8, 8, "|u1", 3, 1.0, b"\x89PNG\r\n\x1a\nfake-png-payload"),
        ),
    )


def example_control() -> ControlMessage:
    return ControlMessage(command="set_residual_level", value=42.5, site="lab-b")


def example_stats() -> StatsMessage:
    return StatsMessage(site="lab-a", seq=99, values={"ratio": 41.25, "encode_ms": 7.5, "fps": 29.97})


def examples() -> dict[str, p.Message]:
    return {
        "model": example_model(),
        "frame": example_frame(),
        "control": example_control(),
        "stats": example_stats(),
    }


def version_6_examples() -> dict[str, p.Message]:
    """Messages new in version 6: a delta frame (one zdelta map of its depth codes with KEEP cells,
    the new depths' offsets and the new colours) and the control request_keyframe."""
    depth = np.array([[-32767, 40, -32768], [-32767, -32767, -7]], dtype="<i2")
    offset = np.array([[255, 0x12, 255], [255, 255, 0xEE]], dtype="|u1")
    color = np.array([[0x00A0B0C0, 0x00223344, 0xFFFFFFFF], [0xFFFFFFFF, 0x00010203, 0xFFFFFFFF]], "<u4")
    delta = mapcodec.DELTA.encode(depth, offset, color)
    return {
        "delta_frame": FramePacket(
            epoch=7,
            seq=1235,
            capture_time_s=1_700_000_000.1875,
            poses=np.stack([_pose(0.0), _pose(0.25), _pose(-0.5)]),
            residual_level=100.0,
            flags=int(p.FrameFlags.DELTA),
            residuals=(ResidualMap(p.ATLAS_LINK, "delta", "zdelta", 2, 3, "<i2", 1, 0.001, delta),),
        ),
        "request_keyframe": ControlMessage(command="request_keyframe", value=None, site="lab-b"),
    }


def assert_messages_equal(a: p.Message, b: p.Message) -> None:
    """Messages have a numpy-aware ``__eq__``; this adds a readable failure."""
    assert type(a) is type(b)
    assert a == b, f"{a!r}\n!=\n{b!r}"


def raw_packet(kind: int, body: Any, *, version: int = p.PROTOCOL_VERSION, reserved: int = 0) -> bytes:
    body_bytes: bytes = msgpack.packb(body, use_bin_type=True)
    return struct.pack("<4sHBB", p.MAGIC, version, kind, reserved) + body_bytes


def body_of(msg: p.Message) -> dict[str, Any]:
    body = msgpack.unpackb(encode(msg)[p.HEADER_SIZE :], raw=False)
    assert isinstance(body, dict)
    return body


def arr_map(a: np.ndarray, codec: str = "raw") -> dict[str, Any]:
    data = zlib.compress(a.tobytes()) if codec == "zlib" else a.tobytes()
    return {"dtype": a.dtype.str, "shape": list(a.shape), "codec": codec, "data": data}


# --------------------------------------------------------------------------------------------------
# Round trip and golden files
# --------------------------------------------------------------------------------------------------


ALL_EXAMPLES = ["model", "frame", "control", "stats", "delta_frame", "request_keyframe"]


@pytest.mark.parametrize("name", ALL_EXAMPLES)
def test_round_trip(name: str) -> None:
    msg = {**examples(), **version_6_examples()}[name]
    data = encode(msg)
    assert data[:4] == b"SKC\0"
    assert peek_kind(data) == msg.kind
    out = decode(data)
    assert_messages_equal(out, msg)
    assert encode(out) == data


@pytest.mark.parametrize("name", ALL_EXAMPLES)
def test_golden(name: str) -> None:
    msg = {**examples(), **version_6_examples()}[name]
    path = GOLDEN_DIR / f"{name}.bin"
    if os.environ.get("SKC_UPDATE_GOLDEN") == "1":
        GOLDEN_DIR.mkdir(exist_ok=True)
        path.write_bytes(encode(msg))
    golden = path.read_bytes()
    assert encode(msg) == golden
    assert_messages_equal(decode(golden), msg)
    assert msg.kind in MessageKind and (name not in examples() or MessageKind[name.upper()] == msg.kind)


def test_round_trip_other_control_values() -> None:
    for msg in (
        ControlMessage("set_live", True, "x"),
        ControlMessage("set_live", False, ""),
        ControlMessage("request_model", None, "lab-a"),
    ):
        assert_messages_equal(decode(encode(msg)), msg)


def test_decoded_arrays_are_read_only_and_exact() -> None:
    msg = example_model()
    out = decode(encode(msg))
    assert isinstance(out, ModelPacket)
    assert not out.points_link.flags.writeable
    assert out.points_link.dtype == np.dtype("<f4")
    assert np.array_equal(out.points_link, msg.points_link)
    with pytest.raises(ValueError):
        out.points_link[0, 0] = 1.0


def test_constructor_copies_writable_arrays() -> None:
    poses = np.stack([np.eye(4, dtype=np.float32)])
    frame = FramePacket(0, 0, 0.0, poses, 0.0, 0, ())
    poses[0, 0, 0] = 5.0
    assert frame.poses[0, 0, 0] == 1.0
    assert not frame.poses.flags.writeable


def test_equality_is_numpy_aware() -> None:
    assert example_model() == example_model()
    other = FramePacket(7, 1235, 0.0, example_frame().poses, 0.0, 0, ())
    assert example_frame() != other
    assert ControlMessage("set_live", True, "") != ControlMessage("set_residual_level", 1.0, "")


# --------------------------------------------------------------------------------------------------
# Version 2 wire quantization: within the stated step, idempotent, and compact
# --------------------------------------------------------------------------------------------------


def _random_poses(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    w, x, y, z = (q / np.linalg.norm(q, axis=1, keepdims=True)).T
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=1),
        ],
        axis=1,
    )
    T[:, :3, 3] = rng.uniform(-4.0, 4.0, size=(n, 3))
    return T


def test_pose_round_trip_within_the_quantization_step() -> None:
    T = _random_poses(60, seed=3)
    frame = FramePacket(1, 2, 0.5, T, 0.0, 0, ())
    got = frame.poses.astype(np.float64)
    # Translation: half of the 2^-16 m step (plus float32 rounding of a few-metre value).
    assert np.abs(got[:, :3, 3] - T[:, :3, 3]).max() <= q.TRANSLATION_STEP_M / 2 + 1e-6
    # Rotation: each entry within 1e-4, i.e. < 0.1 mm at 1 m from the link origin.
    err = np.abs(got[:, :3, :3] - T[:, :3, :3]).max()
    assert 1e-7 < err < 1e-4
    # Still a rotation, and the wire reproduces the snapped pose exactly (idempotent code).
    assert np.abs(np.einsum("lji,ljk->lik", got[:, :3, :3], got[:, :3, :3]) - np.eye(3)).max() < 1e-5
    out = decode(encode(frame))
    assert_messages_equal(out, frame)
    assert encode(out) == encode(frame)
    # A FramePacket keeps the codes of the poses it was given for its snapped poses: the code must
    # be a fixed point (quantize(dequantize(c)) == c), here on 20,000 random poses.
    codes = q.quantize_poses("T", _random_poses(20_000, seed=5))
    again = q.quantize_poses("T", q.dequantize_poses("T", *codes))
    assert np.array_equal(again[0], codes[0]) and np.array_equal(again[1], codes[1])


def test_model_round_trip_within_the_quantization_step() -> None:
    rng = np.random.default_rng(11)
    m = 4000
    pts = rng.uniform(-0.6, 0.6, size=(m, 3))
    normals = _unit_rows(rng.normal(size=(m, 3)))
    base = example_model()
    model = ModelPacket(
        **{
            **base.__dict__,
            "point_link": np.sort(rng.integers(0, 3, m)).astype(np.uint8),
            "points_link": pts,
            "colors": rng.integers(0, 256, (m, 3)).astype(np.uint8),
            "normals_link": normals,
        }
    )
    assert np.abs(model.points_link - pts).max() <= q.POINT_STEP_M / 2 + 1e-7
    assert q.POINT_STEP_M <= 0.001
    cos = (model.normals_link.astype(np.float64) * normals).sum(axis=1)
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 1.0
    data = encode(model)
    assert_messages_equal(decode(data), model)
    # int16 points, 2-byte normals, colours and link ids: at most 12 bytes a point before deflate.
    assert len(data) < 12 * m + 1000


def test_normals_code_is_idempotent_everywhere() -> None:
    rng = np.random.default_rng(5)
    n = _unit_rows(rng.normal(size=(20000, 3)))
    n = np.concatenate([n, np.eye(3), -np.eye(3), _unit_rows(np.array([[1.0, 1, 0], [0, -1, -1]]))])
    once = q.dequantize_normals(q.quantize_normals(n))
    assert np.array_equal(q.dequantize_normals(q.quantize_normals(once)), once)
    assert np.abs(np.linalg.norm(once, axis=1) - 1).max() < 1e-6


def test_quantization_rejects_what_it_cannot_carry() -> None:
    m = example_model().__dict__
    with pytest.raises(InvalidField, match="int16 point grid"):
        ModelPacket(**{**m, "points_link": np.full((5, 3), 9.0)})
    scaled = np.eye(4, dtype=np.float32)[None] * np.float32(2.0)
    scaled[0, 3, 3] = 1.0
    with pytest.raises(InvalidField, match="rigid"):
        FramePacket(0, 0, 0.0, scaled, 0.0, 0, ())
    mirror = np.diag([1.0, 1.0, -1.0, 1.0]).astype(np.float32)[None]
    with pytest.raises(InvalidField, match="det"):
        FramePacket(0, 0, 0.0, mirror, 0.0, 0, ())
    far = np.eye(4, dtype=np.float32)[None].copy()
    far[0, 0, 3] = 300.0
    with pytest.raises(InvalidField, match="256 m"):
        FramePacket(0, 0, 0.0, far, 0.0, 0, ())
    body = body_of(example_frame())
    body["translations_q"] = arr_map(np.full((3, 3), 2**31 - 1, dtype="<i4"))
    with pytest.raises(InvalidField, match="256 m"):
        decode(raw_packet(MessageKind.FRAME, body))
    body = body_of(example_model())
    body["normals_oct"] = arr_map(np.full((5, 2), -128, dtype=np.int8))
    with pytest.raises(InvalidField, match="normals_oct"):
        decode(raw_packet(MessageKind.MODEL, body))


def test_deflated_arrays_are_bounded_and_checked() -> None:
    body = body_of(example_model())
    pts = np.zeros((5, 3), dtype="<i2")
    body["points_q"] = arr_map(pts, codec="zlib")
    out = decode(raw_packet(MessageKind.MODEL, body))
    assert isinstance(out, ModelPacket) and not out.points_link.any()
    # A stream that inflates beyond its declared shape (a zip bomb in miniature) is refused.
    body["points_q"] = {
        "dtype": "<i2",
        "shape": [5, 3],
        "codec": "zlib",
        "data": zlib.compress(b"\0" * 10**6),
    }
    with pytest.raises(InvalidField, match="inflate"):
        decode(raw_packet(MessageKind.MODEL, body))
    body["points_q"] = {"dtype": "<i2", "shape": [5, 3], "codec": "zlib", "data": b"not zlib"}
    with pytest.raises(InvalidField, match="zlib"):
        decode(raw_packet(MessageKind.MODEL, body))
    body["points_q"] = dict(arr_map(pts), codec="lzma")
    with pytest.raises(InvalidField, match="codec"):
        decode(raw_packet(MessageKind.MODEL, body))


def test_motion_only_frame_is_small() -> None:
    frame = FramePacket(1, 10, 0.5, _random_poses(15, seed=8), 0.0, 0, ())
    assert len(encode(frame)) < 500  # 15 x (8 + 12) bytes of pose code, ~190 of keys and header


# --------------------------------------------------------------------------------------------------
# Header errors
# --------------------------------------------------------------------------------------------------


def test_truncated_every_prefix_of_frame() -> None:
    data = encode(example_frame())
    for n in range(len(data)):
        with pytest.raises(ProtocolError):
            decode(data[:n])
    with pytest.raises(Truncated):
        decode(data[:5])
    with pytest.raises(Truncated):
        decode(data[: len(data) - 1])


def test_wrong_magic() -> None:
    data = bytearray(encode(example_control()))
    data[0:4] = b"XKC\0"
    with pytest.raises(BadMagic):
        decode(bytes(data))
    with pytest.raises(BadMagic):
        peek_kind(bytes(data))


@pytest.mark.parametrize("version", [0, 1, 2, 3, 7, 65535])
def test_wrong_version(version: int) -> None:
    data = raw_packet(MessageKind.CONTROL, body_of(example_control()), version=version)
    with pytest.raises(UnsupportedVersion) as info:
        decode(data)
    assert info.value.version == version


def test_version_4_and_5_packets_still_decode() -> None:
    """Version 5 only lets a RigInfo come without a skeleton, and version 6 adds delta frames and the
    control request_keyframe: any other version-4 or -5 packet is the same bytes as version 6's."""
    assert p.PROTOCOL_VERSION == 6 and p.READABLE_VERSIONS == (4, 5, 6)
    for msg in examples().values():
        data = bytearray(encode(msg))
        assert struct.unpack_from("<H", data, 4) == (6,)
        for old in (4, 5):
            data[4:6] = struct.pack("<H", old)
            assert_messages_equal(decode(bytes(data)), msg)


def test_version_6_only_messages_in_an_older_packet_are_refused() -> None:
    """A delta frame or request_keyframe labelled version 4 or 5 is refused with a clear error (an
    older encoder never sends one; an older decoder would show the delta maps as garbage)."""
    v6 = version_6_examples()
    for msg, what in ((v6["delta_frame"], "DELTA"), (v6["request_keyframe"], "request_keyframe")):
        data = bytearray(encode(msg))
        assert_messages_equal(decode(bytes(data)), msg)
        data[4:6] = struct.pack("<H", 5)
        with pytest.raises(InvalidField, match=f"{what} in a version-5 packet"):
            decode(bytes(data))


def test_unknown_kind() -> None:
    data = raw_packet(200, {"anything": 1})
    assert peek_kind(data) == 200
    with pytest.raises(UnknownKind) as info:
        decode(data)
    assert info.value.kind == 200


def test_reserved_byte_and_trailing_bytes() -> None:
    with pytest.raises(InvalidField):
        decode(raw_packet(MessageKind.CONTROL, body_of(example_control()), reserved=1))
    with pytest.raises(InvalidField, match="trailing"):
        decode(encode(example_control()) + b"\x00")
    with pytest.raises(InvalidField):
        decode("not bytes")  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------------------
# Field validation, both at construction and at decode
# --------------------------------------------------------------------------------------------------


def test_nan_pose_and_inf_time_rejected() -> None:
    frame = example_frame()
    bad = frame.poses.copy()
    bad[1, 0, 0] = np.nan
    with pytest.raises(InvalidField, match="poses"):
        FramePacket(7, 1, 0.0, bad, 0.0, 0, ())
    with pytest.raises(InvalidField, match="capture_time_s"):
        FramePacket(7, 1, math.inf, frame.poses, 0.0, 0, ())
    # NaN cannot travel in the integer pose code; a zero quaternion is the wire's degenerate pose.
    body = body_of(frame)
    body["rotations_q"] = arr_map(np.zeros((3, 4), dtype="<i2"))
    with pytest.raises(InvalidField, match="quaternion"):
        decode(raw_packet(MessageKind.FRAME, body))
    body = body_of(frame)
    body["capture_time_s"] = math.inf
    with pytest.raises(InvalidField, match="capture_time_s"):
        decode(raw_packet(MessageKind.FRAME, body))


def test_encode_revalidates() -> None:
    frame = example_frame()
    object.__setattr__(frame, "residual_level", 101.0)
    with pytest.raises(InvalidField, match="residual_level"):
        encode(frame)
    with pytest.raises(InvalidField):
        encode("nope")  # type: ignore[arg-type]


def test_disallowed_dtype_and_length_mismatch() -> None:
    body = body_of(example_frame())
    body["rotations_q"] = {"dtype": "|O", "shape": [3, 4], "codec": "raw", "data": b"\0" * 8 * 12}
    with pytest.raises(InvalidField, match="dtype"):
        decode(raw_packet(MessageKind.FRAME, body))
    body["rotations_q"] = {"dtype": "<f8", "shape": [3, 4], "codec": "raw", "data": b"\0" * 8 * 12}
    with pytest.raises(InvalidField, match="dtype"):
        decode(raw_packet(MessageKind.FRAME, body))
    good = body_of(example_frame())["rotations_q"]
    body["rotations_q"] = dict(good, data=good["data"][:-1])
    with pytest.raises(InvalidField, match="bytes"):
        decode(raw_packet(MessageKind.FRAME, body))
    with pytest.raises(InvalidField, match="dtype"):
        ModelPacket(**{**example_model().__dict__, "colors": np.zeros((5, 3), dtype=object)})


def test_field_rules() -> None:
    m = example_model().__dict__
    with pytest.raises(InvalidField, match="point_link"):
        ModelPacket(**{**m, "point_link": np.array([0, 0, 1, 2, 3], dtype=np.uint8)})
    with pytest.raises(InvalidField, match="parent"):
        bad_link = LinkSpec("x", 3, np.zeros(3), np.array([1.0, 0, 0]), 1.0, 1.0)
        ModelPacket(**{**m, "links": (*m["links"], bad_link)})
    with pytest.raises(InvalidField, match="axis"):
        LinkSpec("x", -1, np.zeros(3), np.array([1.0, 1.0, 0]), 1.0, 1.0)
    with pytest.raises(InvalidField, match="normals_link"):
        ModelPacket(**{**m, "normals_link": np.ones((5, 3), dtype=np.float32)})
    with pytest.raises(InvalidField, match="shape"):
        ModelPacket(**{**m, "colors": np.zeros((4, 3), dtype=np.uint8)})
    with pytest.raises(InvalidField, match="fps"):
        ModelPacket(**{**m, "fps": 0.0})
    with pytest.raises(InvalidField, match="epoch"):
        ModelPacket(**{**m, "epoch": 2**32})
    with pytest.raises(InvalidField, match="last row"):
        FramePacket(0, 0, 0.0, np.zeros((1, 4, 4), dtype=np.float32), 0.0, 0, ())
    with pytest.raises(InvalidField, match="channel"):
        ResidualMap(0, "normal", "raw", 1, 1, "|u1", 1, 1.0, b"\0")
    with pytest.raises(InvalidField, match="raw map"):
        ResidualMap(0, "depth", "raw", 2, 2, "<i2", 1, 0.001, b"\0" * 7)
    with pytest.raises(InvalidField, match="link"):
        FramePacket(0, 0, 0.0, np.eye(4, dtype=np.float32)[None], 0.0, 0, (example_frame().residuals[1],))
    with pytest.raises(InvalidField, match="value"):
        ControlMessage("set_live", 1.0, "")
    with pytest.raises(InvalidField, match="command"):
        ControlMessage("reboot", None, "")
    with pytest.raises(InvalidField, match="seq"):
        StatsMessage("a", True, {})
    with pytest.raises(InvalidField, match="ratio"):
        StatsMessage("a", 1, {"ratio": math.nan})
    # A wrong type from the wire: site as int.
    body = body_of(example_stats())
    body["site"] = 5
    with pytest.raises(InvalidField, match="site"):
        decode(raw_packet(MessageKind.STATS, body))
    body = body_of(example_stats())
    body["extra"] = 1
    with pytest.raises(InvalidField, match="unexpected"):
        decode(raw_packet(MessageKind.STATS, body))


def test_oversized_counts() -> None:
    with pytest.raises(LimitExceeded):
        StatsMessage("a", 1, {f"k{i}": 1.0 for i in range(p.MAX_STATS_KEYS + 1)})
    body = body_of(example_stats())
    body["values"] = {f"k{i}": 1.0 for i in range(p.MAX_STATS_KEYS + 1)}
    with pytest.raises(LimitExceeded):
        decode(raw_packet(MessageKind.STATS, body))
    with pytest.raises(LimitExceeded, match="site"):
        ControlMessage("request_model", None, "s" * (p.MAX_SITE_LEN + 1))
    with pytest.raises(LimitExceeded):
        ResidualMap(0, "depth", "raw", p.MAX_MAP_DIM + 1, 1, "|u1", 1, 1.0, b"\0" * (p.MAX_MAP_DIM + 1))
    with pytest.raises(LimitExceeded, match="cells"):
        ResidualMap(0, "depth", "png", 4096, 4096, "<u2", 1, 0.001, b"")
    # Too many residual maps on the wire.
    frame = example_frame()
    body = body_of(frame)
    one = body["residuals"][0]
    body["residuals"] = [one] * (p.MAX_MAPS + 1)
    with pytest.raises(LimitExceeded, match="maps"):
        decode(raw_packet(MessageKind.FRAME, body))
    # Too many poses / links.
    with pytest.raises(LimitExceeded, match="poses"):
        FramePacket(0, 0, 0.0, np.tile(np.eye(4, dtype=np.float32), (p.MAX_LINKS + 1, 1, 1)), 0.0, 0, ())
    m = example_model()
    links = tuple(
        LinkSpec(f"l{i}", min(i - 1, 0), np.zeros(3), np.array([1.0, 0, 0]), 1.0, 1.0)
        for i in range(p.MAX_LINKS + 1)
    )
    with pytest.raises(LimitExceeded, match="links"):
        ModelPacket(**{**m.__dict__, "links": links})
    # Too many points: declared shape checked against MAX_POINTS (data must still match its shape).
    n = p.MAX_POINTS + 1
    body = body_of(m)
    body["point_link"] = arr_map(np.zeros(n, dtype=np.uint8))
    body["points_q"] = arr_map(np.zeros((n, 3), dtype="<i2"))
    body["colors"] = arr_map(np.zeros((n, 3), dtype=np.uint8))
    body["normals_oct"] = arr_map(np.tile(np.array([127, 0], dtype=np.int8), (n, 1)))
    with pytest.raises(LimitExceeded, match="points"):
        decode(raw_packet(MessageKind.MODEL, body))
    # Oversized msgpack containers are stopped inside msgpack.
    with pytest.raises(LimitExceeded):
        decode(
            raw_packet(
                MessageKind.STATS, {"site": "a", "seq": 1, "values": {f"k{i}": 1.0 for i in range(300)}}
            )
        )


# --------------------------------------------------------------------------------------------------
# Fuzz: only ProtocolError subclasses may escape
# --------------------------------------------------------------------------------------------------


def _try_decode(data: bytes) -> None:
    with contextlib.suppress(ProtocolError):
        decode(data)


def test_fuzz_random_garbage() -> None:
    rng = np.random.default_rng(1234)
    header = struct.pack("<4sHBB", p.MAGIC, p.PROTOCOL_VERSION, 2, 0)
    for i in range(3000):
        blob = rng.integers(0, 256, size=int(rng.integers(0, 80)), dtype=np.uint8).tobytes()
        if i % 2:  # valid header so the body parser sees the garbage
            kind = int(rng.integers(1, 5))
            blob = header[:6] + bytes([kind, 0]) + blob
        _try_decode(blob)


def test_fuzz_bit_flips() -> None:
    rng = np.random.default_rng(5678)
    for name in ("frame", "model", "stats"):
        valid = bytearray(encode(examples()[name]))
        nbits = len(valid) * 8
        for _ in range(1500):
            data = bytearray(valid)
            for bit in rng.integers(0, nbits, size=int(rng.integers(1, 4))):
                data[bit // 8] ^= 1 << (bit % 8)
            _try_decode(bytes(data))


# --------------------------------------------------------------------------------------------------
# Stream files
# --------------------------------------------------------------------------------------------------


def test_stream_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "s.skc"
    msgs = list(examples().values())
    with StreamWriter(path) as w:
        for msg in msgs:
            w.write(msg)
        w.write_bytes(encode(msgs[1]))
        assert w.records_written == 5
    assert path.read_bytes().startswith(p.STREAM_MAGIC)
    with StreamReader(path) as r:
        out = list(r)
    assert len(out) == 5
    for a, b in zip(out, [*msgs, msgs[1]], strict=True):
        assert_messages_equal(a, b)
    with StreamReader(path) as r:
        raw = list(r.iter_bytes())
    assert raw[0] == encode(msgs[0])


def test_stream_file_objects_and_truncation() -> None:
    buf = io.BytesIO()
    w = StreamWriter(buf)
    w.write(example_control())
    w.write(example_frame())
    w.close()
    data = buf.getvalue()
    first = len(p.STREAM_MAGIC) + 4 + len(encode(example_control()))
    for cut in (len(data) - 1, len(data) - 10, first + 2, first + 4 + 5):
        with pytest.raises(Truncated, match="record 1"):
            list(StreamReader(io.BytesIO(data[:cut])))
    with pytest.raises(Truncated):
        StreamReader(io.BytesIO(p.STREAM_MAGIC[:3]))
    with pytest.raises(BadMagic):
        StreamReader(io.BytesIO(b"NOTSKCST" + data[8:]))


def test_stream_unknown_kind_skipped() -> None:
    buf = io.BytesIO()
    with StreamWriter(buf) as w:
        w.write(example_control())
        w.write_bytes(raw_packet(99, {"future": True}))
        w.write(example_stats())
    out = list(StreamReader(io.BytesIO(buf.getvalue())))
    assert [m.kind for m in out] == [MessageKind.CONTROL, MessageKind.STATS]
    with pytest.raises(UnknownKind, match="record 1"):
        list(StreamReader(io.BytesIO(buf.getvalue()), skip_unknown=False))


def test_stream_bad_record_names_index() -> None:
    buf = io.BytesIO()
    with StreamWriter(buf) as w:
        w.write(example_control())
    bad = encode(example_control())[:-1]
    buf.write(struct.pack("<I", len(bad)) + bad)
    with pytest.raises(Truncated, match="record 1"):
        list(StreamReader(io.BytesIO(buf.getvalue())))


def test_decode_as_returns_the_kind_asked_for_and_rejects_another() -> None:
    data = encode(ControlMessage(command="set_live", value=False, site="a"))
    msg = decode_as(data, ControlMessage)
    assert isinstance(msg, ControlMessage) and msg.value is False
    with pytest.raises(InvalidField, match="ControlMessage where a FramePacket was expected"):
        decode_as(data, FramePacket)
    with pytest.raises(Truncated):  # the decode errors pass through unchanged
        decode_as(data[:5], ControlMessage)
