"""The encoder's and decoder's per-frame stages besides tracking; prints one JSON object.

    python benchmarks/bench_stages.py --capture data/captures/bench-01_01-300 [--frames 60]

Per frame of the capture (default rig): fusion of all clusters at stride 4 with normals (the
tracker's input) and at the residual stride (the residual grids' input), both with the compiled
kernels and with the numpy reference; residual encoding at 100% (segmentation onto the fitted
skeleton, grids, map codecs, packet bytes); and the decoder's rebuild of the packet (parsing the
bytes, decoding the maps, rebuilding the points; `decode_message` is the parsing alone). The same
for inter-frame residuals (`--keyframe-every`, default 15; `_inter` keys, keyframes and delta
frames together, and `_delta` for the delta frames alone), packed from the same tracking. Medians in ms,
each stage's variants interleaved frame by frame so they see the same load, plus the calibration
loop `python -m timeit "sum(range(10**6))"` of the same moment. Never run by CI.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import timeit
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from protocol import FrameFlags, decode, encode
from services.stream import CompressConfig, FramePacker, StreamDecoder, StreamEncoder
from skelcomp_core import jit
from skelcomp_core.camera import Fuser
from skelcomp_core.capture import Capture, CaptureError, load_initial_skeleton


def calibration_ms() -> float:
    """The calibration loop's best of 5, as `python -m timeit "sum(range(10**6))"` reports it."""
    return 1e3 * min(timeit.repeat("sum(range(10**6))", number=10, repeat=5)) / 10


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--capture", type=Path, required=True, help="a synthesized capture")
    ap.add_argument("--frames", type=int, default=60, help="frames to time (default 60)")
    ap.add_argument("--keyframe-every", type=int, default=15, help="of the inter-frame variant (default 15)")
    a = ap.parse_args()
    try:
        cap = Capture(a.capture)
    except CaptureError as e:
        sys.exit(f"bench_stages: {e}")
    jit.warm_up()
    cfg = CompressConfig(level=100.0)
    calib_before = calibration_ms()
    fast, ref = Fuser(cap.cameras), Fuser(cap.cameras, compiled=False)
    dense0 = fast.fuse(list(cap.frame(0).depth_mm), list(cap.frame(0).color_rgb), cfg.model_stride, True)
    enc = StreamEncoder(
        load_initial_skeleton(cap.path), dense0, raw_bytes_per_frame=cap.raw_bytes_per_frame(), fps=cap.fps,
        cfg=cfg,
    )  # fmt: skip
    dec = StreamDecoder()
    dec.set_model(decode(encode(enc.model)))  # type: ignore[arg-type]
    inter = FramePacker(enc.model, CompressConfig(level=100.0, keyframe_every=a.keyframe_every))
    dec_inter = StreamDecoder()
    dec_inter.set_model(decode(encode(enc.model)))  # type: ignore[arg-type]
    stages = ("fuse_input", "fuse_input_numpy", "fuse_residual", "fuse_residual_numpy", "residual_100")
    keys = (*stages, "decode_rebuild", "decode_message", "residual_100_inter", "decode_rebuild_inter")
    ms: dict[str, list[float]] = {k: [] for k in (*keys, "residual_100_delta", "decode_rebuild_delta")}
    sizes: dict[str, list[int]] = {"intra": [], "inter": []}
    points = []
    n = min(a.frames, cap.frame_count)
    for i in range(1, n):
        f = cap.frame(i)
        # In memory, as a live encoder holds a received time step (not pages of the capture file).
        d, c = [np.array(x) for x in f.depth_mm], [np.array(x) for x in f.color_rgb]
        pair = [(fast, ""), (ref, "_numpy")] if i % 2 else [(ref, "_numpy"), (fast, "")]
        for fuser, tag in pair:
            t0 = time.perf_counter()
            cloud = fuser.fuse(d, c, cfg.input_stride, normals=True)
            t1 = time.perf_counter()
            dense = fuser.fuse(d, c, cfg.residual_stride)
            t2 = time.perf_counter()
            ms["fuse_input" + tag].append(1e3 * (t1 - t0))
            ms["fuse_residual" + tag].append(1e3 * (t2 - t1))
        res = enc.tracker.track(cloud)
        for tag in ("", "_inter") if i % 2 else ("_inter", ""):
            t0 = time.perf_counter()
            if tag:
                # As StreamEncoder.pack does it: the stride-2 cloud segmented in the packer.
                fp, _ = inter.pack(res.T_world_link, i, i / cap.fps, 100.0, res.degraded, dense.points_world,
                                   dense.colors)  # fmt: skip
            else:
                fp, _ = enc.pack(cloud, res, i, i / cap.fps, residual_cloud=dense)
            data = encode(fp)
            t1 = time.perf_counter()
            packet = decode(data)
            t2 = time.perf_counter()
            pts, _ = (dec_inter if tag else dec).decode(packet)  # type: ignore[arg-type]
            t3 = time.perf_counter()
            ms["residual_100" + tag].append(1e3 * (t1 - t0))
            ms["decode_rebuild" + tag].append(1e3 * (t3 - t1))
            sizes["inter" if tag else "intra"].append(len(data))
            if tag and fp.flags & FrameFlags.DELTA:
                ms["residual_100_delta"].append(1e3 * (t1 - t0))
                ms["decode_rebuild_delta"].append(1e3 * (t3 - t1))
            if not tag:
                ms["decode_message"].append(1e3 * (t2 - t1))
                points.append(len(pts))
    out = {
        "capture": str(cap.path),
        "frames": n - 1,
        "calibration_ms": [round(calib_before, 1), round(calibration_ms(), 1)],
        "median_ms": {k: round(float(np.median(v)), 2) for k, v in ms.items()},
        "decoded_points_median": int(np.median(points)),
        "frame_bytes_median": {k: int(np.median(v)) for k, v in sizes.items()},
        "keyframe_every": a.keyframe_every,
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
