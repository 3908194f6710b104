"""A process of another site (or of nobody) trying things at a site's router: run by
tests/test_security.py as ``python tests/stranger.py '<json plan>'``.

The plan: ``connect`` (an endpoint), optional ``ca``/``cert``/``key`` (its TLS identity; no
``cert``: none), ``subs`` (keys to subscribe and count), ``queries`` (keys to query, replies
counted), ``queryables`` (keys to answer), ``puts`` ([key, hex payload, count]), ``deletes``
(keys), ``settle_s`` and ``wait_s``.  It prints ``ready`` once its declarations are made (or
``refused`` if its session cannot open), then does its puts, deletes and queries, waits and prints
one JSON line of counts.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from typing import Any

import zenoh


def _config(plan: dict[str, Any]) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/delay", "0")
    c.insert_json5("connect/endpoints", json.dumps([plan["connect"]]))
    c.insert_json5("connect/timeout_ms", str(int(plan.get("timeout_ms", 3000))))
    tls: dict[str, Any] = {}
    if plan.get("ca"):
        tls["root_ca_certificate"] = plan["ca"]
    if plan.get("cert"):
        tls |= {"connect_certificate": plan["cert"], "connect_private_key": plan["key"]}
        tls["enable_mtls"] = True
    if tls:
        c.insert_json5("transport/link/tls", json.dumps(tls))
    return c


def main() -> int:
    plan = json.loads(sys.argv[1])
    try:
        session = zenoh.open(_config(plan))
    except zenoh.ZError as e:
        print("refused", flush=True)
        print(json.dumps({"opened": False, "error": str(e)}), flush=True)
        return 0
    lock = threading.Lock()
    got: dict[str, int] = {k: 0 for k in plan.get("subs", [])}
    queried: dict[str, int] = {}
    answered: dict[str, int] = {k: 0 for k in plan.get("queryables", [])}

    def on_sample(key: str) -> Any:
        def cb(_s: zenoh.Sample) -> None:
            with lock:
                got[key] += 1

        return cb

    def on_query(key: str) -> Any:
        def cb(q: zenoh.Query) -> None:
            with lock:
                answered[key] += 1
            q.reply(q.key_expr, b"forged")

        return cb

    decl = [session.declare_subscriber(k, on_sample(k)) for k in got]
    decl += [session.declare_queryable(k, on_query(k)) for k in answered]
    time.sleep(float(plan.get("settle_s", 1.0)))
    print("ready", flush=True)
    for key, payload, n in plan.get("puts", []):
        for _ in range(int(n)):
            session.put(key, bytes.fromhex(payload))
            time.sleep(0.01)
    for key in plan.get("deletes", []):
        session.delete(key)
    for key in plan.get("queries", []):
        replies = session.get(key, timeout=2.0)
        queried[key] = sum(1 for r in replies if r.ok is not None)
    time.sleep(float(plan.get("wait_s", 1.5)))
    with lock:
        out = {"opened": True, "routers": len(list(session.info.routers_zid())), "got": dict(got)}
        out |= {"queried": queried, "answered": dict(answered)}
    print(json.dumps(out), flush=True)
    for d in decl:
        d.undeclare()
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
