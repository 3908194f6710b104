"""Site-to-site security, written once: the zenoh TLS (mTLS) settings and the access-control rules
of a site's router, and the checks of its endpoints and certificate files.

A site's router has two kinds of links:

- its own site's services dial a ``tcp/127.0.0.1:PORT`` (loopback) endpoint, and may do anything;
- other sites' routers link over ``tls/`` with mutual TLS: both ends present a certificate of the
  federation's CA (``skelcomp certs``), and zenoh's ``access_control`` block names what a link
  whose certificate's CN is site P may do (the rules below).  A certificate not of the CA,
  self-signed, expired, or none at all fails the TLS handshake: no link, nothing routed.

What another site P may do at site S's router (``default_permission: deny``; everything not
listed is refused, in both directions):

==========  ============================================  ========================================
flow        messages                                      key expressions
==========  ============================================  ========================================
ingress     put, reply, declare_queryable,                P's own stream: ti/P/skc/{model,frame,
            liveliness_token                              stats}, ti/P/alive/**
ingress     declare_subscriber                            ti/S/skc/{model,frame,stats}
ingress     query                                         ti/S/skc/model
ingress     declare_liveliness_subscriber,                ti/S/alive/**
            liveliness_query
ingress     put                                           ti/S/skc/control/remote/P (its controls),
                                                          ti/S/skc/feedback/P (its decoders' reports)
ingress     declare_subscriber                            ti/P/skc/control/remote/*,
                                                          ti/P/skc/feedback/* (P's encoder's inbound)
egress      the mirror image: S's stream and tokens to P, S's subscriptions, queries,
            controls (ti/P/skc/control/remote/S) and feedback (ti/P/skc/feedback/S) towards P
==========  ============================================  ========================================

So ``ti/S/capture/**`` and ``ti/S/rig`` never cross (a subscription to them is refused at
ingress, and their samples at egress), and P can put nothing on ``ti/S/**`` but its own control
key.  A site's stream is accepted only from the link whose certificate names that site: sites link
directly to each other (a full mesh; two sites: one link), not through a third.
"""

from __future__ import annotations

import ipaddress
import json
import logging
import os
import re
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from services.args import parse_endpoint
from services.errors import UserError
from services.live import topics
from services.live.adapt import feedback_all, feedback_key
from services.tools.certs import SiteFiles, check_site_files

log = logging.getLogger("skelcomp.security")

INSECURE_WARNING = (
    "--insecure: site links are plain TCP: no authentication, no encryption, no access control "
    "(anyone who reaches this router can read the site's raw camera frames)"
)

ALL_MESSAGES = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "liveliness_query",
    "declare_liveliness_subscriber",
]

STREAM = ("model", "frame", "stats")


@dataclass(frozen=True)
class Security:
    """How a router links to other sites: mTLS with `site`'s certificate in `certs` and the rules
    for `peers` (the other sites that may link), or ``insecure`` plain TCP."""

    site: str | None = None
    certs: Path = Path("certs")
    peers: tuple[str, ...] = ()
    insecure: bool = False

    def files(self) -> SiteFiles:
        if self.site is None:
            raise UserError("a router with tls/ endpoints needs --site (its certificate's CN)")
        return SiteFiles.of(self.certs, self.site)


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def uses_tls(listen: Sequence[str], connect: Sequence[str]) -> bool:
    return any(parse_endpoint(ep).protocol == "tls" for ep in (*listen, *connect))


def check_endpoints(listen: Sequence[str], connect: Sequence[str], sec: Security) -> None:
    """UserError unless, when secure, every listen endpoint is tls/ or loopback tcp/ and every
    connect endpoint (another site's router) is tls/."""
    if sec.insecure:
        return
    for ep in listen:
        e = parse_endpoint(ep)
        if e.protocol == "tls":
            continue
        if e.protocol != "tcp" or e.host is None or not is_loopback(e.host):
            raise UserError(
                f"listen endpoint {ep}: other sites link over tls/HOST:PORT; plain tcp/ only on "
                "127.0.0.1 for the site's own services (or --insecure)"
            )
    for ep in connect:
        if parse_endpoint(ep).protocol != "tls":
            raise UserError(
                f"connect endpoint {ep}: another site's router is reached over tls/ (or --insecure)"
            )


def tls_block(files: SiteFiles) -> dict[str, Any]:
    """``transport/link/tls``: the CA, this site's certificate and key on both sides, mTLS."""
    return {
        "root_ca_certificate": str(files.ca),
        "listen_certificate": str(files.cert),
        "listen_private_key": str(files.key),
        "connect_certificate": str(files.cert),
        "connect_private_key": str(files.key),
        "enable_mtls": True,
        "verify_name_on_connect": True,
        # A link whose peer certificate expires is closed then, not at its next reconnection.
        "close_link_on_expiration": True,
    }


def _stream(site: str) -> list[str]:
    return [f"ti/{site}/skc/{t}" for t in STREAM]


def _inbound(site: str) -> list[str]:
    """What `site`'s encoder subscribes to from other sites: their controls and their decoders'
    feedback (the subscriptions must reach the other router for their puts to be routed back)."""
    return [topics.control_remote(site, "*"), feedback_all(site)]


def _rule(rid: str, flow: str, messages: list[str], keys: list[str]) -> dict[str, Any]:
    return {"id": rid, "messages": messages, "flows": [flow], "permission": "allow", "key_exprs": keys}


def acl_block(site: str, peers: Sequence[str]) -> dict[str, Any]:
    """``access_control`` of `site`'s router (the table in the module docstring)."""
    rules = [
        _rule("local", "ingress", ALL_MESSAGES, ["**"]),
        _rule("local-out", "egress", ALL_MESSAGES, ["**"]),
    ]
    subjects: list[dict[str, Any]] = [{"id": "local", "link_protocols": ["tcp"]}]
    policies: list[dict[str, Any]] = [{"id": "local", "rules": ["local", "local-out"], "subjects": ["local"]}]
    own_out = ["put", "reply", "declare_queryable", "liveliness_token"]
    for p in peers:
        if p == site:
            continue
        ids = [f"{p}-own", f"{p}-sub", f"{p}-query", f"{p}-alive", f"{p}-control"]
        ids += [f"{p}-out-own", f"{p}-out-sub", f"{p}-out-query", f"{p}-out-alive", f"{p}-out-control"]
        alive_sub = ["declare_liveliness_subscriber", "liveliness_query"]
        rules += [
            _rule(ids[0], "ingress", own_out, [*_stream(p), f"ti/{p}/alive/**"]),
            _rule(ids[1], "ingress", ["declare_subscriber"], [*_stream(site), *_inbound(p)]),
            _rule(ids[2], "ingress", ["query"], [f"ti/{site}/skc/model"]),
            _rule(ids[3], "ingress", alive_sub, [f"ti/{site}/alive/**"]),
            _rule(ids[4], "ingress", ["put"], [topics.control_remote(site, p), feedback_key(p, site)]),
            _rule(ids[5], "egress", own_out, [*_stream(site), f"ti/{site}/alive/**"]),
            _rule(ids[6], "egress", ["declare_subscriber"], [*_stream(p), *_inbound(site)]),
            _rule(ids[7], "egress", ["query"], [f"ti/{p}/skc/model"]),
            _rule(ids[8], "egress", alive_sub, [f"ti/{p}/alive/**"]),
            _rule(ids[9], "egress", ["put"], [topics.control_remote(p, site), feedback_key(site, p)]),
        ]
        subjects.append({"id": f"site-{p}", "cert_common_names": [p], "link_protocols": ["tls"]})
        policies.append({"id": f"site-{p}", "rules": ids, "subjects": [f"site-{p}"]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def apply(cfg: zenoh.Config, listen: Sequence[str], connect: Sequence[str], sec: Security) -> None:
    """Add the TLS and access-control blocks to a router's config when it has tls/ endpoints
    (after checking the endpoints and the certificate files: UserError, one line)."""
    check_endpoints(listen, connect, sec)
    if not uses_tls(listen, connect):
        return
    files = sec.files()
    assert sec.site is not None
    check_site_files(files, sec.site)
    cfg.insert_json5("transport/link/tls", json.dumps(tls_block(files)))
    cfg.insert_json5("access_control", json.dumps(acl_block(sec.site, sec.peers)))


def warn_if_insecure(sec: Security, logger: logging.Logger) -> None:
    if sec.insecure:
        logger.warning(INSECURE_WARNING)


_ANSI = re.compile(r"\x1b\[[0-9;]*m")
# zenoh's (tracing's) lines: "2026-12-17T23:42:41.530179Z  WARN acc-0 ThreadId(05) TARGET: MESSAGE"
_ZENOH_LINE = re.compile(
    r"^\d{4}-\d\d-\d\dT\S+\s+(?P<level>[A-Z]+)\s.*?\s(?P<target>[a-z_0-9]+(?:::[a-z_0-9]+)*):\s(?P<msg>.*)$"
)
# Numbers vary between repeats of one reason (times, counts): the digest's key ignores them.
_NUMBERS = re.compile(r"\d+")


class ZenohLogDigest:
    """zenoh's own warnings (a refused TLS handshake is one, a line per attempt) into our log: each
    distinct reason once per `window_s`, with the count of repeats since.

    zenoh's Rust log writes to file descriptor 1 (stdout), so with ``capture=True`` fd 1 becomes a
    pipe that a thread here reads (Python's ``sys.stdout`` moves to a copy of the original), and
    zenoh's log is turned on at warning level.  zenoh names no peer address in these lines, so the
    digest is per reason (no certificate, unknown issuer, expired...), not per peer.
    """

    def __init__(
        self,
        logger: logging.Logger,
        window_s: float = 60.0,
        clock: Any = time.monotonic,
        capture: bool = True,
    ) -> None:
        self.log, self.window_s, self.clock = logger, window_s, clock
        self.seen: dict[str, tuple[float, int]] = {}  # reason -> (last logged, repeats since)
        self.lines = 0
        self._lock = threading.Lock()
        self._out = sys.stdout
        if capture:
            read_fd, write_fd = os.pipe()
            sys.stdout.flush()
            self._out = sys.stdout = open(os.dup(1), "w", buffering=1)  # noqa: SIM115 (for the process)
            os.dup2(write_fd, 1)
            os.close(write_fd)
            threading.Thread(target=self._pump, args=(read_fd,), daemon=True, name="zenoh-log").start()
            zenoh.init_log_from_env_or("warn")

    def _pump(self, fd: int) -> None:
        with open(fd, encoding="utf-8", errors="replace") as f:
            for line in f:
                self.feed(line.rstrip("\n"))

    def feed(self, line: str) -> None:
        m = _ZENOH_LINE.match(_ANSI.sub("", line))
        if m is None:  # something else written to fd 1: where stdout went
            self._out.write(line + "\n")
            return
        msg = f"{m['target']}: {m['msg']}".replace(". Hint: increase the system open file limit.", "")
        key = _NUMBERS.sub("#", msg)
        now = self.clock()
        with self._lock:
            self.lines += 1
            last = self.seen.get(key)
            if last is not None and now - last[0] < self.window_s:
                self.seen[key] = (last[0], last[1] + 1)
                return
            self.seen[key] = (now, 0)
        more = f" ({last[1]} more in the last {self.window_s:g} s)" if last is not None and last[1] else ""
        self.log.warning("zenoh %s: %s%s", m["level"].lower(), msg, more)
