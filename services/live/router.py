"""`skelcomp router`: one site's Zenoh router, a plain Python process in router mode.

No zenohd binary is needed: ``zenoh.open`` with ``mode: router`` is the router.  ``--connect`` names
the other site's router; the link is retried forever in the background, so the two routers may start
in any order and a lost site link comes back by itself (about 2 s after the other side returns).

Other sites link over ``tls/`` with mutual TLS (``--certs DIR``: ca.pem, <site>.pem, <site>.key) and
get only what security.py's access control lets another site do; the site's own services dial a
loopback ``tcp/127.0.0.1`` endpoint.  A non-loopback ``tcp/`` listener or a ``tcp/`` site link needs
``--insecure`` (plain TCP, no access control, a warning at every start).
"""

from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from services.args import Subcommands, add_common, endpoint, site_name
from services.errors import ServiceError
from services.live import security, topics
from services.runtime import Runner, SummaryFile, setup_logging


@dataclass(frozen=True)
class RouterConfig:
    listen: tuple[str, ...]
    connect: tuple[str, ...] = ()
    site: str | None = None  # names the token ti/<site>/alive/router; with tls/, the certificate's CN
    sec: security.Security = field(default_factory=security.Security)
    shm: bool = True
    duration_s: float = 0.0
    summary: Path | None = None


def add_parser(sub: Subcommands) -> None:
    p = sub.add_parser(
        "router",
        help="run one site's Zenoh router (linked to the other site's router)",
        description=(
            "A Zenoh router in router mode. Services of the site connect to its loopback tcp/ --listen "
            "endpoint, other sites' routers to its tls/ one (mTLS, access control); --connect links it "
            "to another site's router, retried until it answers and after any loss."
        ),
    )
    p.add_argument(
        "--listen",
        type=endpoint,
        action="append",
        required=True,
        metavar="ENDPOINT",
        help="tls/HOST:PORT for other sites, tcp/127.0.0.1:PORT for this site's services (repeatable)",
    )
    p.add_argument(
        "--connect",
        type=endpoint,
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="another site's router, tls/HOST:PORT (tcp/ with --insecure; repeatable)",
    )
    p.add_argument(
        "--site", default=None, help="site name (liveliness token ti/<site>/alive/router; the CN with tls/)"
    )
    add_security(p)
    p.add_argument("--no-shm", action="store_true", help="turn zenoh's shared-memory transport off")
    add_common(p, connect=False)
    p.set_defaults(func=_cmd)


def add_security(p: argparse.ArgumentParser) -> None:
    """The flags of a router's site links (`skelcomp router` and `skelcomp site`)."""
    p.add_argument(
        "--certs",
        type=Path,
        default=Path("certs"),
        help="certificate directory: ca.pem, <site>.pem, <site>.key (skelcomp certs; default certs)",
    )
    p.add_argument(
        "--peer",
        action="append",
        default=[],
        type=site_name,
        metavar="SITE",
        help="another site whose router may link to this one (its certificate's CN; repeatable)",
    )
    p.add_argument(
        "--insecure", action="store_true", help="plain TCP between sites: no TLS, no access control"
    )


def security_of(a: argparse.Namespace, site: str | None, peers: tuple[str, ...] = ()) -> security.Security:
    return security.Security(
        site=site, certs=a.certs, peers=tuple(dict.fromkeys((*a.peer, *peers))), insecure=a.insecure
    )


def _cmd(a: argparse.Namespace) -> int:
    if a.site is not None:
        topics.check_name("site", a.site)
    cfg = RouterConfig(
        listen=tuple(a.listen),
        connect=tuple(a.connect),
        site=a.site,
        sec=security_of(a, a.site),
        shm=not a.no_shm,
        duration_s=a.duration,
        summary=a.summary,
    )
    return run(cfg, setup_logging("router", a.log_level))


def run(cfg: RouterConfig, log: logging.Logger) -> int:
    runner = Runner(cfg.duration_s)
    summary = SummaryFile(cfg.summary)
    security.warn_if_insecure(cfg.sec, log)
    zcfg = topics.zenoh_config("router", cfg.listen, cfg.connect, shm=cfg.shm)
    security.apply(zcfg, cfg.listen, cfg.connect, cfg.sec)
    if security.uses_tls(cfg.listen, cfg.connect):
        # Refused handshakes: zenoh logs one line per attempt; ours says each reason once a minute.
        security.ZenohLogDigest(log)
    try:
        session = zenoh.open(zcfg)
    except zenoh.ZError as e:
        raise ServiceError(f"cannot start the router on {', '.join(cfg.listen)}: {e}") from None
    log.info("router %s listening on %s, linking to %s", session.zid(), cfg.listen, cfg.connect or "-")
    token = session.liveliness().declare_token(topics.alive(cfg.site, "router")) if cfg.site else None
    routers_seen: set[str] = set()
    linked = False

    def state() -> dict[str, Any]:
        return {
            "service": "router",
            "running": not runner.stop.is_set(),
            "zid": str(session.zid()),
            "listen": list(cfg.listen),
            "connect": list(cfg.connect),
            "tls": security.uses_tls(cfg.listen, cfg.connect),
            "routers_linked": len(routers_seen),
            "uptime_s": round(runner.elapsed(), 2),
        }

    try:
        while not runner.wait(0.2):
            now = {str(z) for z in session.info.routers_zid()}
            if bool(now) != linked:
                linked = bool(now)
                log.info("site link %s (%s)", "up" if linked else "down", ", ".join(sorted(now)) or "-")
            routers_seen |= now
            summary.maybe_write(state)
    finally:
        if token is not None:
            token.undeclare()
        session.close()
    final = state()
    final["running"] = False
    summary.write(final)
    print(f"router: stopped after {final['uptime_s']} s ({runner.signal or 'duration'})", file=sys.stderr)
    return 0
