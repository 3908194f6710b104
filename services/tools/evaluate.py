"""`skelcomp evaluate`: skelcomp at several residual levels against peer codecs, on the same frames.

One pass over the capture.  Per frame: the tracker runs once (the motion does not depend on the
residual level) and its result is packed at every level; each peer codes the frame's raw maps.  Every
method's output cloud is scored against the same **reference**: the frame's clusters fused at the
evaluation stride (2 by default: the density skelcomp's display model has, and the one the splat
renderer's 320x240 views resolve).

Per method and frame: bytes on the wire (skelcomp: the encoded FramePacket, with the ModelPacket
counted once in the totals; peers: their payloads, no container), encode and decode ms (skelcomp:
fusing the frame at the residual stride (levels > 0), segmenting it onto the fitted skeleton,
residual grids, map codecs, packing and protocol encode, not tracking; decode = protocol decode +
reconstruction;
map peers' decode includes fusing the decoded maps into the cloud), render-PSNR (six splat views 60
degrees apart), D1 PSNR (peak = the reference's bounding-box diagonal) and Y PSNR.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from protocol import FramePacket, ModelPacket, decode_as, encode
from services.args import Subcommands, add_inter_flags, crf, inter_config, positive_int, subset_of
from services.stream import CompressConfig, FramePacker, StreamDecoder, StreamEncoder
from services.tools.init import add_init_flag, choose_skeleton, default_init
from services.tools.peers import H264_COLOR_CRF, PEERS, Decoded, curve_methods, make_peer
from services.tools.synth import SurfaceReference
from skelcomp_core.capture import Capture, CaptureError, Frame
from skelcomp_core.metrics import d1_y_psnr, psnr, ring_views, splat

LEVELS = (0.0, 25.0, 50.0, 100.0)
METHODS = (*(f"skelcomp-{int(x)}" for x in LEVELS), *PEERS)
#: --curves: skelcomp at these levels, and every peer at the settings of `peers.CURVES`.
CURVE_LEVELS = (0.0, 10.0, 25.0, 50.0, 75.0, 100.0)
#: skelcomp with inter-frame residuals (a keyframe every --keyframe-every frames) at these levels.
INTER_LEVELS = (25.0, 50.0, 75.0, 100.0)
INTER_METHODS = tuple(f"skelcomp-inter-{int(x)}" for x in INTER_LEVELS)
CURVE_METHODS = (*(f"skelcomp-{int(x)}" for x in CURVE_LEVELS), *INTER_METHODS, *curve_methods())
KNOWN_METHODS = tuple(dict.fromkeys((*METHODS, *CURVE_METHODS)))
#: --keyframe-every of the inter methods: a keyframe a second at 15 fps.
KEYFRAME_EVERY = 15
#: --reference: what the methods are scored against.
REFERENCES = ("capture", "surface")


def _skelcomp_level(method: str) -> tuple[float, bool]:
    """(residual level, inter-frame) of "skelcomp-100" or "skelcomp-inter-100"."""
    tail = method.removeprefix("skelcomp-")
    inter = tail.startswith("inter-")
    return float(tail.removeprefix("inter-")), inter


@dataclass
class _Series:
    name: str
    bytes: list[int] = field(default_factory=list)
    encode_ms: list[float] = field(default_factory=list)
    decode_ms: list[float] = field(default_factory=list)
    render: list[float] = field(default_factory=list)
    d1: list[float] = field(default_factory=list)
    y: list[float] = field(default_factory=list)
    points_out: list[int] = field(default_factory=list)
    fixed_bytes: int = 0  # sent once (the model packet)


def _db(v: float) -> float | None:
    # JSON has no infinity: identical outputs (lossless geometry) report null.
    return None if math.isinf(v) else round(v, 3)


def _mean_db(values: list[float]) -> float:
    """Mean in dB over frames; +inf only if every frame was identical (else the finite frames' mean)."""
    finite = [v for v in values if not math.isinf(v)]
    return float(np.mean(finite)) if finite else float("inf")


class _Reference:
    """The reference cloud of one frame and its six splat views, rendered once for all methods."""

    def __init__(self, points: np.ndarray, colors: np.ndarray) -> None:
        self.points = points
        self.colors = colors
        lo, hi = points.min(axis=0).astype(np.float64), points.max(axis=0).astype(np.float64)
        self.peak_m = float(np.linalg.norm(hi - lo))
        self.views = ring_views((lo + hi) / 2, 6)
        self.images = [splat(points, colors, T).astype(np.float64) for T in self.views]

    def render_psnr(self, points: np.ndarray, colors: np.ndarray) -> float:
        """Exactly :func:`skelcomp_core.metrics.render_psnr` with the reference's renders cached."""
        vals = [
            psnr(float(np.mean((ref - splat(points, colors, T).astype(np.float64)) ** 2)), 255.0)
            for ref, T in zip(self.images, self.views, strict=True)
        ]
        return float(np.mean(vals))

    def score(self, s: _Series, out: Decoded) -> None:
        s.points_out.append(len(out.points_world))
        if len(out.points_world) == 0:
            raise ValueError(f"{s.name} decoded an empty cloud")
        s.render.append(self.render_psnr(out.points_world, out.colors))
        d1, y = d1_y_psnr(self.points, self.colors, out.points_world, out.colors, self.peak_m)
        s.d1.append(d1)
        s.y.append(y)


class Evaluation:
    """One pass over a capture scoring every method on the same frames (see the module doc):
    ``Evaluation(capture, ...).run()`` -> the summary."""

    def __init__(
        self,
        capture: Capture,
        frames: int | None = None,
        stride: int = 2,
        methods: tuple[str, ...] = METHODS,
        h264_crf: int = H264_COLOR_CRF,
        init: str | None = None,
        inter: CompressConfig | None = None,
        reference: str = "capture",
    ) -> None:
        """inter: the settings of the skelcomp-inter methods (keyframe_every, hold_depth, hold_color;
        default: a keyframe every KEYFRAME_EVERY frames). reference: what every method is scored
        against, ``capture`` (the frame's clusters fused) or ``surface`` (a synthesized capture's
        noise-free surface, `SurfaceReference`; the capture's own cloud is then scored too)."""
        if reference not in REFERENCES:
            raise ValueError(f"reference must be one of {', '.join(REFERENCES)}, got {reference!r}")
        unknown = [m for m in methods if m not in KNOWN_METHODS]
        if unknown:
            raise ValueError(f"unknown method(s) {', '.join(unknown)}; known: {', '.join(KNOWN_METHODS)}")
        self.capture, self.stride, self.methods = capture, stride, methods
        self.init = init or default_init(capture)
        self.n = capture.frame_count if frames is None else min(frames, capture.frame_count)
        self.skelcomp = {m: _skelcomp_level(m) for m in methods if m.startswith("skelcomp-")}
        self.cfg = CompressConfig(level=0.0)
        self.inter_cfg = inter or replace(self.cfg, keyframe_every=KEYFRAME_EVERY)
        self.raw = capture.raw_bytes_per_frame()
        self.series = {m: _Series(m) for m in methods}
        self.enc: StreamEncoder | None = None
        self.decoders: dict[str, StreamDecoder] = {}
        self.packers: dict[str, FramePacker] = {}  # the inter methods' own (each keeps its chain)
        if self.skelcomp:
            self._start_skelcomp()
        peer_names = [m for m in methods if not m.startswith("skelcomp-")]
        self.peers = {name: make_peer(name, capture.fuser, stride, h264_crf) for name in peer_names}
        self.track_ms: list[float] = []
        self.ref_points: list[int] = []
        self.surface = SurfaceReference(capture) if reference == "surface" else None
        self.own = _Series("the capture's own cloud")  # scored against the surface only
        self.scored_points: list[int] = []

    def _start_skelcomp(self) -> None:
        """The encoder (its model from frame 0) and one decoder per method, sharing that model."""
        cap = self.capture
        dense = cap.fuse(0, stride=self.cfg.model_stride, normals=True)
        skel, _ = choose_skeleton(cap, self.init)
        self.enc = StreamEncoder(skel, dense, raw_bytes_per_frame=self.raw, fps=cap.fps, cfg=self.cfg)
        model_bytes = encode(self.enc.model)
        for m, (_, inter) in self.skelcomp.items():
            self.decoders[m] = StreamDecoder()
            self.decoders[m].set_model(decode_as(model_bytes, ModelPacket))
            self.series[m].fixed_bytes = len(model_bytes)
            if inter:
                self.packers[m] = FramePacker(self.enc.model, self.inter_cfg)

    def run(self, progress: bool = False) -> dict[str, Any]:
        for i in tqdm(range(self.n), desc="evaluating", unit="frame", disable=not progress, leave=False):
            frame = self.capture.frame(i)
            ref_cloud = self.capture.fuse(frame, stride=self.stride)
            self.ref_points.append(len(ref_cloud))  # the rate's denominator, whatever is scored against
            if self.surface is None:
                ref = _Reference(ref_cloud.points_world, ref_cloud.colors)
            else:
                truth = self.surface.cloud(i, self.stride)
                ref = _Reference(truth.points_world, truth.colors)
                ref.score(self.own, Decoded(ref_cloud.points_world, ref_cloud.colors))
            self.scored_points.append(len(ref.points))
            if self.enc is not None:
                self._skelcomp_frame(self.enc, i, frame, ref)
            self._peer_frame(frame, ref)
        return self.summary()

    def _skelcomp_frame(self, enc: StreamEncoder, i: int, frame: Frame, ref: _Reference) -> None:
        """Track frame i once, then pack, decode and score it at every level."""
        cfg = self.cfg
        cloud = self.capture.fuse(frame, stride=cfg.input_stride, normals=True)
        t0 = time.perf_counter()
        res = enc.tracker.track(cloud)
        self.track_ms.append(1e3 * (time.perf_counter() - t0))
        # The residuals' denser cloud: fused once per frame, its cost charged to every level > 0.
        t0 = time.perf_counter()
        dense_i = self.capture.fuse(frame, stride=cfg.residual_stride)
        fuse_ms = 1e3 * (time.perf_counter() - t0)
        for m, (lv, _) in self.skelcomp.items():
            s = self.series[m]
            t0 = time.perf_counter()
            packer = self.packers.get(m)
            if packer is None:
                fp, _ = enc.pack(cloud, res, i, frame.timestamp_s, level=lv, residual_cloud=dense_i)
            else:
                fp, _ = packer.pack(
                    res.T_world_link,
                    i,
                    frame.timestamp_s,
                    lv,
                    res.degraded,
                    dense_i.points_world,
                    dense_i.colors,
                )
            data = encode(fp)
            t1 = time.perf_counter()
            pts, col = self.decoders[m].decode(decode_as(data, FramePacket))
            t2 = time.perf_counter()
            s.bytes.append(len(data))
            s.encode_ms.append(1e3 * (t1 - t0) + (fuse_ms if lv > 0 else 0.0))
            s.decode_ms.append(1e3 * (t2 - t1))
            ref.score(s, Decoded(pts, col))

    def _peer_frame(self, frame: Frame, ref: _Reference) -> None:
        for name, peer in self.peers.items():
            s = self.series[name]
            t0 = time.perf_counter()
            payloads = peer.encode(frame.depth_mm, frame.color_rgb)
            t1 = time.perf_counter()
            out = peer.decode(payloads)
            t2 = time.perf_counter()
            s.bytes.append(sum(len(p) for p in payloads))
            s.encode_ms.append(1e3 * (t1 - t0))
            s.decode_ms.append(1e3 * (t2 - t1))
            ref.score(s, out)

    def summary(self) -> dict[str, Any]:
        cap = self.capture
        out: dict[str, Any] = {
            "frames": self.n,
            "capture": str(cap.path),
            "fps": cap.fps,
            "raw_bytes_per_frame": self.raw,
            "reference": f"all clusters fused at pixel stride {self.stride}",
            "init": self.init,
            "reference_points_median": int(np.median(self.ref_points)),
            "d1_peak": "bounding-box diagonal of the reference, metres",
            "timing": "median ms per frame; encode excludes tracking (track_ms_median)",
            "track_ms_median": float(np.median(self.track_ms)) if self.track_ms else None,
            "methods": [self._entry(self.series[m]) for m in self.methods],
        }
        if self.surface is not None:
            out["reference"] = (
                f"the noise-free surface, the true cameras' views fused at pixel stride {self.stride} "
                "(bits per point still per point of the capture's own fused cloud)"
            )
            out["scored_points_median"] = int(np.median(self.scored_points))
            own = self.own
            out["capture_own_cloud"] = {
                "render_psnr_db": _db(_mean_db(own.render)),
                "d1_psnr_db": _db(_mean_db(own.d1)),
                "y_psnr_db": _db(_mean_db(own.y)),
            }
        return out

    def _entry(self, s: _Series) -> dict[str, Any]:
        """One method's figures: totals and medians, means in dB, and per frame."""
        raw, n = self.raw, self.n
        total = s.fixed_bytes + sum(s.bytes)
        return {
            "name": s.name,
            "ratio": raw * n / total,
            "bits_per_point": 8.0 * total / sum(self.ref_points),
            "mbit_s": 8.0 * total / (n / self.capture.fps) / 1e6,
            "encode_ms": float(np.median(s.encode_ms)),
            "decode_ms": float(np.median(s.decode_ms)),
            "render_psnr_db": _db(_mean_db(s.render)),
            "d1_psnr_db": _db(_mean_db(s.d1)),
            "y_psnr_db": _db(_mean_db(s.y)),
            "bytes_total": total,
            "model_bytes": s.fixed_bytes,
            "frame_bytes_median": int(np.median(s.bytes)),
            "points_out_median": int(np.median(s.points_out)),
            "per_frame": {
                "bytes": s.bytes,
                "ratio": [round(raw / b, 2) for b in s.bytes],
                "encode_ms": [round(v, 2) for v in s.encode_ms],
                "decode_ms": [round(v, 2) for v in s.decode_ms],
                "render_psnr_db": [_db(v) for v in s.render],
                "d1_psnr_db": [_db(v) for v in s.d1],
                "y_psnr_db": [_db(v) for v in s.y],
            },
        }


def evaluate(
    capture: Capture,
    frames: int | None = None,
    stride: int = 2,
    methods: tuple[str, ...] = METHODS,
    progress: bool = False,
    h264_crf: int = H264_COLOR_CRF,
    init: str | None = None,
    inter: CompressConfig | None = None,
    reference: str = "capture",
) -> dict[str, Any]:
    """Run every method over the first ``frames`` frames; returns the summary (see module doc).
    skelcomp's tracker starts from the skeleton `init` names (`choose_skeleton`)."""
    return Evaluation(capture, frames, stride, methods, h264_crf, init, inter, reference).run(progress)


def add_parser(sub: Subcommands) -> None:
    p = sub.add_parser(
        "evaluate",
        help="measure skelcomp at residual levels 0/25/50/100 against yang, rvl-jpeg, h264 and draco",
        description=(
            "Track the capture once, pack every frame at residual levels 0, 25, 50 and 100, run the peer "
            "codecs on the same frames, and report ratio, bits per point, Mbit/s, encode/decode ms, "
            "render-PSNR, D1 PSNR and Y PSNR per method (means; per frame with --json)."
        ),
    )
    p.add_argument("capture", type=Path, help="capture directory")
    p.add_argument("--frames", type=positive_int, default=None, help="evaluate only the first N frames")
    p.add_argument("--stride", type=positive_int, default=2, help="pixel stride of the reference cloud (2)")
    p.add_argument("--plot", type=Path, default=None, help="write a rate-distortion PNG here")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument(
        "--methods",
        type=subset_of(KNOWN_METHODS, "method"),
        default=None,
        help="comma-separated subset, e.g. skelcomp-100,h264,draco@9 (default: all eight)",
    )
    p.add_argument(
        "--curves",
        type=Path,
        default=None,
        metavar="DIR",
        help="rate-distortion curves: skelcomp at levels 0-100 and each peer at several settings (Draco "
        "8-12 bits, H.264 CRF 18-51 with lossless and with lossy depth) in one pass; writes "
        "DIR/rd_render.png, rd_d1.png, rd_y.png and a verdict per peer",
    )
    p.add_argument(
        "--h264-crf",
        type=crf,
        default=13,
        help="CRF of the h264 peer's colour streams, 0 (best) .. 51 (default 13; depth stays lossless)",
    )
    p.add_argument(
        "--reference",
        choices=REFERENCES,
        default="capture",
        help="score against the capture's own fused cloud (default), or, for a capture skelcomp synth "
        "made, against the noise-free surface it was rendered from (the person as they were, seen "
        "through the true camera poses; the capture's own cloud is scored too)",
    )
    add_inter_flags(p, KEYFRAME_EVERY, "of the skelcomp-inter methods")
    add_init_flag(p)
    p.set_defaults(func=_cmd)


def _cmd(a: argparse.Namespace) -> int:
    cap = Capture(a.capture)
    if a.plot is not None and not a.plot.parent.is_dir():
        raise CaptureError(f"--plot: directory {a.plot.parent} does not exist")
    if a.curves is not None:
        if a.methods is not None:
            raise CaptureError("--curves runs its own methods: leave out --methods")
        a.curves.mkdir(parents=True, exist_ok=True)
    methods = a.methods if a.methods is not None else CURVE_METHODS if a.curves is not None else METHODS
    inter = inter_config(CompressConfig(level=0.0), a)
    s = evaluate(
        cap, a.frames, a.stride, methods, progress=True, h264_crf=a.h264_crf, init=a.init, inter=inter,
        reference=a.reference,
    )  # fmt: skip
    if a.plot is not None:
        plot_rd(s, a.plot)
    if a.curves is not None:
        s["curves"] = {
            "plots": plot_curves(s, a.curves),
            "verdicts": verdicts(s),  # render-PSNR, the paper's measure
            "verdicts_d1": verdicts(s, "d1_psnr_db"),
            "verdicts_y": verdicts(s, "y_psnr_db"),
        }
    print(json.dumps(s) if a.json else format_table(s))
    return 0


def format_table(summary: dict[str, Any]) -> str:
    """The summary as a plain-text table (means over the frames; null dB = identical, infinite)."""

    def db(v: float | None) -> str:
        return "inf" if v is None else f"{v:.2f}"

    w = max([13, *(len(e["name"]) for e in summary["methods"])])
    head = (
        f"{'method':<{w}} {'ratio':>9} {'bits/pt':>8} {'Mbit/s':>8} {'enc ms':>7} {'dec ms':>7} "
        f"{'render dB':>9} {'D1 dB':>7} {'Y dB':>7}"
    )
    lines = [
        f"{summary['frames']} frames, reference: {summary['reference']}; "
        f"skelcomp's start skeleton: {summary.get('init', 'truth')}",
        head,
    ]
    lines.extend(
        f"{e['name']:<{w}} {e['ratio']:>9.1f} {e['bits_per_point']:>8.3f} {e['mbit_s']:>8.3f} "
        f"{e['encode_ms']:>7.1f} {e['decode_ms']:>7.1f} {db(e['render_psnr_db']):>9} "
        f"{db(e['d1_psnr_db']):>7} {db(e['y_psnr_db']):>7}"
        for e in summary["methods"]
    )
    own = summary.get("capture_own_cloud")
    if own is not None:
        lines.append(
            f"the capture's own cloud against the surface: render {db(own['render_psnr_db'])} dB, "
            f"D1 {db(own['d1_psnr_db'])} dB, Y {db(own['y_psnr_db'])} dB"
        )
    if "curves" in summary:
        lines.append("rate-distortion curves: " + ", ".join(summary["curves"]["plots"]))
        lines += [f"  {peer} (render-PSNR): {v}" for peer, v in summary["curves"]["verdicts"].items()]
        for key, what in (("verdicts_d1", "D1"), ("verdicts_y", "Y")):
            lines += [f"  {peer} ({what}): {v}" for peer, v in summary["curves"].get(key, {}).items()]
    return "\n".join(lines)


def _family(name: str) -> str:
    """A method's curve: skelcomp (intra), skelcomp-inter, or the peer's name before its @setting."""
    if name.startswith("skelcomp-"):
        return "skelcomp-inter" if name.startswith("skelcomp-inter-") else "skelcomp"
    return name.partition("@")[0]


def verdicts(summary: dict[str, Any], metric: str = "render_psnr_db") -> dict[str, str]:
    """Per peer, one line: at how many of its points skelcomp, at equal or fewer bits per point,
    scores an equal or better `metric`, and the points where it does not."""
    methods = summary["methods"]
    sk = [(e["bits_per_point"], e[metric]) for e in methods if e["name"].startswith("skelcomp-")]
    out: dict[str, str] = {}
    for fam in dict.fromkeys(_family(e["name"]) for e in methods):
        if fam.startswith("skelcomp"):
            continue
        pts = [e for e in methods if _family(e["name"]) == fam]
        lost = []
        for e in pts:
            best = max((m for b, m in sk if b <= e["bits_per_point"] and m is not None), default=None)
            peer = e[metric] if e[metric] is not None else float("inf")
            if best is None or best < peer:
                got = "nothing" if best is None else f"{best:.2f} dB"
                lost.append(f"{e['name']} ({e['bits_per_point']:.2f} bits/pt, {peer:.2f} dB; skelcomp {got})")
        won = len(pts) - len(lost)
        out[fam] = (
            f"skelcomp dominates at all {len(pts)} points"
            if not lost
            else f"skelcomp dominates at {won} of {len(pts)} points; not at " + ", ".join(lost)
        )
    return out


def _log_bits_axis(ax: Any) -> None:
    """A log x axis of bits per point labelled 1, 2, 5, 10, 20, 50 ... in plain numbers (matplotlib's
    own minor labels, 2x10^0 and so on, run into each other)."""
    from matplotlib.ticker import FuncFormatter

    ax.set_xscale("log")
    ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    ax.xaxis.set_minor_formatter(FuncFormatter(lambda v, _: f"{v:g}" if f"{v:g}"[0] in "25" else ""))
    ax.set_xlabel("bits per reference point (log)")


def plot_curves(summary: dict[str, Any], out_dir: Path) -> list[str]:
    """One PNG per metric (render-PSNR, D1, Y) of bits per point (log) against it, a curve per method
    family (skelcomp's residual levels, each peer's settings)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fams: dict[str, list[dict[str, Any]]] = {}
    for e in summary["methods"]:
        fams.setdefault(_family(e["name"]), []).append(e)
    paths = []
    for key, label, fname in (
        ("render_psnr_db", "render-PSNR (dB, six views)", "rd_render.png"),
        ("d1_psnr_db", "D1 PSNR (dB)", "rd_d1.png"),
        ("y_psnr_db", "Y PSNR (dB)", "rd_y.png"),
    ):
        fig, ax = plt.subplots(figsize=(7, 4.5), dpi=120)
        for fam, es in fams.items():
            es = sorted((e for e in es if e[key] is not None), key=lambda e: e["bits_per_point"])
            if not es:
                continue
            style = {"skelcomp": "o-", "skelcomp-inter": "D-"}.get(fam, "s--")
            ax.plot([e["bits_per_point"] for e in es], [e[key] for e in es], style, label=fam, markersize=5)
            for e in es:
                name = e["name"]
                tag = name.rpartition("-")[2] + "%" if fam.startswith("skelcomp") else name.partition("@")[2]
                ax.annotate(tag, (e["bits_per_point"], e[key]), textcoords="offset points", xytext=(3, 4),
                            fontsize=7)  # fmt: skip
        own = summary.get("capture_own_cloud", {}).get(key)
        if own is not None:
            ax.axhline(own, color="grey", linestyle=":", linewidth=1.2, label="the capture's own cloud")
        _log_bits_axis(ax)
        ax.set_ylabel(label)
        against = "; scored against the noise-free surface" if own is not None else ""
        ax.set_title(f"{summary['capture']}: {summary['frames']} frames{against}", fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        path = out_dir / fname
        fig.savefig(path)
        plt.close(fig)
        paths.append(str(path))
    return paths


def plot_rd(summary: dict[str, Any], path: Path) -> None:
    """Rate-distortion PNG: bits per point (log) against render-PSNR, one marker per method."""
    # matplotlib takes about half a second to import, and only the plot needs it.
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=120)
    sk = [e for e in summary["methods"] if e["name"].startswith("skelcomp-")]
    if sk:
        ax.plot(
            [e["bits_per_point"] for e in sk],
            [e["render_psnr_db"] for e in sk],
            "o-",
            color="tab:blue",
            label="skelcomp (residual level)",
        )
        for j, e in enumerate(sk):
            ax.annotate(e["name"].split("-")[1] + "%", (e["bits_per_point"], e["render_psnr_db"]),
                        textcoords="offset points", xytext=(4, 7 if j % 2 else -13), fontsize=8)  # fmt: skip
    ax.axhline(30.0, color="grey", linestyle="--", linewidth=1, label="issue 4 target at 100%: 30 dB")
    markers = {"yang": "s", "rvl-jpeg": "D", "h264": "^", "draco": "v"}
    for e in summary["methods"]:
        if e["name"] in markers and e["render_psnr_db"] is not None:
            ax.plot(
                e["bits_per_point"], e["render_psnr_db"], markers[e["name"]], label=e["name"], markersize=8
            )
    _log_bits_axis(ax)
    ax.set_ylabel("render-PSNR (dB, six views)")
    ax.set_title(f"rate-distortion, {summary['frames']} frames ({summary['reference']})", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
