"""Where skelcomp's colour (Y PSNR) is lost, stage by stage; prints one JSON object.

    python benchmarks/bench_colour.py --capture data/captures/default-a [--frames 30] [--every 3] [--level L]

Tracks the capture once (the truth skeleton where it has one, as `skelcomp evaluate`), and packs
each scored frame at residual level --level (100) several ways, each decoded and scored against the
same reference as `skelcomp evaluate` (the frame fused at pixel stride 2), with `metrics.d1_y_psnr`
and, beside it, render-PSNR and the frame's bytes on the wire:

- ``jpeg444`` the live setting; ``raw`` lossless colour maps (the JPEG's share);
- ``raw, cell centres`` no sub-cell offsets (the offsets' share);
- ``oracle colours``: the decoded points, each given the colour of its nearest reference point: the
  best any colour coding could score on this geometry (the nearest-neighbour scoring's share);
- ``cell means on the reference``: the reference's own points, each given the mean colour of the
  reference points in its grid cell (link, cell): the averaging over cells alone, exact geometry.

Y is the larger of two mean squared errors (reference -> decoded, decoded -> reference); both are
reported. Never run by CI.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from protocol import FramePacket, decode_as, encode
from services.stream import CompressConfig, FramePacker, StreamDecoder, StreamEncoder
from services.tools.init import choose_skeleton
from skelcomp_core.capture import Capture
from skelcomp_core.codec.codec import segment_cylinders
from skelcomp_core.codec.residuals import cell_of
from skelcomp_core.metrics import luma, psnr, render_psnr


def _y_both(ref_p: np.ndarray, ref_c: np.ndarray, p: np.ndarray, c: np.ndarray) -> dict[str, float]:
    """Y PSNR each way, the metric's (the worse way), and render-PSNR."""
    _, ib = cKDTree(p).query(ref_p)
    _, ia = cKDTree(ref_p).query(p)
    yr, yd = luma(ref_c), luma(c)
    m_rd = float(np.mean((yr - yd[ib]) ** 2))
    m_dr = float(np.mean((yd - yr[ia]) ** 2))
    return {
        "y_db": psnr(max(m_rd, m_dr), 255.0),
        "ref_to_decoded_db": psnr(m_rd, 255.0),
        "decoded_to_ref_db": psnr(m_dr, 255.0),
        "render_db": render_psnr(ref_p, ref_c, p, c),
        "points": len(p),
    }


def _cell_means(
    enc: StreamEncoder, T: np.ndarray, pts: np.ndarray, col: np.ndarray, level: float
) -> np.ndarray:
    """Each reference point's colour replaced by the mean colour of its (link, grid cell), the
    points segmented onto the skeleton as the codec segments a frame."""
    codec = enc.packer.codec
    shapes = codec.model.shapes
    labels = segment_cylinders(pts, T, shapes, 0.12)
    out = col.astype(np.float64).copy()
    gs = codec.grids(level)
    for link in range(len(codec.model.skeleton)):
        grid = gs.grid(link)
        rows = np.flatnonzero(labels == link)
        if grid is None or len(rows) == 0:
            continue
        pl = (pts[rows].astype(np.float64) - T[link, :3, 3]) @ T[link, :3, :3]
        cells = cell_of(pl, grid)
        ok = cells >= 0
        n = np.bincount(cells[ok], minlength=grid.cells)
        for ch in range(3):
            s = np.bincount(cells[ok], col[rows[ok], ch].astype(np.float64), minlength=grid.cells)
            out[rows[ok], ch] = (s / np.maximum(n, 1))[cells[ok]]
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def capture_encoder(cap: Capture, cfg: CompressConfig) -> tuple[StreamEncoder, str]:
    """The stream encoder of `cap` as `skelcomp evaluate` makes it (its model from frame 0, the
    skeleton `choose_skeleton` picks), and where that skeleton came from."""
    skel, source = choose_skeleton(cap, None)
    enc = StreamEncoder(skel, cap.fuse(0, stride=cfg.model_stride, normals=True),
                        raw_bytes_per_frame=cap.raw_bytes_per_frame(), fps=cap.fps, cfg=cfg)  # fmt: skip
    return enc, source


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--capture", type=Path, required=True)
    ap.add_argument("--frames", type=int, default=30, help="track the first N frames (30)")
    ap.add_argument("--every", type=int, default=3, help="score every K-th of them (3)")
    ap.add_argument("--level", type=float, default=100.0, help="residual level (100)")
    a = ap.parse_args()
    cap = Capture(a.capture)
    n = min(a.frames, cap.frame_count)
    cfg = CompressConfig(level=a.level)
    enc, source = capture_encoder(cap, cfg)
    variants = {
        "jpeg444": cfg,
        "raw": CompressConfig(level=a.level, color_codec="raw"),
        "raw, cell centres": CompressConfig(level=a.level, color_codec="raw", offset_codec=""),
    }
    packers = {k: FramePacker(enc.model, c) for k, c in variants.items()}
    decoders = {}
    for k in variants:
        decoders[k] = StreamDecoder()
        decoders[k].set_model(enc.model)
    rows: dict[str, list[dict[str, float]]] = {k: [] for k in [*variants, "oracle colours", "cell means"]}
    for i in range(n):
        cloud = cap.fuse(i, stride=cfg.input_stride, normals=True)
        res = enc.tracker.track(cloud)
        if i % a.every:
            continue
        ref = cap.fuse(i, stride=2)
        dense = cap.fuse(i, stride=cfg.residual_stride)
        for k, packer in packers.items():
            T0 = res.T_world_link
            fp, _ = packer.pack(T0, i, i / cap.fps, a.level, False, dense.points_world, dense.colors)
            wire = encode(fp)
            pts, col = decoders[k].decode(decode_as(wire, FramePacket))
            rows[k].append({**_y_both(ref.points_world, ref.colors, pts, col), "kb": len(wire) / 1000})
            if k == "raw":
                _, nn = cKDTree(ref.points_world).query(pts)
                rows["oracle colours"].append(_y_both(ref.points_world, ref.colors, pts, ref.colors[nn]))
        T = np.asarray(res.T_world_link, np.float64)
        means = _cell_means(enc, T, ref.points_world, ref.colors, a.level)
        rows["cell means"].append(_y_both(ref.points_world, ref.colors, ref.points_world, means))
    out: dict[str, Any] = {"capture": str(cap.path), "frames_scored": len(rows["raw"]), "init": source,
                           "level": a.level}  # fmt: skip
    for k, rs in rows.items():
        out[k] = {f: round(float(np.mean([r[f] for r in rs])), 2) for f in rs[0]}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
