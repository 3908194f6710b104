"""The `skelcomp` command line: one entry point, one subcommand per job.

Each subcommand module has an ``add_parser(sub)`` that adds its subcommand(s) and sets ``func``;
this module only puts them together and turns the errors a user can fix into one line and exit 2.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
from collections.abc import Sequence
from typing import NoReturn

from services.args import Parser
from services.errors import UserError
from services.live import decoder, encoder, replay, router
from services.sites import demo, site
from services.tools import captures, certs, compress, evaluate, init, kernels, synth, track
from skelcomp_core.capture import CaptureError
from skelcomp_core.jit import KernelError

# In the order `skelcomp --help` lists them: synth and inspect, track, compress and decompress,
# evaluate, site, captures, demo, certs, the live services (router, replay, encoder, decoder), kernels.
COMMANDS = (
    synth,
    init,
    track,
    compress,
    evaluate,
    site,
    captures,
    demo,
    certs,
    router,
    replay,
    encoder,
    decoder,
    kernels,
)


def build_parser() -> Parser:
    parser = Parser(
        prog="skelcomp",
        description=(
            "skelcomp: skeleton-based compression of 3-D tele-immersion data. Synthesize captures, "
            "track skeletons, compress, and stream between TI sites."
        ),
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    sub.required = True
    for module in COMMANDS:
        module.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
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


def exit_now(rc: int) -> NoReturn:
    """End a process that has shut itself down (sessions closed, summaries and recordings written)
    without the interpreter's teardown: logs and standard streams flushed, then `os._exit`. In the
    teardown, a daemon thread of a native library (zenoh's, the packing worker's pipe reader) that
    wakes up is ended by a forced unwind, and one caught in native code aborts the process ("FATAL:
    exception not rethrown", exit -6: once in CI, an encoder given SIGTERM as it started)."""
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError):  # a closed or broken pipe: nothing to say there
            stream.flush()
    os._exit(rc)


if __name__ == "__main__":  # how sites, the demo and the tests start the services
    exit_now(main())
