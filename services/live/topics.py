"""The Zenoh key-expression layout of a TI site, and the one place zenoh configs are built.

One namespace per site, ``ti/<site>/``::

    ti/<site>/capture/<cluster>   CaptureFrame: one cluster's depth + colour of one time step (replay)
    ti/<site>/rig                 queryable, RigInfo: cameras, calibration, initial skeleton (replay)
    ti/<site>/skc/model           ModelPacket: put once per epoch, and a queryable for late joiners (encoder)
    ti/<site>/skc/frame           FramePacket: one per encoded time step (encoder)
    ti/<site>/skc/control         ControlMessage to the site's encoder from its own site's processes
    ti/<site>/skc/control/remote/<other>  ControlMessage from another site (controls.py, security.py)
    ti/<site>/skc/stats           StatsMessage: the encoder's figures, about once a second (encoder)
    ti/<site>/alive/<service>     liveliness token of each running service (router, replay, encoder,
                                  decoder-<watched site>)

Every payload is a :mod:`protocol` packet.  The rig lives beside ``capture/`` rather than under it so
that a subscriber to ``ti/<site>/capture/*`` sees frames only.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from typing import Any

import zenoh

from services.args import parse_endpoint

ROOT = "ti"
SERVICES = ("router", "replay", "encoder", "decoder")

_NAME = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


def check_name(kind: str, name: str) -> str:
    """A site or cluster name must be one plain key chunk (no '/', '*', '$', '?', '#')."""
    if not _NAME.match(name):
        raise ValueError(f"{kind} name {name!r} must be 1-64 characters of A-Z a-z 0-9 _ . -")
    return name


def capture(site: str, cluster: str) -> str:
    return f"{ROOT}/{site}/capture/{cluster}"


def capture_all(site: str) -> str:
    return f"{ROOT}/{site}/capture/*"


def cluster_of(key: str) -> str:
    """The cluster name of a ``ti/<site>/capture/<cluster>`` key."""
    return key.rsplit("/", 1)[-1]


def rig(site: str) -> str:
    return f"{ROOT}/{site}/rig"


def model(site: str) -> str:
    return f"{ROOT}/{site}/skc/model"


def frame(site: str) -> str:
    return f"{ROOT}/{site}/skc/frame"


def control(site: str) -> str:
    return f"{ROOT}/{site}/skc/control"


def control_remote(site: str, sender: str) -> str:
    """Where site `sender`'s processes put ControlMessages for `site`'s encoder (only `sender`'s
    certificate may put there: see security.py)."""
    return f"{ROOT}/{site}/skc/control/remote/{sender}"


def stats(site: str) -> str:
    return f"{ROOT}/{site}/skc/stats"


def alive(site: str, service: str) -> str:
    return f"{ROOT}/{site}/alive/{service}"


def alive_all(site: str) -> str:
    return f"{ROOT}/{site}/alive/**"


RETRY: dict[str, Any] = {"period_init_ms": 200, "period_max_ms": 1000, "period_increase_factor": 2}


def zenoh_config(
    mode: str,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    shm: bool = True,
    shm_pool_bytes: int | None = None,
) -> zenoh.Config:
    """A deterministic zenoh config (see PLATFORM.md).

    ``mode`` is ``router``, ``client`` or ``peer``.  Multicast scouting is off and the scouting delay
    0, so sessions reach exactly the given endpoints at once.  ``connect/retry`` is set as one object
    (setting a single key under it fails).  A client waits for its router forever
    (``connect/timeout_ms: -1``), so services may start before their router; a router retries its
    ``connect`` endpoints (the other site's router) forever, which is the automatic reconnection of
    site links.  ``shm=False`` turns the shared-memory transport off (containers with a small
    /dev/shm).  ``shm_pool_bytes`` sizes the session's pool for large messages (zenoh's default is
    16 MiB: less than one time step of the default rig's raw frames, so without a larger pool they
    are copied through the router's TCP links instead).
    """
    if mode not in ("router", "client", "peer"):
        raise ValueError(f"zenoh mode must be router, client or peer, got {mode!r}")
    for ep in (*listen, *connect):
        parse_endpoint(ep)
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/delay", "0")
    cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    cfg.insert_json5("connect/retry", json.dumps(RETRY))
    if mode == "client":
        cfg.insert_json5("connect/timeout_ms", "-1")
    elif mode == "router" and connect:
        # Keep retrying the other site's router whether it is up at start or comes back later.
        cfg.insert_json5("connect/timeout_ms", "-1")
        cfg.insert_json5("connect/exit_on_failure", "false")
    if not shm:
        cfg.insert_json5("transport/shared_memory/enabled", "false")
    elif shm_pool_bytes is not None:
        if shm_pool_bytes < 1 << 20:
            raise ValueError(f"a shared-memory pool needs at least 1 MiB, got {shm_pool_bytes} bytes")
        cfg.insert_json5("transport/shared_memory/transport_optimization/pool_size", str(int(shm_pool_bytes)))
    return cfg
