"""The `skelcomp` command line: one entry point, one subcommand per job."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from skelcomp_core.capture import Capture, CaptureError, summarize

DEFAULT_CAPTURE_DIR = Path("data/captures")
DEFAULT_MOTION = "/usr/share/assimp/models/BVH/01_01.bvh"


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        self.print_usage(sys.stderr)
        self.exit(2, f"{self.prog}: error: {message}\n")


def _positive_int(s: str) -> int:
    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {s!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {v}")
    return v


def _positive_float(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {s!r}") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {v}")
    return v


def _add_synth(sub: argparse._SubParsersAction[_Parser]) -> None:
    p = sub.add_parser(
        "synth",
        help="synthesize a TI capture from a motion clip",
        description=(
            "Render a real motion-capture clip through a skinned human body and a ring of RGB-D camera "
            "clusters, with a stereo-like noise model, into a capture directory."
        ),
    )
    p.add_argument("--motion", required=True, help="BVH file, DeepMimic clip file, or deepmimic:NAME")
    p.add_argument("--out", required=True, type=Path, help="capture directory to create")
    p.add_argument("--frames", type=_positive_int, default=150, help="frames to render (default 150)")
    p.add_argument(
        "--start", type=int, default=None, help="clip frame to start at (default: skip a leading T-pose)"
    )
    p.add_argument("--clusters", type=_positive_int, default=10, help="camera clusters on the ring (10)")
    p.add_argument("--width", type=_positive_int, default=640, help="image width in pixels (640)")
    p.add_argument("--height", type=_positive_int, default=480, help="image height in pixels (480)")
    p.add_argument("--fps", type=_positive_float, default=15.0, help="capture frame rate (15)")
    p.add_argument("--noise", choices=["none", "low", "ti", "high"], default="ti", help="noise model (ti)")
    p.add_argument("--garment", choices=["none", "skirt"], default="none", help="loose non-rigid garment")
    p.add_argument("--seed", type=int, default=0, help="noise seed (0)")
    p.add_argument("--jobs", type=int, default=0, help="render processes (default: one per core)")
    p.add_argument("--preview", action="store_true", help="also write DIR/preview.png (all clusters)")
    p.add_argument("--force", action="store_true", help="replace an existing capture at --out")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(func=_cmd_synth)


def _cmd_synth(a: argparse.Namespace) -> int:
    from services.synth import SynthConfig, format_summary, synthesize

    cfg = SynthConfig(
        motion=a.motion,
        out=a.out,
        frames=a.frames,
        start=a.start,
        clusters=a.clusters,
        width=a.width,
        height=a.height,
        fps=a.fps,
        noise=a.noise,
        garment=a.garment,
        seed=a.seed,
        preview=a.preview,
        force=a.force,
        jobs=a.jobs,
    )
    cap = synthesize(cfg, progress=not a.json and sys.stderr.isatty())
    s = summarize(cap)
    print(json.dumps(s) if a.json else format_summary(s))
    if a.preview and not a.json:
        print(f"preview     {cfg.out / 'preview.png'}")
    return 0


def _add_inspect(sub: argparse._SubParsersAction[_Parser]) -> None:
    p = sub.add_parser("inspect", help="summarize an existing capture", description="Summarize a capture.")
    p.add_argument("capture", type=Path, help="capture directory")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--preview", type=Path, default=None, help="write a PNG montage of frame --frame here")
    p.add_argument("--frame", type=int, default=0, help="frame for --preview (0)")
    p.set_defaults(func=_cmd_inspect)


def _cmd_inspect(a: argparse.Namespace) -> int:
    from services.synth import UserError, format_summary, write_preview

    cap = Capture(a.capture)
    if a.preview is not None:
        if not 0 <= a.frame < cap.frame_count:
            raise UserError(f"--frame must be within 0..{cap.frame_count - 1}")
        write_preview(cap, a.frame, a.preview)
    s = summarize(cap)
    print(json.dumps(s) if a.json else format_summary(s))
    return 0


def _add_demo(sub: argparse._SubParsersAction[_Parser]) -> None:
    p = sub.add_parser(
        "demo",
        help="run the main job on the built-in default capture",
        description="Synthesize (once, then reuse) the default capture and print its summary.",
    )
    p.add_argument("--data", type=Path, default=DEFAULT_CAPTURE_DIR, help="where default captures live")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(func=_cmd_demo)


def default_capture(data: Path, name: str = "default-a", progress: bool = True) -> Capture:
    """The built-in default capture (CMU 01_01, 150 frames, 10 clusters, ti noise), made once and cached."""
    from services.synth import SYNTH_VERSION, SynthConfig, synthesize

    path = data / name
    try:
        cap = Capture(path)
        if cap.meta.get("source", {}).get("synth_version") == SYNTH_VERSION:
            return cap
    except CaptureError:
        pass
    motions = {"default-a": DEFAULT_MOTION, "default-b": "/usr/share/assimp/models/BVH/01_03.bvh"}
    cfg = SynthConfig(motion=motions[name], out=path, frames=150, preview=True, force=True)
    return synthesize(cfg, progress=progress)


def _cmd_demo(a: argparse.Namespace) -> int:
    from services.synth import format_summary

    cap = default_capture(a.data, progress=not a.json and sys.stderr.isatty())
    s = summarize(cap)
    print(json.dumps(s) if a.json else format_summary(s))
    return 0


def _add_track(sub: argparse._SubParsersAction[_Parser]) -> None:
    p = sub.add_parser(
        "track",
        help="track the skeleton through a capture (ARTICP) and score it",
        description=(
            "Fit the articulated skeleton to every frame of a capture, starting from its initial "
            "skeleton, and report speed and, for synthesized captures, the paper's normalized joint "
            "error e_t. --sweep reproduces the paper's Figures 5-7 as tables and PNG plots."
        ),
    )
    p.add_argument("capture", type=Path, help="capture directory")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--frames", type=_positive_int, default=None, help="track only the first N frames")
    p.add_argument(
        "--downsample", type=_fraction, default=0.15, help="share of the first frame kept in the model (0.15)"
    )
    p.add_argument("--no-global", action="store_true", help="ablation: no global fitting (Sec. 3.4)")
    p.add_argument("--no-articulation", action="store_true", help="ablation: links fitted as free bodies")
    p.add_argument("--plain-kdtree", action="store_true", help="ablation: one k-d tree, no (n,c) clusters")
    p.add_argument("--sweep", action="store_true", help="run the Figures 5-7 sweep (slow)")
    p.add_argument("--out", type=Path, default=None, help="sweep output folder (default CAPTURE-sweep)")
    p.set_defaults(func=_cmd_track)


def _fraction(s: str) -> float:
    v = _positive_float(s)
    if v > 1.0:
        raise argparse.ArgumentTypeError(f"must be within (0, 1], got {v}")
    return v


def _cmd_track(a: argparse.Namespace) -> int:
    from services.track import format_sweep, format_table, load_truth, run_from_flags, sweep, track_capture

    cap = Capture(a.capture)
    progress = not a.json and sys.stderr.isatty()
    if a.sweep:
        out = a.out if a.out is not None else a.capture.parent / (a.capture.name + "-sweep")
        r = sweep(cap, a.frames or 60, out, progress=progress)
        print(json.dumps(r) if a.json else format_sweep(r))
        return 0
    run = run_from_flags(a.frames, a.downsample, a.no_global, a.no_articulation, a.plain_kdtree)
    s = track_capture(cap, run, load_truth(a.capture), progress=progress)
    print(json.dumps(s) if a.json else format_table(s))
    return 0


def _add_compress(sub: argparse._SubParsersAction[_Parser]) -> None:
    p = sub.add_parser(
        "compress",
        help="compress a capture into a .skc stream file (motion + residual maps)",
        description=(
            "Track the capture and write a model packet, then one packet per frame with the link "
            "poses and, at residual level X > 0, per-link depth (PNG) and colour (JPEG) residual maps."
        ),
    )
    p.add_argument("capture", type=Path, help="capture directory")
    p.add_argument("-o", "--out", type=Path, required=True, help="stream file to write (.skc)")
    p.add_argument(
        "--residuals", type=_level, default=100.0, help="residual level in percent, 0-100 (default 100)"
    )
    p.add_argument("--frames", type=_positive_int, default=None, help="compress only the first N frames")
    p.add_argument("--color-codec", choices=["jpeg", "png", "raw"], default="jpeg", help="colour map codec")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(func=_cmd_compress)


def _level(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a percentage, got {s!r}") from None
    if not 0.0 <= v <= 100.0:
        raise argparse.ArgumentTypeError(f"must be within 0..100, got {v}")
    return v


def _cmd_compress(a: argparse.Namespace) -> int:
    from services.compress import CompressConfig, compress

    cap = Capture(a.capture)
    cfg = CompressConfig(level=a.residuals, color_codec=a.color_codec, frames=a.frames)
    s = compress(cap, a.out, cfg, progress=not a.json and sys.stderr.isatty())
    print(json.dumps(s) if a.json else "\n".join(f"{k:<20} {v}" for k, v in s.items()))
    return 0


def _add_decompress(sub: argparse._SubParsersAction[_Parser]) -> None:
    p = sub.add_parser(
        "decompress",
        help="rebuild the frames of a .skc stream as PLY point clouds",
        description="Decode a .skc stream file and write one binary PLY point cloud per frame.",
    )
    p.add_argument("stream", type=Path, help="stream file (.skc)")
    p.add_argument("-o", "--out", type=Path, required=True, help="directory for frame_NNNNNN.ply files")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(func=_cmd_decompress)


def _cmd_decompress(a: argparse.Namespace) -> int:
    from services.compress import decompress

    if not a.stream.is_file():
        raise CaptureError(f"stream file not found: {a.stream}")
    s = decompress(a.stream, a.out, progress=not a.json and sys.stderr.isatty())
    print(json.dumps(s) if a.json else "\n".join(f"{k:<12} {v}" for k, v in s.items()))
    return 0


COMMANDS: tuple[Callable[[argparse._SubParsersAction[_Parser]], None], ...] = (
    _add_synth,
    _add_inspect,
    _add_track,
    _add_compress,
    _add_decompress,
    _add_demo,
)


def build_parser() -> _Parser:
    parser = _Parser(
        prog="skelcomp",
        description=(
            "skelcomp: skeleton-based compression of 3-D tele-immersion data. Synthesize captures, "
            "track skeletons, compress, and stream between TI sites."
        ),
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    for add in COMMANDS:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from services.synth import UserError

    args = build_parser().parse_args(argv)
    try:
        rc: int = args.func(args)
        return rc
    except (UserError, CaptureError, ValueError, OSError) as e:
        print(f"skelcomp {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"skelcomp {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
