"""How much would inter-frame residual coding save? One JSON object; a measurement for issue 17.

    python benchmarks/bench_temporal.py --capture data/captures/default-a [--frames 60]

Tracks the capture (as `skelcomp evaluate`: the truth skeleton where it has one) and takes each
frame's level-100 residual atlas (depth codes, colours, offsets), exactly what the wire carries.
Against the previous frame's atlas (in link coordinates, so rigid motion is already gone) it counts
how the cells change and codes, with the wire's own map codecs, three ways:

- ``intra``: what is sent today (zsparse depth and offsets, JPEG 4:4:4 colour);
- ``changed cells``: the cells seen now whose depth code moved by more than T steps (T = 0, 2, 5),
  or that were not seen before, as a sparse map; the decoder keeps the others from its last frame;
- ``difference``: depth minus the previous depth where both were seen, zsparse (lossless).

Colour is not predicted here (JPEG of a colour difference would need its own measurement). Never
run by CI.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_colour import capture_encoder  # type: ignore[import-not-found]

from protocol.mapcodec import codec as map_codec
from services.stream import CompressConfig
from skelcomp_core.capture import Capture
from skelcomp_core.codec.residuals import NO_DATA, fill_unseen

LEVEL = 100.0
THRESHOLDS = (0, 2, 5)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--capture", type=Path, required=True)
    ap.add_argument("--frames", type=int, default=60)
    a = ap.parse_args()
    cap = Capture(a.capture)
    n = min(a.frames, cap.frame_count)
    cfg = CompressConfig(level=LEVEL)
    enc, source = capture_encoder(cap, cfg)
    codec = enc.packer.codec
    zs, jpg = map_codec("zsparse"), map_codec("jpeg444")
    rows: list[dict[str, float]] = []
    prev = None
    for i in range(n):
        cloud = cap.fuse(i, stride=cfg.input_stride, normals=True)
        res = enc.tracker.track(cloud)
        dense = cap.fuse(i, stride=cfg.residual_stride)
        atlas = codec.residual_atlas(
            res.T_world_link.astype(np.float64), dense.points_world, dense.colors, LEVEL
        )
        assert atlas is not None and atlas.offset is not None
        d = atlas.depth
        seen = d != NO_DATA
        r: dict[str, float] = {
            "seen_cells": int(seen.sum()),
            "intra_depth": len(zs.encode(d)),
            "intra_offset": len(zs.encode(atlas.offset)),
            "intra_color": len(jpg.encode(fill_unseen(atlas.color, seen))),
        }
        if prev is not None:
            pseen = prev != NO_DATA
            both = seen & pseen
            delta = np.where(both, d.astype(np.int32) - prev.astype(np.int32), 0)
            r["seen_before_share"] = float(both.sum() / max(seen.sum(), 1))
            r["median_abs_change_steps"] = float(np.median(np.abs(delta[both]))) if both.any() else 0.0
            for t in THRESHOLDS:
                changed = seen & (~pseen | (np.abs(delta) > t))
                r[f"changed_share_t{t}"] = float(changed.sum() / max(seen.sum(), 1))
                r[f"changed_depth_t{t}"] = len(zs.encode(np.where(changed, d, NO_DATA).astype(np.int16)))
            diff = np.where(both, delta, np.where(seen, d, NO_DATA)).astype(np.int16)
            r["difference_depth"] = len(zs.encode(diff))
            rows.append(r)
        prev = d.copy()
    out: dict[str, Any] = {"capture": str(cap.path), "frames": n, "init": source, "level": LEVEL}
    out["median"] = {k: round(float(np.median([x[k] for x in rows])), 3) for k in rows[0]}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
