"""`skelcomp compress` / `decompress`: a capture to a .skc stream file and back to PLY point clouds."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from protocol import FrameFlags, FramePacket, ModelPacket, StreamReader, StreamWriter, encode
from services.args import Subcommands, add_inter_flags, inter_config, level, positive_int
from services.stream import CompressConfig, StreamDecoder, StreamEncoder
from services.tools.init import add_init_flag, choose_skeleton, default_init
from skelcomp_core.capture import Capture, CaptureError


def compress_frames(
    capture: Capture, cfg: CompressConfig, progress: bool = False, init: str | None = None
) -> Iterator[Any]:
    """Yield the model packet, then (FramePacket, encode_ms) per frame. The tracker starts from the
    skeleton `init` names (`choose_skeleton`: truth where the capture has it, else auto)."""
    skel, _ = choose_skeleton(capture, init)
    dense = capture.fuse(0, stride=cfg.model_stride, normals=True)
    enc = StreamEncoder(
        skel, dense, raw_bytes_per_frame=capture.raw_bytes_per_frame(), fps=capture.fps, cfg=cfg
    )
    yield enc.model
    n = capture.frame_count if cfg.frames is None else min(cfg.frames, capture.frame_count)
    for i in tqdm(range(n), desc="compressing", unit="frame", disable=not progress, leave=False):
        frame = capture.frame(i)
        dense_i = None
        if cfg.level > 0:
            cloud, dense_i = capture.fuser.fuse_pair(
                list(frame.depth_mm), list(frame.color_rgb), cfg.input_stride, cfg.residual_stride
            )
        else:
            cloud = capture.fuse(frame, stride=cfg.input_stride, normals=True)
        fp, _, ms = enc.encode(cloud, i, i / capture.fps, residual_cloud=dense_i)
        yield fp, ms


def compress(
    capture: Capture, out: Path, cfg: CompressConfig, progress: bool = False, init: str | None = None
) -> dict[str, Any]:
    """Write a .skc stream; returns its summary."""
    sizes: list[int] = []
    enc_ms: list[float] = []
    model_bytes = 0
    deltas = 0
    with StreamWriter(out) as w:
        for item in compress_frames(capture, cfg, progress, init):
            if isinstance(item, ModelPacket):
                packet = encode(item)
                model_bytes = len(packet)
                w.write_bytes(packet)
                continue
            fp, ms = item
            deltas += bool(fp.flags & FrameFlags.DELTA)
            packet = encode(fp)
            sizes.append(len(packet))
            w.write_bytes(packet)
            enc_ms.append(ms)
    raw = capture.raw_bytes_per_frame() * len(sizes)
    total = model_bytes + sum(sizes)
    return {
        "stream": str(out),
        "frames": len(sizes),
        "residual_level": cfg.level,
        "init": init or default_init(capture),
        "model_bytes": model_bytes,
        "frame_bytes_median": int(np.median(sizes)),
        "delta_frames": deltas,  # inter-frame residuals (--keyframe-every > 1); the rest are keyframes
        "ratio": raw / total,
        "residual_ms_median": float(np.median(enc_ms)),
    }


def decode_stream(path: Path) -> Iterator[tuple[FramePacket, np.ndarray, np.ndarray]]:
    """Yield (frame packet, (N, 3) float32 world points, (N, 3) uint8 colours) per frame."""
    dec = StreamDecoder()
    with StreamReader(path) as reader:
        for msg in reader:
            if isinstance(msg, ModelPacket):
                dec.set_model(msg)
            elif isinstance(msg, FramePacket):
                try:
                    pts, col = dec.decode(msg)
                except ValueError as exc:
                    raise ValueError(f"{path}: {exc}") from None
                yield msg, pts, col


def write_ply(path: Path, points: np.ndarray, colors: np.ndarray) -> None:
    """Binary little-endian PLY with x, y, z (float32) and red, green, blue (uint8)."""
    n = len(points)
    rec = np.empty(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])
    rec["x"], rec["y"], rec["z"] = points[:, 0], points[:, 1], points[:, 2]
    rec["r"], rec["g"], rec["b"] = colors[:, 0], colors[:, 1], colors[:, 2]
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {n}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    with path.open("wb") as f:
        f.write(header.encode("ascii"))
        f.write(rec.tobytes())


def decompress(path: Path, out_dir: Path, progress: bool = False) -> dict[str, Any]:
    out_dir.mkdir(parents=True, exist_ok=True)
    n = 0
    points: list[int] = []
    for msg, pts, col in tqdm(decode_stream(path), desc="decoding", unit="frame", disable=not progress):
        write_ply(out_dir / f"frame_{msg.seq:06d}.ply", pts, col)
        n += 1
        points.append(len(pts))
    return {"frames": n, "out": str(out_dir), "points_median": int(np.median(points)) if points else 0}


def add_parser(sub: Subcommands) -> None:
    """`skelcomp compress` and `skelcomp decompress`."""
    p = sub.add_parser(
        "compress",
        help="compress a capture into a .skc stream file (motion + residual maps)",
        description=(
            "Track the capture and write a model packet, then one packet per frame with the link "
            "poses and, at residual level X > 0, per-link residual maps: depth and cell offsets "
            "(lossless zsparse) and colour (JPEG 4:4:4)."
        ),
    )
    p.add_argument("capture", type=Path, help="capture directory")
    p.add_argument("-o", "--out", type=Path, required=True, help="stream file to write (.skc)")
    p.add_argument(
        "--residuals", type=level, default=100.0, help="residual level in percent, 0-100 (default 100)"
    )
    p.add_argument("--frames", type=positive_int, default=None, help="compress only the first N frames")
    p.add_argument(
        "--color-codec", choices=["jpeg444", "jpeg", "png", "raw"], default="jpeg444", help="colour map codec"
    )
    add_init_flag(p)
    add_inter_flags(p, 1)
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(func=_cmd_compress)

    p = sub.add_parser(
        "decompress",
        help="rebuild the frames of a .skc stream as PLY point clouds",
        description="Decode a .skc stream file and write one binary PLY point cloud per frame.",
    )
    p.add_argument("stream", type=Path, help="stream file (.skc)")
    p.add_argument("-o", "--out", type=Path, required=True, help="directory for frame_NNNNNN.ply files")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(func=_cmd_decompress)


def _cmd_compress(a: argparse.Namespace) -> int:
    cap = Capture(a.capture)
    cfg = inter_config(CompressConfig(level=a.residuals, color_codec=a.color_codec, frames=a.frames), a)
    s = compress(cap, a.out, cfg, progress=not a.json and sys.stderr.isatty(), init=a.init)
    print(json.dumps(s) if a.json else "\n".join(f"{k:<20} {v}" for k, v in s.items()))
    return 0


def _cmd_decompress(a: argparse.Namespace) -> int:
    if not a.stream.is_file():
        raise CaptureError(f"stream file not found: {a.stream}")
    s = decompress(a.stream, a.out, progress=not a.json and sys.stderr.isatty())
    print(json.dumps(s) if a.json else "\n".join(f"{k:<12} {v}" for k, v in s.items()))
    return 0
