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
        help="two linked TI sites on this machine, each watching the other (bounded time)",
        description=(
            "Run two TI sites on this machine: A replays the built-in capture default-a (CMU 01_01), "
            "B default-b (CMU 01_03); each has its own router, replay, encoder and decoder, the routers "
            "are linked and each site's decoder rebuilds the other's person into a Rerun recording. "
            "Synthesizes the captures on first use (about a minute each), then reuses them."
        ),
    )
    p.add_argument("--duration", type=_positive_float, default=30.0, help="seconds of streaming (30)")
    p.add_argument("--json", action="store_true", help="print one JSON object with a sites list")
    p.add_argument("--data", type=Path, default=DEFAULT_CAPTURE_DIR, help="where default captures live")
    p.add_argument(
        "--rerun-dir", type=Path, default=Path("out/demo"), help="where the .rrd files go (out/demo)"
    )
    p.add_argument(
        "--rerun",
        choices=["save", "serve"],
        default="save",
        help="save: one .rrd per site (default); serve: live web viewers on 127.0.0.1",
    )
    p.add_argument("--residuals", type=_level, default=None, help="encoder residual level, percent")
    p.add_argument("--workdir", type=Path, default=None, help="the sites' logs and summaries (a temp dir)")
    p.set_defaults(func=_cmd_demo)


# The built-in captures: name -> motion clip. All are 150 frames, default rig, ti noise.
DEFAULT_CAPTURES = {"default-a": DEFAULT_MOTION, "default-b": "/usr/share/assimp/models/BVH/01_03.bvh"}


def cached_capture(data: Path, name: str) -> Capture | None:
    """The built-in capture `name` under `data` if it exists and is of the current synthesis version."""
    from services.synth import SYNTH_VERSION

    try:
        cap = Capture(data / name)
    except CaptureError:
        return None
    return cap if cap.meta.get("source", {}).get("synth_version") == SYNTH_VERSION else None


def default_capture(
    data: Path, name: str = "default-a", progress: bool = True, motion: str | None = None
) -> Capture:
    """A built-in capture (DEFAULT_CAPTURES[name], or `motion`; 150 frames, 10 clusters, ti noise), made
    once and cached under `data`."""
    from services.synth import SynthConfig, UserError, synthesize

    cap = cached_capture(data, name)
    if cap is not None:
        return cap
    if motion is None:
        if name not in DEFAULT_CAPTURES:
            raise UserError(f"no built-in capture named {name!r} (have {', '.join(DEFAULT_CAPTURES)})")
        motion = DEFAULT_CAPTURES[name]
    cfg = SynthConfig(motion=motion, out=data / name, frames=150, preview=True, force=True)
    return synthesize(cfg, progress=progress)


def _cmd_demo(a: argparse.Namespace) -> int:
    from services.demo import DemoConfig, format_demo, run_demo

    caps = []
    for name in ("default-a", "default-b"):
        if cached_capture(a.data, name) is None:
            print(
                f"demo: synthesizing {name} from {Path(DEFAULT_CAPTURES[name]).name} (once; about a minute)",
                file=sys.stderr,
                flush=True,
            )
        caps.append(default_capture(a.data, name, progress=sys.stderr.isatty()).path)
    cfg = DemoConfig(
        captures=(caps[0], caps[1]),
        rerun_dir=a.rerun_dir,
        duration_s=a.duration,
        rerun=a.rerun,
        residuals=a.residuals,
        workdir=a.workdir,
    )
    r = run_demo(cfg)
    print(json.dumps(r) if a.json else format_demo(r))
    return 0 if all(s["error"] is None and s["frames_decoded"] > 0 for s in r["sites"]) else 1


def _add_captures(sub: argparse._SubParsersAction[_Parser]) -> None:
    p = sub.add_parser(
        "captures",
        help="make (once) the built-in captures default-a and default-b",
        description=(
            "Synthesize the built-in captures under --data unless they already exist: default-a (CMU "
            "01_01) and default-b (CMU 01_03), 150 frames each, default rig, ti noise."
        ),
    )
    p.add_argument("names", nargs="*", default=list(DEFAULT_CAPTURES), help="captures to make (both)")
    p.add_argument("--data", type=Path, default=DEFAULT_CAPTURE_DIR, help="where default captures live")
    p.set_defaults(func=_cmd_captures)


def _cmd_captures(a: argparse.Namespace) -> int:
    from services.synth import UserError

    for name in a.names:
        if name not in DEFAULT_CAPTURES:
            raise UserError(f"no built-in capture named {name!r} (have {', '.join(DEFAULT_CAPTURES)})")
    for name in a.names:
        cached = cached_capture(a.data, name) is not None
        if not cached:
            print(f"captures: synthesizing {name} (about a minute)", file=sys.stderr, flush=True)
        cap = default_capture(a.data, name, progress=sys.stderr.isatty())
        print(f"{name:<10} {cap.path}  {cap.frame_count} frames{' (cached)' if cached else ''}")
    return 0


def _add_site(sub: argparse._SubParsersAction[_Parser]) -> None:
    p = sub.add_parser(
        "site",
        help="run one TI site: its router, replay, encoder and decoder as supervised child processes",
        description=(
            "Start this site's router (linked to the other sites' routers), a looping replay of the "
            "capture, the encoder and a decoder watching another site; restart a child that dies (at "
            "most 3 times), and stop them all on Ctrl-C, SIGTERM or after --duration."
        ),
    )
    p.add_argument("--name", required=True, type=_site_name, help="this site's name, e.g. A")
    p.add_argument("--capture", required=True, type=Path, help="capture directory to replay")
    p.add_argument("--listen", required=True, type=_endpoint, help="this site's router, tcp/HOST:PORT")
    p.add_argument(
        "--connect", action="append", default=[], type=_endpoint, help="another site's router (repeatable)"
    )
    p.add_argument("--watch", required=True, type=_site_name, help="the site whose person to show")
    p.add_argument(
        "--rerun",
        type=_rerun_target,
        default="none",
        help="save:PATH.rrd | connect:URL | serve[:PATH.rrd] (a web viewer on 127.0.0.1; with PATH a "
        "recording too) | none",
    )
    p.add_argument("--residuals", type=_level, default=None, help="encoder residual level, percent")
    p.add_argument("--duration", type=_positive_float, default=None, help="stop after this many seconds")
    p.add_argument("--summary", type=Path, default=None, help="write the site's JSON summary here")
    p.add_argument("--workdir", type=Path, default=None, help="children's logs and summaries (a temp dir)")
    p.add_argument("--frames", type=_positive_int, default=None, help="replay only the first N frames")
    p.add_argument("--grace", type=_positive_float, default=8.0, help="seconds before SIGKILL on stop (8)")
    p.add_argument(
        "--web-port", type=_positive_int, default=9090, help="--rerun serve: web viewer port (9090)"
    )
    p.add_argument("--grpc-port", type=_positive_int, default=9876, help="--rerun serve: gRPC port (9876)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(func=_cmd_site)


def _site_name(s: str) -> str:
    if not s or len(s) > 32 or not all(c.isalnum() or c in "-_" for c in s):
        raise argparse.ArgumentTypeError(f"site names are 1-32 letters, digits, - or _, got {s!r}")
    return s


def _endpoint(s: str) -> str:
    from services.site import parse_endpoint
    from services.synth import UserError

    try:
        parse_endpoint(s)
    except UserError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return s


def _rerun_target(s: str) -> str:
    kind, sep, rest = s.partition(":")
    if (s in ("serve", "none")) or (sep and kind in ("save", "connect", "serve") and rest):
        return s
    raise argparse.ArgumentTypeError(
        f"expected save:PATH.rrd, connect:URL, serve[:PATH.rrd] or none, got {s!r}"
    )


def _cmd_site(a: argparse.Namespace) -> int:
    from services.site import SiteConfig, format_site, run_site

    cfg = SiteConfig(
        name=a.name,
        capture=a.capture,
        listen=a.listen,
        connect=tuple(a.connect),
        watch=a.watch,
        rerun=a.rerun,
        residuals=a.residuals,
        duration_s=a.duration,
        summary=a.summary,
        workdir=a.workdir,
        replay_frames=a.frames,
        grace_s=a.grace,
        web_port=a.web_port,
        grpc_port=a.grpc_port,
    )
    rc, s = run_site(cfg)
    print(json.dumps(s) if a.json else format_site(s))
    return rc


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
            "poses and, at residual level X > 0, per-link residual maps: depth and cell offsets "
            "(lossless zsparse) and colour (JPEG 4:4:4)."
        ),
    )
    p.add_argument("capture", type=Path, help="capture directory")
    p.add_argument("-o", "--out", type=Path, required=True, help="stream file to write (.skc)")
    p.add_argument(
        "--residuals", type=_level, default=100.0, help="residual level in percent, 0-100 (default 100)"
    )
    p.add_argument("--frames", type=_positive_int, default=None, help="compress only the first N frames")
    p.add_argument(
        "--color-codec", choices=["jpeg444", "jpeg", "png", "raw"], default="jpeg444", help="colour map codec"
    )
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


def _add_evaluate(sub: argparse._SubParsersAction[_Parser]) -> None:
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
    p.add_argument("--frames", type=_positive_int, default=None, help="evaluate only the first N frames")
    p.add_argument("--stride", type=_positive_int, default=2, help="pixel stride of the reference cloud (2)")
    p.add_argument("--plot", type=Path, default=None, help="write a rate-distortion PNG here")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument(
        "--methods",
        type=_methods,
        default=None,
        help="comma-separated subset, e.g. skelcomp-100,h264 (default: all eight)",
    )
    p.add_argument(
        "--h264-crf",
        type=_crf,
        default=13,
        help="CRF of the h264 peer's colour streams, 0 (best) .. 51 (default 13; depth stays lossless)",
    )
    p.set_defaults(func=_cmd_evaluate)


def _methods(s: str) -> tuple[str, ...]:
    from services.evaluate import METHODS

    names = tuple(x.strip() for x in s.split(",") if x.strip())
    unknown = [m for m in names if m not in METHODS]
    if not names or unknown:
        raise argparse.ArgumentTypeError(
            f"unknown method(s) {', '.join(unknown) or s!r}; known: {', '.join(METHODS)}"
        )
    return names


def _crf(s: str) -> int:
    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer 0..51, got {s!r}") from None
    if not 0 <= v <= 51:
        raise argparse.ArgumentTypeError(f"expected an integer 0..51, got {v}")
    return v


def _cmd_evaluate(a: argparse.Namespace) -> int:
    from services.evaluate import METHODS, evaluate, format_table, plot_rd

    cap = Capture(a.capture)
    if a.plot is not None and not a.plot.parent.is_dir():
        raise CaptureError(f"--plot: directory {a.plot.parent} does not exist")
    methods = a.methods if a.methods is not None else METHODS
    s = evaluate(cap, frames=a.frames, stride=a.stride, methods=methods, progress=True, h264_crf=a.h264_crf)
    if a.plot is not None:
        plot_rd(s, a.plot)
    print(json.dumps(s) if a.json else format_table(s))
    return 0


def _add_kernels(sub: argparse._SubParsersAction[_Parser]) -> None:
    p = sub.add_parser(
        "kernels",
        help="compile the numba kernels once (setup does it), or check they load",
        description=(
            "Compile skelcomp's numba kernels into the on-disk cache (about a minute, once per machine "
            "and version of the kernels; scripts/setup.sh and the Docker build run it), or load them "
            "from there (a second or two). Prints where the cache is and how long it took."
        ),
    )
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.set_defaults(func=_cmd_kernels)


def _cmd_kernels(a: argparse.Namespace) -> int:
    import time

    from skelcomp_core import jit

    cache = jit.cache_dir()
    before = set(cache.rglob("*.nbi")) if cache.exists() else set()
    t0 = time.perf_counter()
    jit.warm_up()
    fresh = bool(set(cache.rglob("*.nbi")) - before)  # numba wrote an index for each kernel it compiled
    s = {"cache": str(cache), "compiled": fresh, "seconds": round(time.perf_counter() - t0, 2)}
    if a.json:
        print(json.dumps(s))
    else:
        print(f"kernels {'compiled' if fresh else 'loaded'} in {s['seconds']} s ({cache})")
    return 0


def _add_live(sub: argparse._SubParsersAction[_Parser]) -> None:
    """The live services of issue 5, one module each: router, replay, encoder, decoder."""
    from services import decoder, encoder, replay, router

    for mod in (router, replay, encoder, decoder):
        mod.add_parser(sub)


COMMANDS: tuple[Callable[[argparse._SubParsersAction[_Parser]], None], ...] = (
    _add_synth,
    _add_inspect,
    _add_track,
    _add_compress,
    _add_decompress,
    _add_evaluate,
    _add_site,
    _add_captures,
    _add_demo,
    _add_live,
    _add_kernels,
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
    from skelcomp_core.jit import KernelError

    args = build_parser().parse_args(argv)
    try:
        rc: int = args.func(args)
        return rc
    except (UserError, CaptureError, KernelError, ValueError, OSError) as e:
        print(f"skelcomp {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"skelcomp {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
