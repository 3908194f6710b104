"""The live capture messages of the protocol: CaptureFrame and RigInfo (issue 5).

Golden files ``tests/golden/capture_frame.bin`` and ``tests/golden/rig.bin`` hold the exact bytes of
the examples below; regenerate after an intentional wire change with
``SKC_UPDATE_GOLDEN=1 .venv/bin/python -m pytest tests/test_protocol_live.py -k golden``.
"""

from __future__ import annotations

import contextlib
import os
import struct
from pathlib import Path

import msgpack
import numpy as np
import pytest

from protocol import (
    CAPTURE_TAG_SIZE,
    HEADER_SIZE,
    BadMagic,
    CaptureFrame,
    InvalidField,
    LimitExceeded,
    LinkSpec,
    MessageKind,
    ProtocolError,
    RigCamera,
    RigInfo,
    Truncated,
    capture_tag,
    decode,
    encode,
    parse_capture_tag,
    peek_kind,
)

GOLDEN_DIR = Path(__file__).parent / "golden"


def example_capture_frame() -> CaptureFrame:
    depth = (np.arange(12, dtype=np.uint16).reshape(3, 4) * 250).astype(np.uint16)
    color = np.arange(36, dtype=np.uint8).reshape(3, 4, 3)
    return CaptureFrame("c03", 17, 123456789, 1_700_000_000.25, depth, color)


def _pose(tx: float) -> np.ndarray:
    T = np.eye(4)
    c, s = np.cos(0.5), np.sin(0.5)
    T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = (tx, -2.5, 1.5)
    return T


def example_rig() -> RigInfo:
    cams = (
        RigCamera("c00", 525.0, 525.0, 319.5, 239.5, 640, 480, _pose(3.0)),
        RigCamera("c01", 262.5, 262.5, 159.5, 119.5, 320, 240, _pose(-3.0)),
    )
    links = (
        LinkSpec("torso", -1, np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 1.0]), 0.5, 0.15),
        LinkSpec("head", 0, np.array([0.0, 0.0, 1.5]), np.array([0.0, 0.0, 1.0]), 0.25, 0.1),
    )
    return RigInfo("lab-a", 15.0, 150, cams, links, 0)


EXAMPLES = {"capture_frame": example_capture_frame, "rig": example_rig}


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_golden(name: str) -> None:
    msg = EXAMPLES[name]()
    path = GOLDEN_DIR / f"{name}.bin"
    if os.environ.get("SKC_UPDATE_GOLDEN") == "1":
        path.write_bytes(encode(msg))
    golden = path.read_bytes()
    assert encode(msg) == golden
    assert decode(golden) == msg


def test_kinds_are_appended_not_renumbered() -> None:
    assert (MessageKind.CAPTURE_FRAME, MessageKind.RIG) == (16, 17)
    assert peek_kind(encode(example_capture_frame())) is MessageKind.CAPTURE_FRAME
    assert peek_kind(encode(example_rig())) is MessageKind.RIG


def test_capture_frame_round_trip_is_raw_and_zero_copy() -> None:
    rng = np.random.default_rng(0)
    depth = rng.integers(0, 6000, (480, 640), dtype=np.uint16)
    color = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    data = encode(CaptureFrame("c00", 0, 0, 1.0, depth, color))
    # Raw arrays: the packet is the images plus well under 1 KB of framing.
    assert depth.nbytes + color.nbytes < len(data) < depth.nbytes + color.nbytes + 1024
    back = decode(data)
    assert isinstance(back, CaptureFrame)
    np.testing.assert_array_equal(back.depth_mm, depth)
    np.testing.assert_array_equal(back.color_rgb, color)
    assert not back.depth_mm.flags.writeable and not back.color_rgb.flags.writeable


def test_read_only_memmap_slices_are_not_copied() -> None:
    depth = np.zeros((2, 3, 4), np.uint16)
    depth.flags.writeable = False
    msg = CaptureFrame("c00", 0, 0, 0.0, depth[1], np.zeros((3, 4, 3), np.uint8))
    assert np.shares_memory(msg.depth_mm, depth)


def test_rig_round_trip() -> None:
    rig = example_rig()
    back = decode(encode(rig))
    assert isinstance(back, RigInfo)
    assert [c.name for c in back.cameras] == ["c00", "c01"]
    np.testing.assert_array_equal(back.cameras[0].T_world_camera, rig.cameras[0].T_world_camera)
    assert back.skeleton[1].parent == 0 and back.skeleton_frame == 0


@pytest.mark.parametrize(
    ("kwargs", "err", "text"),
    [
        ({"cluster": ""}, InvalidField, "cluster"),
        ({"cluster": "x" * 65}, LimitExceeded, "cluster"),
        ({"frame": -1}, InvalidField, "frame"),
        ({"step": True}, InvalidField, "step"),
        ({"capture_time_s": float("nan")}, InvalidField, "capture_time_s"),
        ({"depth_mm": np.zeros((3, 4), np.float32)}, InvalidField, "depth_mm"),
        ({"depth_mm": np.zeros((3, 4, 1), np.uint16)}, InvalidField, "depth_mm"),
        ({"color_rgb": np.zeros((3, 5, 3), np.uint8)}, InvalidField, "color_rgb"),
        ({"color_rgb": np.zeros((3, 4), np.uint8)}, InvalidField, "color_rgb"),
        (
            {"depth_mm": np.zeros((0, 4), np.uint16), "color_rgb": np.zeros((0, 4, 3), np.uint8)},
            InvalidField,
            "below the minimum",
        ),
        (
            {"depth_mm": np.zeros((1, 4097), np.uint16), "color_rgb": np.zeros((1, 4097, 3), np.uint8)},
            LimitExceeded,
            "width",
        ),
    ],
)
def test_capture_frame_rejects(kwargs: dict[str, object], err: type[Exception], text: str) -> None:
    base = example_capture_frame()
    fields = {
        "cluster": base.cluster,
        "frame": base.frame,
        "step": base.step,
        "capture_time_s": base.capture_time_s,
        "depth_mm": base.depth_mm,
        "color_rgb": base.color_rgb,
    }
    fields.update(kwargs)
    with pytest.raises(err, match=text):
        CaptureFrame(**fields)  # type: ignore[arg-type]


def _cam(**kw: object) -> RigCamera:
    args: dict[str, object] = {
        "name": "c00",
        "fx": 525.0,
        "fy": 525.0,
        "cx": 319.5,
        "cy": 239.5,
        "width": 640,
        "height": 480,
        "T_world_camera": _pose(1.0),
    }
    args.update(kw)
    return RigCamera(**args)  # type: ignore[arg-type]


def test_rig_rejects_bad_cameras_and_skeletons() -> None:
    bad_rot = _pose(0.0)
    bad_rot[:3, :3] *= 1.01
    with pytest.raises(InvalidField, match="rotation"):
        _cam(T_world_camera=bad_rot)
    mirrored = _pose(0.0)
    mirrored[:3, 0] *= -1
    with pytest.raises(InvalidField, match="rotation"):
        _cam(T_world_camera=mirrored)
    last_row = _pose(0.0)
    last_row[3, 0] = 0.1
    with pytest.raises(InvalidField, match="last row"):
        _cam(T_world_camera=last_row)
    with pytest.raises(InvalidField, match="focal"):
        _cam(fx=0.0)
    with pytest.raises(LimitExceeded, match="width"):
        _cam(width=5000)
    rig = example_rig()
    with pytest.raises(InvalidField, match="duplicate camera"):
        RigInfo("a", 15.0, 10, (rig.cameras[0], rig.cameras[0]), rig.skeleton, 0)
    with pytest.raises(InvalidField, match="at least one camera"):
        RigInfo("a", 15.0, 10, (), rig.skeleton, 0)
    with pytest.raises(InvalidField, match="root"):
        RigInfo("a", 15.0, 10, rig.cameras, (rig.skeleton[1],), 0)
    with pytest.raises(InvalidField, match="skeleton_frame"):
        RigInfo("a", 15.0, 10, rig.cameras, rig.skeleton, 10)
    with pytest.raises(InvalidField, match="fps"):
        RigInfo("a", 0.0, 10, rig.cameras, rig.skeleton, 0)


def test_a_rig_may_come_without_a_skeleton() -> None:
    """Version 5: a site that gives no initial skeleton sends none; the encoder estimates one."""
    rig = example_rig()
    bare = RigInfo(rig.site, rig.fps, rig.frame_count, rig.cameras, (), 0)
    out = decode(encode(bare))
    assert isinstance(out, RigInfo) and out.skeleton == () and out == bare


def _body(data: bytes) -> dict[str, object]:
    out: dict[str, object] = msgpack.unpackb(data[HEADER_SIZE:], raw=False)
    return out


def _repack(data: bytes, body: dict[str, object]) -> bytes:
    return data[:HEADER_SIZE] + msgpack.packb(body, use_bin_type=True)


def _capture_parts(data: bytes) -> tuple[dict[str, object], bytes]:
    """A version-4 CaptureFrame packet's meta map and the image bytes after it."""
    (n,) = struct.unpack_from("<I", data, HEADER_SIZE)
    meta: dict[str, object] = msgpack.unpackb(data[HEADER_SIZE + 4 : HEADER_SIZE + 4 + n], raw=False)
    return meta, data[HEADER_SIZE + 4 + n :]


def _capture_packet(data: bytes, meta: dict[str, object], images: bytes) -> bytes:
    m = msgpack.packb(meta, use_bin_type=True)
    return data[:HEADER_SIZE] + struct.pack("<I", len(m)) + m + images


def test_capture_frame_images_follow_the_meta_map_and_decode_in_place() -> None:
    msg = example_capture_frame()
    data = encode(msg)
    meta, images = _capture_parts(data)
    assert images == msg.depth_mm.tobytes() + msg.color_rgb.tobytes()
    assert meta["depth_mm"] == {"dtype": "<u2", "shape": list(msg.depth_mm.shape)}
    out = decode(data)
    assert isinstance(out, CaptureFrame) and not out.depth_mm.flags.writeable
    # Views of the packet's own bytes, not copies.
    assert np.shares_memory(out.depth_mm, np.frombuffer(data, np.uint8))


def test_corrupt_packets_raise_protocol_errors_only() -> None:
    good = encode(example_capture_frame())
    for cut in (5, len(good) - HEADER_SIZE - 2):
        with pytest.raises(Truncated):
            decode(good[:-cut])
    meta, images = _capture_parts(good)
    with pytest.raises(InvalidField, match="trailing"):
        decode(good + b"\0")
    big = {**meta, "depth_mm": {"dtype": "<u2", "shape": [30, 40]}}
    with pytest.raises(Truncated, match="depth_mm"):
        decode(_capture_packet(good, big, images))
    wrong = {**meta, "depth_mm": {"dtype": "<f4", "shape": [3, 4]}}
    with pytest.raises(InvalidField, match="dtype"):
        decode(_capture_packet(good, wrong, images))
    with pytest.raises(InvalidField, match="unexpected keys"):
        decode(_capture_packet(good, {**meta, "extra": 1}, images))
    with pytest.raises(Truncated, match="meta"):
        decode(good[:HEADER_SIZE] + struct.pack("<I", 10**6) + good[HEADER_SIZE + 4 :])
    rig = encode(example_rig())
    rbody = _body(rig)
    cams = list(rbody["cameras"])  # type: ignore[call-overload]
    cams[0] = {**cams[0], "width": -3}
    with pytest.raises(InvalidField):
        decode(_repack(rig, {**rbody, "cameras": cams}))
    # Every single-byte flip of a small packet either decodes to a valid message or raises a
    # ProtocolError: nothing else escapes.
    small = encode(CaptureFrame("c", 1, 2, 3.0, np.ones((2, 2), np.uint16), np.ones((2, 2, 3), np.uint8)))
    for i in range(len(small)):
        flipped = bytearray(small)
        flipped[i] ^= 0x5A
        with contextlib.suppress(ProtocolError):
            decode(bytes(flipped))


def test_capture_tag_round_trip_and_rejects() -> None:
    msg = example_capture_frame()
    tag = capture_tag(msg)
    assert len(tag) == CAPTURE_TAG_SIZE == 16
    assert parse_capture_tag(tag) == (msg.step, msg.frame)
    with pytest.raises(Truncated):
        parse_capture_tag(tag[:-1])
    with pytest.raises(BadMagic):
        parse_capture_tag(b"XXXX" + tag[4:])
