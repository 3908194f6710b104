"""The fuzz harness of `protocol.decode` and of the decoder's rebuild of a frame (issue 15, sec. 5).

Shared by tests/test_fuzz.py (hypothesis drives `mutate` with its own random source, 30 s budget)
and benchmarks/fuzz.py (a plain seeded `random.Random`, a million inputs).

- **Seeds** (`build_corpus`): real packets from a real capture: the model packet, frames at several
  residual levels and map codecs (zsparse, jpeg444, png, jpeg), capture frames, control and stats
  messages, plus every golden file in tests/golden.
- **Mutations** (`mutate`): bit flips, interesting bytes, truncation, insertion, deletion,
  duplication, header edits, msgpack length-field edits, a CaptureFrame's meta length, splices of
  two seeds, and field edits of the decoded msgpack body (numbers to boundary values, strings,
  bins cut or corrupted, lists and maps trimmed or grown, types swapped), re-packed.
- **One input** (`Harness.run`): `decode`; a `ProtocolError` is a rejection. A decoded frame is
  rebuilt as the decoder service does (`services.live.decoder.rebuild_frame`, whose rejections it
  counts); a decoded model is installed in a fresh `StreamDecoder` and a real frame rebuilt
  against it. Anything else raised escapes: a crash.
"""

from __future__ import annotations

import dataclasses
import random
import struct
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack

from protocol import (
    HEADER_SIZE,
    CaptureFrame,
    ControlMessage,
    FrameFlags,
    FramePacket,
    ModelPacket,
    ProtocolError,
    StatsMessage,
    decode,
    encode,
)
from services.live.decoder import REBUILD_REJECTS, rebuild_frame
from services.stream import CompressConfig, FramePacker, StreamDecoder, StreamEncoder

GOLDEN = Path(__file__).parent / "golden"
LEVELS = (0.0, 25.0, 50.0, 100.0)


@dataclasses.dataclass
class Corpus:
    seeds: list[tuple[str, bytes]]
    model: ModelPacket  # the real model the frames were packed against
    frames: list[FramePacket]  # real frames of that model (residual level > 0), to rebuild on mutated models


def build_corpus(capture_dir: Path, frames: int = 3) -> Corpus:
    """Encode the first `frames` + 1 frames of a capture (the first makes the model)."""
    from skelcomp_core.capture import Capture, load_initial_skeleton

    cap = Capture(capture_dir)
    cfg = CompressConfig(site="fuzz")
    enc = StreamEncoder(
        load_initial_skeleton(cap.path),
        cap.fuse(0, stride=cfg.model_stride, normals=True),
        raw_bytes_per_frame=cap.raw_bytes_per_frame(),
        fps=cap.fps,
        cfg=cfg,
    )
    other = FramePacker(enc.model, dataclasses.replace(cfg, depth_codec="png", color_codec="jpeg"))
    inter = FramePacker(enc.model, dataclasses.replace(cfg, keyframe_every=100))  # a keyframe, then deltas
    seeds: list[tuple[str, bytes]] = [("model", encode(enc.model))]
    real: list[FramePacket] = []
    for i in range(1, min(frames + 1, cap.frame_count)):
        f = cap.frame(i)
        cloud, dense = cap.fuser.fuse_pair(list(f.depth_mm), list(f.color_rgb), cfg.input_stride, 2)
        res = enc.tracker.track(cloud)
        for level in LEVELS:
            fp, _ = enc.pack(cloud, res, i, float(i), level=level, residual_cloud=dense)
            seeds.append((f"frame{i}@{level:g}", encode(fp)))
            if level > 0:
                real.append(fp)
        fp, _ = other.pack(res.T_world_link, i, float(i), 100.0, False, dense.points_world, dense.colors)
        seeds.append((f"frame{i}@100-png-jpeg", encode(fp)))
        real.append(fp)
        fp, _ = inter.pack(res.T_world_link, i, float(i), 100.0, False, dense.points_world, dense.colors)
        seeds.append((f"frame{i}@100-{'delta' if fp.flags & FrameFlags.DELTA else 'key'}", encode(fp)))
        if i == 1:
            for k, name in enumerate(cap.cluster_names[:2]):
                cf = CaptureFrame(name, i, i, float(i), f.depth_mm[k], f.color_rgb[k])
                seeds.append((f"capture-{name}", encode(cf)))
    seeds += [
        ("control-level", encode(ControlMessage("set_residual_level", 50.0, "fuzz"))),
        ("control-live", encode(ControlMessage("set_live", False, "fuzz"))),
        ("control-model", encode(ControlMessage("request_model", None, "fuzz"))),
        ("control-keyframe", encode(ControlMessage("request_keyframe", None, "fuzz"))),
        ("stats", encode(StatsMessage("fuzz", 3, {"fps": 14.9, "d1_psnr_db": 31.5, "quality_seq": 2.0}))),
    ]
    seeds += [(f"golden/{p.name}", p.read_bytes()) for p in sorted(GOLDEN.glob("*.bin"))]
    return Corpus(seeds, enc.model, real)


# --------------------------------------------------------------------------------------------------
# Mutations
# --------------------------------------------------------------------------------------------------

_INTERESTING_BYTES = (0x00, 0x01, 0x7F, 0x80, 0xFF, 0xC0, 0xC1, 0xC4, 0xDC, 0xDE)
_INTERESTING_INTS = (0, 1, -1, 2, 3, 14, 15, 16, 255, 256, 4096, 65535, 2**31 - 1, 2**31, -(2**31),
                     2**32, 2**63 - 1, -(2**63), 2**64 - 1)  # fmt: skip
_INTERESTING_FLOATS = (0.0, -0.0, 1e-300, -1.0, 100.0, 100.0000001, 1e308, float("nan"), float("inf"),
                       float("-inf"))  # fmt: skip
# msgpack markers followed by a length: bin 8/16/32, str 8/16/32, array 16/32, map 16/32.
_LEN_MARKERS = {0xC4: 1, 0xC5: 2, 0xC6: 4, 0xD9: 1, 0xDA: 2, 0xDB: 4, 0xDC: 2, 0xDD: 4, 0xDE: 2, 0xDF: 4}


def _flip_bits(b: bytearray, r: random.Random) -> None:
    for _ in range(r.randint(1, 8)):
        i = r.randrange(len(b))
        b[i] ^= 1 << r.randrange(8)


def _set_bytes(b: bytearray, r: random.Random) -> None:
    for _ in range(r.randint(1, 4)):
        b[r.randrange(len(b))] = r.choice(_INTERESTING_BYTES) if r.random() < 0.6 else r.randrange(256)


def _truncate(b: bytearray, r: random.Random) -> None:
    del b[r.randrange(len(b)) :]


def _insert(b: bytearray, r: random.Random) -> None:
    i = r.randrange(len(b) + 1)
    b[i:i] = bytes(r.randrange(256) for _ in range(r.randint(1, 16)))


def _delete(b: bytearray, r: random.Random) -> None:
    i = r.randrange(len(b))
    del b[i : i + r.randint(1, 64)]


def _duplicate(b: bytearray, r: random.Random) -> None:
    i = r.randrange(len(b))
    j = min(len(b), i + r.randint(1, 64))
    k = r.randrange(len(b) + 1)
    b[k:k] = b[i:j]


def _header(b: bytearray, r: random.Random) -> None:
    i = r.randrange(min(HEADER_SIZE, len(b)))
    b[i] = r.choice((0, 1, 2, 3, 4, 5, 16, 17, 255)) if i >= 4 else r.randrange(256)


def _length_field(b: bytearray, r: random.Random) -> None:
    """Change the length after a msgpack length marker (or a CaptureFrame's meta length)."""
    if len(b) >= HEADER_SIZE + 4 and b[6] == 16 and r.random() < 0.3:
        n = struct.unpack_from("<I", b, HEADER_SIZE)[0]
        struct.pack_into("<I", b, HEADER_SIZE, max(0, min(2**32 - 1, n + r.choice((-1, 1, -8, 8, 2**31)))))
        return
    start = r.randrange(len(b))
    for i in range(start, min(len(b), start + 4096)):
        width = _LEN_MARKERS.get(b[i])
        if width is not None and i + 1 + width <= len(b):
            old = int.from_bytes(b[i + 1 : i + 1 + width], "big")
            new = r.choice((0, 1, old - 1, old + 1, old * 2, old // 2, 2 ** (8 * width) - 1))
            b[i + 1 : i + 1 + width] = (new % 2 ** (8 * width)).to_bytes(width, "big")
            return
    _flip_bits(b, r)


def _mutate_value(v: Any, r: random.Random, depth: int = 0) -> Any:
    """A mutated copy of one msgpack value (recursing into a random child of a container)."""
    if isinstance(v, dict) and v and depth < 8 and r.random() < 0.8:
        k = r.choice(list(v))
        out = dict(v)
        roll = r.random()
        if roll < 0.08:
            del out[k]
        elif roll < 0.14:
            out[r.choice(("extra", f"{k}_", 0, ""))] = out[k]
        else:
            out[k] = _mutate_value(v[k], r, depth + 1)
        return out
    if isinstance(v, list) and v and depth < 8 and r.random() < 0.8:
        out_l = list(v)
        i = r.randrange(len(v))
        roll = r.random()
        if roll < 0.1:
            del out_l[i]
        elif roll < 0.2:
            out_l.insert(i, v[i])
        elif roll < 0.25:
            out_l = []
        else:
            out_l[i] = _mutate_value(v[i], r, depth + 1)
        return out_l
    if r.random() < 0.1:  # another type
        return r.choice((None, True, 0, -1, 1.5, "x", b"\x00", [], {}, [0, 0], {"dtype": "<f4"}))
    if isinstance(v, bool):
        return not v
    if isinstance(v, int):
        return r.choice(_INTERESTING_INTS) if r.random() < 0.5 else v + r.choice((-1, 1, -2, 2, 100))
    if isinstance(v, float):
        roll = r.random()
        if roll < 0.4:
            return r.choice(_INTERESTING_FLOATS)
        return r.uniform(0.0, 100.0) if roll < 0.7 else v * r.choice((0.5, 2.0, -1.0)) + 0.01
    if isinstance(v, str):
        return r.choice(("", "png", "jpeg", "jpeg444", "zsparse", "zdelta", "raw", "zlib", "<i2", "|u1",
                         "<f4", "depth", "color", "offset", "delta", "set_live", "request_keyframe", "A" * 65,
                         v + "\x00", v[:-1]))  # fmt: skip
    if isinstance(v, bytes):
        b = bytearray(v)
        if b and r.random() < 0.7:
            r.choice((_flip_bits, _set_bytes, _truncate, _insert, _delete, _duplicate))(b, r)
        else:
            b += bytes(r.randint(1, 32))
        return bytes(b)
    return v


def _field(b: bytearray, r: random.Random) -> None:
    """Mutate one field of the msgpack body (or a CaptureFrame's meta map) and re-pack it."""
    capture = len(b) >= HEADER_SIZE + 4 and b[6] == 16
    start = HEADER_SIZE + 4 if capture else HEADER_SIZE
    end = len(b)
    if capture:
        end = min(len(b), start + struct.unpack_from("<I", b, HEADER_SIZE)[0])
    try:
        body = msgpack.unpackb(bytes(b[start:end]), raw=False, strict_map_key=False)
    except Exception:
        _flip_bits(b, r)
        return
    try:
        packed = msgpack.packb(_mutate_value(body, r), use_bin_type=True)
    except (OverflowError, ValueError):  # an int past msgpack's 64 bits
        _flip_bits(b, r)
        return
    if capture:
        b[HEADER_SIZE:end] = struct.pack("<I", len(packed)) + packed
    else:
        b[start:] = packed


MUTATORS: tuple[Callable[[bytearray, random.Random], None], ...] = (
    _flip_bits, _set_bytes, _truncate, _insert, _delete, _duplicate, _header, _length_field,
    _field, _field, _field, _field,  # the field edits reach past decode into the rebuild: weighted up
)  # fmt: skip


def mutate(seeds: list[tuple[str, bytes]], r: random.Random) -> tuple[str, bytes]:
    """A seed (chosen by `r`) with 1-4 mutations, or a splice of two; (description, bytes)."""
    name, data = r.choice(seeds)
    b = bytearray(data)
    if r.random() < 0.05:
        other = r.choice(seeds)[1]
        cut = r.randrange(1, max(2, min(len(b), len(other))))
        b = b[:cut] + bytearray(other[cut:])
        name += "+splice"
    ops = []
    for _ in range(r.randint(1, 4)):
        if not b:
            break
        op = r.choice(MUTATORS)
        op(b, r)
        ops.append(op.__name__.lstrip("_"))
    return f"{name}:{'+'.join(ops)}", bytes(b)


# --------------------------------------------------------------------------------------------------
# One input
# --------------------------------------------------------------------------------------------------


class Harness:
    """Decode one input and, as the decoder service would, rebuild what decodes; returns an outcome
    name ("rejected:<ProtocolError kind>", "rebuild-rejected:<type>", "held", "rebuilt", "model",
    "accepted:<kind>"). Any exception outside those escapes."""

    def __init__(self, corpus: Corpus) -> None:
        self.corpus = corpus
        self.dec = StreamDecoder()
        self.dec.set_model(corpus.model)

    def run(self, data: bytes) -> str:
        try:
            msg = decode(data)
        except ProtocolError as e:
            return f"rejected:{type(e).__name__}"
        if isinstance(msg, FramePacket):
            if msg.epoch != self.corpus.model.epoch:
                return "held"  # the service holds it and asks for that epoch's model
            return self._rebuild(self.dec, msg)
        if isinstance(msg, ModelPacket):
            return self._model(msg)
        return f"accepted:{type(msg).__name__}"

    def _rebuild(self, dec: StreamDecoder, fp: FramePacket) -> str:
        try:
            rebuild_frame(dec, fp)
        except REBUILD_REJECTS as e:
            return f"rebuild-rejected:{type(e).__name__}"
        return "rebuilt"

    def _model(self, m: ModelPacket) -> str:
        """A decoded model, as the decoder installs it; then a real frame rebuilt against it."""
        dec = StreamDecoder()
        dec.set_model(m)  # as the service does, unguarded: whatever it raises is a crash
        fp = self.corpus.frames[0]
        return "model+" + self._rebuild(dec, dataclasses.replace(fp, epoch=m.epoch))


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 2**20
