"""Every argparse type of the `skelcomp` command line, the flags all live services share, and the
one parser of zenoh endpoints."""

from __future__ import annotations

import argparse
import math
import re
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn, TypeAlias, TypeVar

from services.errors import ServiceError

if TYPE_CHECKING:
    from skelcomp_core.skeleton import Skeleton

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"


class Parser(argparse.ArgumentParser):
    """argparse's parser, with its usage and error on stderr and exit code 2."""

    def error(self, message: str) -> NoReturn:
        self.print_usage(sys.stderr)
        self.exit(2, f"{self.prog}: error: {message}\n")


#: What a subcommand module's ``add_parser(sub)`` gets: the subparsers of the `skelcomp` parser.
Subcommands: TypeAlias = "argparse._SubParsersAction[Parser]"


# --------------------------------------------------------------------------------------------------
# Zenoh endpoints
# --------------------------------------------------------------------------------------------------

_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|unixsock-stream)/.+")


@dataclass(frozen=True)
class Endpoint:
    """A zenoh locator: ``tcp/HOST:PORT``, ``udp/HOST:PORT``, or another protocol's ``PROTO/ADDRESS``."""

    protocol: str
    address: str  # everything after "PROTO/"
    host: str | None = None  # tcp, udp and tls: the host, without an IPv6 address's brackets
    port: int | None = None  # tcp, udp and tls


def parse_endpoint(s: str) -> Endpoint:
    """The one endpoint parser; ValueError, naming the expected form, for anything else."""
    if not _ENDPOINT.match(s):
        raise ValueError(f"endpoint {s!r} must look like tcp/HOST:PORT")
    protocol, _, address = s.partition("/")
    if protocol not in ("tcp", "udp", "tls"):
        return Endpoint(protocol, address)
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"endpoint {s!r} must look like tcp/HOST:PORT with a port 1-65535")
    return Endpoint(protocol, address, host.strip("[]"), int(port))


def tcp_host_port(s: str) -> tuple[str, int]:
    """``tcp/HOST:PORT`` -> (host, port): what a site dials and waits for; ValueError for anything else."""
    ep = parse_endpoint(s)
    if ep.protocol != "tcp" or ep.host is None or ep.port is None:
        raise ValueError(f"endpoint {s!r} must look like tcp/HOST:PORT")
    return ep.host, ep.port


def site_host_port(s: str) -> tuple[str, str, int]:
    """``tcp/HOST:PORT`` or ``tls/HOST:PORT`` -> (protocol, host, port): a site router's link."""
    ep = parse_endpoint(s)
    if ep.protocol not in ("tcp", "tls") or ep.host is None or ep.port is None:
        raise ValueError(f"endpoint {s!r} must look like tls/HOST:PORT (tcp/HOST:PORT with --insecure)")
    return ep.protocol, ep.host, ep.port


def _checked(check: Callable[[str], object], s: str) -> str:
    """`s` if `check(s)` passes, else its ValueError as an argparse error."""
    try:
        check(s)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return s


def endpoint(s: str) -> str:
    """argparse type: a zenoh endpoint (`parse_endpoint`)."""
    return _checked(parse_endpoint, s)


def site_endpoint(s: str) -> str:
    """argparse type: a ``tls/HOST:PORT`` or ``tcp/HOST:PORT`` endpoint (a site router's link)."""
    return _checked(site_host_port, s)


def tcp_endpoint(s: str) -> str:
    """argparse type: a ``tcp/HOST:PORT`` endpoint (a site's routers)."""
    return _checked(tcp_host_port, s)


# --------------------------------------------------------------------------------------------------
# Numbers and names
# --------------------------------------------------------------------------------------------------


def _number(s: str, kind: Callable[[str], Any], expected: str) -> Any:
    """`kind(s)` (int or float), or the argparse error "expected <expected>, got 's'"."""
    try:
        return kind(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {expected}, got {s!r}") from None


def _require(ok: bool, message: str) -> None:
    if not ok:
        raise argparse.ArgumentTypeError(message)


def positive_int(s: str) -> int:
    v: int = _number(s, int, "a whole number")
    _require(v >= 1, f"must be at least 1, got {v}")
    return v


def nonneg_int(s: str) -> int:
    v: int = _number(s, int, "a whole number")
    _require(v >= 0, f"must be at least 0, got {v}")
    return v


def positive_float(s: str) -> float:
    v: float = _number(s, float, "a number")
    _require(v > 0, f"must be positive, got {v}")
    return v


def nonneg_float(s: str) -> float:
    v: float = _number(s, float, "a number")
    _require(math.isfinite(v) and v >= 0, f"must be a finite number >= 0, got {s!r}")
    return v


def fraction(s: str) -> float:
    """A share within (0, 1]."""
    v = positive_float(s)
    _require(v <= 1.0, f"must be within (0, 1], got {v}")
    return v


def level(s: str) -> float:
    """A residual level, percent within 0..100."""
    v: float = _number(s, float, "a percentage")
    _require(0.0 <= v <= 100.0, f"must be within 0..100, got {v}")
    return v


def crf(s: str) -> int:
    """An x264 constant rate factor, 0..51."""
    v: int = _number(s, int, "an integer 0..51")
    _require(0 <= v <= 51, f"expected an integer 0..51, got {v}")
    return v


def subset_of(known: Sequence[str], what: str) -> Callable[[str], tuple[str, ...]]:
    """argparse type: a comma-separated subset of `known` (names of `what`, e.g. "method")."""

    def parse(s: str) -> tuple[str, ...]:
        names = tuple(x.strip() for x in s.split(",") if x.strip())
        unknown = [m for m in names if m not in known]
        if not names or unknown:
            raise argparse.ArgumentTypeError(
                f"unknown {what}(s) {', '.join(unknown) or s!r}; known: {', '.join(known)}"
            )
        return names

    return parse


def site_name(s: str) -> str:
    """A site's name as `skelcomp site` takes it: 1-32 letters, digits, - or _."""
    if not s or len(s) > 32 or not all(c.isalnum() or c in "-_" for c in s):
        raise argparse.ArgumentTypeError(f"site names are 1-32 letters, digits, - or _, got {s!r}")
    return s


# --------------------------------------------------------------------------------------------------
# Rerun sinks
# --------------------------------------------------------------------------------------------------

SINK_FORMS = "save:PATH.rrd, connect:URL, serve[:PATH.rrd] or none"


def parse_sink(spec: str) -> tuple[str, str | None]:
    """``save:PATH`` / ``connect:URL`` / ``connect`` / ``serve`` / ``serve:PATH`` / ``none`` ->
    (kind, argument); ServiceError for anything else."""
    kind, sep, arg = spec.partition(":")
    if kind == "save" and arg:
        return kind, arg
    if kind in ("connect", "serve"):
        return kind, arg or None
    if kind == "none" and not sep:
        return kind, None
    raise ServiceError(f"--rerun {spec!r}: expected {SINK_FORMS}")


def rerun_sink(s: str) -> str:
    """argparse type: a Rerun sink (`parse_sink`)."""
    try:
        parse_sink(s)
    except ServiceError:
        raise argparse.ArgumentTypeError(f"expected {SINK_FORMS}, got {s!r}") from None
    return s


# --------------------------------------------------------------------------------------------------
# The flags every live service has
# --------------------------------------------------------------------------------------------------


def add_common(p: argparse.ArgumentParser, *, connect: bool = True) -> None:
    """Flags every live service has: its router, a bounded run, a summary file, log level."""
    if connect:
        p.add_argument(
            "--connect",
            type=endpoint,
            action="append",
            default=None,
            metavar="ENDPOINT",
            help=f"router to connect to, tcp/HOST:PORT (repeatable; default {DEFAULT_ROUTER})",
        )
        p.add_argument("--no-shm", action="store_true", help="turn zenoh's shared-memory transport off")
    p.add_argument(
        "--duration", type=nonneg_float, default=0.0, help="stop after SECONDS (default: run until SIGTERM)"
    )
    p.add_argument(
        "--summary",
        type=Path,
        default=None,
        help="write a JSON summary here (rewritten about once a second while running, final at exit)",
    )
    p.add_argument("--log-level", choices=["debug", "info", "warning", "error"], default="info")


def add_inter_flags(p: argparse.ArgumentParser, every: int, whose: str = "") -> None:
    """--keyframe-every, --hold-depth and --hold-color (inter-frame residuals, CompressConfig)."""
    g = p.add_argument_group(
        "inter-frame residuals",
        "Between keyframes a frame sends only the residual cells that changed since the decoder got "
        "them; a decoder that missed a frame shows rigid motion alone until the next keyframe.",
    )
    g.add_argument(
        "--keyframe-every",
        type=positive_int,
        default=every,
        metavar="N",
        help=f"a keyframe every N frames {whose}(1: every frame; default {every})".replace("  ", " "),
    )
    g.add_argument(
        "--hold-depth",
        type=nonneg_int,
        default=8,
        metavar="MM",
        help="keep a cell's held depth while it moved by at most this many 1-mm steps (default 8)",
    )
    g.add_argument(
        "--hold-color",
        type=nonneg_int,
        default=16,
        metavar="LEVELS",
        help="keep a cell's held colour while no channel moved by more than this (of 255; default 16)",
    )


_C = TypeVar("_C")


def inter_config(cfg: _C, a: argparse.Namespace) -> _C:
    """`cfg` (a CompressConfig) with the flags of `add_inter_flags`."""
    return replace(  # type: ignore[type-var]
        cfg, keyframe_every=a.keyframe_every, hold_depth=a.hold_depth, hold_color=a.hold_color
    )


def skeleton_file(path: Path | None, flag: str = "--skeleton") -> Skeleton | None:
    """The skeleton file a service's `flag` names (None for none); a ServiceError (one line, exit
    2) if it is not one."""
    from skelcomp_core.capture import CaptureError, load_skeleton  # numpy: only where it is used

    if path is None:
        return None
    try:
        return load_skeleton(path)
    except CaptureError as e:
        raise ServiceError(f"{flag}: {e}") from None
