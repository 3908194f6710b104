"""Site links under mTLS and access control, tested from outside.

Real routers (``skelcomp router`` processes) on free 127.0.0.1 ports; another site, a third site
and strangers are separate processes (``tests/stranger.py``) holding the certificate each test
gives them.  Every refusal is checked beside something the same link may do and does, so a test
fails if the rule is removed, not only if the link is down.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from protocol import ControlMessage, decode, encode
from services.live import controls, topics
from services.live.security import acl_block
from services.sites.site import free_port, wait_for_port
from services.tools import certs
from tests import test_live
from tests.conftest import given_skeleton

ROOT = Path(__file__).resolve().parents[1]
STRANGER = Path(__file__).with_name("stranger.py")
live_capture = test_live.live_capture  # the small capture (a module fixture), for the encoder test


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "services.cli", *args]


# --------------------------------------------------------------------------------------------------
# Credentials
# --------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def fed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A federation of sites A, B and C, plus the certificates the CA never signed for B."""
    d = tmp_path_factory.mktemp("certs")
    certs.create_federation(d, [(n, ["127.0.0.1"]) for n in "ABC"])
    # Another CA's certificate for B.
    other = d / "other-ca"
    certs.create_federation(other, [("B", ["127.0.0.1"])])
    # A self-signed certificate for B: issuer = subject, signed by its own key.
    self_cert, self_key = certs.make_ca(cn="B")
    leaf = certs.sign(certs.make_request("B", ["127.0.0.1"], self_key), self_cert, self_key)
    (d / "self").mkdir()
    certs.write_private(d / "self" / "B.pem", certs.pem_cert(leaf), False)
    certs.write_private(d / "self" / "B.key", certs.pem_key(self_key), False)
    # Our CA's certificate for B, expired yesterday.
    key = certs.new_key()
    ca_cert, ca_key = certs.read_cert(d / "ca.pem"), certs.read_key(d / "ca.key")
    now = dt.datetime.now(dt.UTC)
    old = certs.sign(
        certs.make_request("B", ["127.0.0.1"], key),
        ca_cert,
        ca_key,
        now=now - dt.timedelta(days=10),
        not_after=now - dt.timedelta(days=1),
    )
    (d / "expired").mkdir()
    certs.write_private(d / "expired" / "B.pem", certs.pem_cert(old), False)
    certs.write_private(d / "expired" / "B.key", certs.pem_key(key), False)
    return d


def test_certs_cli_makes_0600_files_and_refuses_to_overwrite(tmp_path: Path) -> None:
    d = tmp_path / "c"
    r = subprocess.run(_cli("certs", "ca", "--dir", str(d)), capture_output=True, text=True, check=False)
    assert r.returncode == 0, r.stderr
    r = subprocess.run(
        _cli("certs", "site", "A", "--dir", str(d), "--san", "127.0.0.1", "--san", "host.example"),
        capture_output=True,
        text=True,
        check=False,
    )
    assert r.returncode == 0, r.stderr
    for f in ("ca.pem", "ca.key", "A.pem", "A.key"):
        assert (d / f).stat().st_mode & 0o777 == 0o600, f
    cert = certs.read_cert(d / "A.pem")
    assert certs.site_of(cert.subject) == "A"
    sans = cert.extensions.get_extension_for_class(certs.x509.SubjectAlternativeName).value
    assert {str(v) for v in sans.get_values_for_type(certs.x509.IPAddress)} == {"127.0.0.1"}
    assert set(sans.get_values_for_type(certs.x509.DNSName)) == {"host.example", "A"}
    certs.check_site_files(certs.SiteFiles.of(d, "A"), "A")
    before = (d / "A.key").read_bytes()
    r = subprocess.run(
        _cli("certs", "site", "A", "--dir", str(d)), capture_output=True, text=True, check=False
    )
    assert r.returncode == 2 and "exists (use --force" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert (d / "A.key").read_bytes() == before
    r = subprocess.run(
        _cli("certs", "site", "A", "--dir", str(d), "--force"), capture_output=True, text=True, check=False
    )
    assert r.returncode == 0 and (d / "A.key").read_bytes() != before


def test_a_site_key_never_leaves_it_request_and_sign(tmp_path: Path) -> None:
    ca_dir, site_dir = tmp_path / "ca", tmp_path / "site-b"
    certs.create_ca(ca_dir)
    csr = certs.create_request(site_dir, "B", ["192.0.2.20"])
    # Only the request travels to the CA; the certificate (and ca.pem) travel back.
    out = certs.sign_request(csr, ca_dir, tmp_path / "carried" / "B.pem")
    (site_dir / "B.pem").write_bytes(out.read_bytes())
    (site_dir / "ca.pem").write_bytes((ca_dir / "ca.pem").read_bytes())
    certs.check_site_files(certs.SiteFiles.of(site_dir, "B"), "B")
    assert not (ca_dir / "B.key").exists()


# --------------------------------------------------------------------------------------------------
# Misconfiguration: one line, exit 2
# --------------------------------------------------------------------------------------------------


def _bad_dirs(fed: Path, tmp: Path) -> dict[str, tuple[Path, str]]:
    """A certificate directory broken one way each, for site A -> (dir, expected text)."""
    out: dict[str, tuple[Path, str]] = {}

    def copy(name: str, files: dict[str, Path]) -> Path:
        d = tmp / name
        d.mkdir()
        for dst, src in files.items():
            (d / dst).write_bytes(src.read_bytes())
        return d

    out["missing key"] = (copy("nokey", {"ca.pem": fed / "ca.pem", "A.pem": fed / "A.pem"}), "not found")
    out["cert not matching key"] = (
        copy("mismatch", {"ca.pem": fed / "ca.pem", "A.pem": fed / "A.pem", "A.key": fed / "B.key"}),
        "does not match",
    )
    out["CN differs from the name"] = (
        copy("cn", {"ca.pem": fed / "ca.pem", "A.pem": fed / "B.pem", "A.key": fed / "B.key"}),
        "names site 'B'",
    )
    out["another CA"] = (
        copy("ca", {"ca.pem": fed / "other-ca" / "ca.pem", "A.pem": fed / "A.pem", "A.key": fed / "A.key"}),
        "not signed by the CA",
    )
    return out


@pytest.mark.parametrize(
    "case", ["missing key", "cert not matching key", "CN differs from the name", "another CA"]
)
def test_router_and_site_misconfiguration_exit_2_with_one_line(fed: Path, tmp_path: Path, case: str) -> None:
    d, needle = _bad_dirs(fed, tmp_path)[case]
    port = free_port()
    cmds = [
        ["router", "--listen", f"tls/127.0.0.1:{port}", "--site", "A", "--certs", str(d), "--duration", "5"],
        # The site checks before it starts anything.
        *(
            [
                "site", "--name", "A", "--capture", str(tmp_path), "--listen", f"tls/127.0.0.1:{port}",
                "--watch", "B", "--certs", str(d), "--duration", "5",
            ],
        ),
    ]  # fmt: skip
    for cmd in cmds:
        r = subprocess.run(_cli(*cmd), capture_output=True, text=True, timeout=60, check=False, cwd=ROOT)
        assert r.returncode == 2, (cmd[0], r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and needle in lines[0] and lines[0].startswith("skelcomp"), (cmd[0], r.stderr)


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--listen", "tcp/0.0.0.0:{p}"], "only on 127.0.0.1"),
        (["--listen", "tcp/127.0.0.1:{p}", "--connect", "tcp/127.0.0.1:{q}"], "over tls/"),
    ],
)
def test_plain_tcp_to_other_sites_needs_insecure(args: list[str], needle: str) -> None:
    p, q = free_port(), free_port()
    argv = ["router", *(a.format(p=p, q=q) for a in args), "--duration", "1"]
    r = subprocess.run(_cli(*argv), capture_output=True, text=True, timeout=60, check=False, cwd=ROOT)
    assert r.returncode == 2 and needle in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    r = subprocess.run(_cli(*argv, "--insecure"), capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode == 0, r.stderr
    assert "WARNING --insecure: site links are plain TCP" in r.stderr


# --------------------------------------------------------------------------------------------------
# Controls at the encoder (the service's part of the rules)
# --------------------------------------------------------------------------------------------------


def _ctl(command: str, value: float | bool | None, site: str = "A") -> bytes:
    return encode(ControlMessage(command, value, site))


def test_control_gate_refuses_set_live_from_another_site_only() -> None:
    gate = controls.ControlGate("A", clock=lambda: 0.0)
    for sender in ("B", controls.LOCAL):
        gate.offer(sender, _ctl("set_live", False))
        gate.offer(sender, _ctl("set_residual_level", 20.0))
        gate.offer(sender, _ctl("request_model", None))
    got = [(m.command, m.value) for m in map(decode, gate.drain()) if isinstance(m, ControlMessage)]
    assert got == [
        ("set_residual_level", 20.0),
        ("request_model", None),
        ("set_live", False),
        ("set_residual_level", 20.0),
        ("request_model", None),
    ]
    s = gate.summary()
    assert s["controls_refused"] == 1 and s["controls_accepted"] == 5 and s["controls_by_site"] == {"B": 2}


def test_control_gate_rate_limits_each_sender_and_counts_drops() -> None:
    t = [0.0]
    gate = controls.ControlGate("A", rate_per_s=10.0, burst=20.0, clock=lambda: t[0])
    admitted = sum(gate.offer("B", _ctl("request_model", None)) for _ in range(1000))
    assert admitted == 20  # the burst
    assert gate.offer(controls.LOCAL, _ctl("request_model", None))  # another sender's own bucket
    t[0] = 1.0  # a second later: 10 more
    assert sum(gate.offer("B", _ctl("request_model", None)) for _ in range(100)) == 10
    assert gate.summary()["controls_dropped"] == 980 + 90
    assert len(list(gate.drain())) <= 64  # the queue is bounded too


def test_zenoh_log_digest_says_each_reason_once_a_minute(capsys: pytest.CaptureFixture[str]) -> None:
    import logging

    from services.live.security import ZenohLogDigest

    t = [0.0]
    records: list[str] = []

    class Keep(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            records.append(record.getMessage())

    log = logging.getLogger("test.digest")
    log.addHandler(Keep())
    d = ZenohLogDigest(log, clock=lambda: t[0], capture=False)
    line = (
        "\x1b[2m2026-12-17T23:42:51.035289Z\x1b[0m \x1b[33m WARN\x1b[0m acc-0 ThreadId(05) "
        "\x1b[2mzenoh_link_tls::unicast\x1b[0m\x1b[2m:\x1b[0m invalid peer certificate: UnknownIssuer. "
        "Hint: increase the system open file limit."
    )
    for _ in range(50):
        d.feed(line)
    t[0] = 61.0
    d.feed(line)
    d.feed("our own line")
    assert d.lines == 51
    assert records == [
        "zenoh warn: zenoh_link_tls::unicast: invalid peer certificate: UnknownIssuer",
        "zenoh warn: zenoh_link_tls::unicast: invalid peer certificate: UnknownIssuer"
        " (49 more in the last 60 s)",
    ]
    assert capsys.readouterr().out == "our own line\n"


def test_acl_names_each_peer_and_nothing_for_unknown_sites() -> None:
    acl = acl_block("A", ["B", "C", "A"])
    assert acl["default_permission"] == "deny" and acl["enabled"]
    assert [s["id"] for s in acl["subjects"]] == ["local", "site-B", "site-C"]
    keys = {k for r in acl["rules"] if r["id"].startswith("B-") for k in r["key_exprs"]}
    assert not any("capture" in k or k.endswith("/rig") for k in keys)
    assert "ti/A/skc/control/remote/B" in keys and "ti/A/skc/control" not in keys


# --------------------------------------------------------------------------------------------------
# Real routers and strangers
# --------------------------------------------------------------------------------------------------


class Router:
    def __init__(self, name: str, argv: list[str], local: int, workdir: Path) -> None:
        self.name, self.local = name, local
        self.log = workdir / f"router-{name}.log"
        with self.log.open("wb") as log:
            self.proc = subprocess.Popen(
                _cli("router", *argv),
                cwd=ROOT,
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        if not wait_for_port("127.0.0.1", local, 20.0, lambda: self.proc.poll() is None):
            raise AssertionError(f"router {name} did not start: {self.log.read_text()}")

    def stop(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()


def start_router(name: str, fed: Path, workdir: Path, connect: str | None = None) -> tuple[Router, str]:
    """Site `name`'s router: (it, its tls/ endpoint). Peers: the other two of A, B, C."""
    tls, local = free_port(), free_port()
    argv = ["--listen", f"tls/127.0.0.1:{tls}", "--listen", f"tcp/127.0.0.1:{local}", "--site", name]
    argv += ["--certs", str(fed)]
    for p in "ABC":
        if p != name:
            argv += ["--peer", p]
    if connect:
        argv += ["--connect", connect]
    return Router(name, argv, local, workdir), f"tls/127.0.0.1:{tls}"


def local_client(port: int) -> zenoh.Session:
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    c.insert_json5("transport/shared_memory/enabled", "false")
    return zenoh.open(c)


class Stranger:
    """tests/stranger.py with a plan, as its own process."""

    def __init__(self, plan: dict[str, Any]) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, str(STRANGER), json.dumps(plan)],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        assert self.proc.stdout is not None
        self.first = self.proc.stdout.readline().strip()
        if self.first not in ("ready", "refused"):
            self.proc.kill()
            raise AssertionError(
                f"stranger: {self.first!r} {self.proc.stderr.read() if self.proc.stderr else ''}"
            )

    def result(self) -> dict[str, Any]:
        # Read through the same buffered stream as the first line (communicate() would skip what
        # readline() buffered); the stranger writes little to stderr, so neither pipe fills.
        assert self.proc.stdout is not None and self.proc.stderr is not None
        with self.proc.stdout, self.proc.stderr:
            out = self.proc.stdout.read()
            err = self.proc.stderr.read()
        assert self.proc.wait(60) == 0, err
        r: dict[str, Any] = json.loads(out.strip().splitlines()[-1])
        return r


def identity(fed: Path, site: str, where: str = "") -> dict[str, str]:
    d = fed / where if where else fed
    return {"ca": str(fed / "ca.pem"), "cert": str(d / f"{site}.pem"), "key": str(d / f"{site}.key")}


def pump(session: zenoh.Session, puts: dict[str, bytes], seconds: float) -> None:
    """A's services at work: each key put about 20 times a second."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        for k, v in puts.items():
            session.put(k, v)
        time.sleep(0.05)


@pytest.fixture
def routers(tmp_path: Path) -> Iterator[list[Router]]:
    started: list[Router] = []
    yield started
    for r in started:
        r.stop()


# A well-formed FramePacket (the golden file): the forgery a decoder would accept.
FORGED_FRAME = (Path(__file__).with_name("golden") / "frame.bin").read_bytes()


@pytest.mark.slow
def test_raw_capture_and_rig_never_reach_another_site(
    fed: Path, tmp_path: Path, routers: list[Router]
) -> None:
    ra, tls_a = start_router("A", fed, tmp_path)
    routers.append(ra)
    a = local_client(ra.local)
    try:
        rig_q = a.declare_queryable(topics.rig("A"), lambda q: q.reply(q.key_expr, b"rig"))
        model_q = a.declare_queryable(topics.model("A"), lambda q: q.reply(q.key_expr, b"model"))
        plan = {
            "connect": tls_a,
            **identity(fed, "B"),
            "subs": [
                "ti/A/capture/**",
                topics.rig("A"),
                topics.frame("A"),
                topics.stats("A"),
                topics.model("A"),
            ],
            "queries": [topics.rig("A"), topics.model("A"), "ti/A/**"],
            "wait_s": 2.0,
        }
        b = Stranger(plan)
        assert b.first == "ready"
        stream = {topics.frame("A"): b"f", topics.stats("A"): b"s", topics.model("A"): b"m"}
        pump(a, {topics.capture("A", "c00"): b"raw", **stream}, 2.5)
        r = b.result()
        rig_q.undeclare()
        model_q.undeclare()
    finally:
        a.close()
    # The compressed stream and the model reach B ...
    assert all(r["got"][k] >= 10 for k in stream), r
    assert r["queried"][topics.model("A")] == 1, r
    # ... raw frames and the rig never do, by subscription or by query.
    assert r["got"]["ti/A/capture/**"] == 0 and r["got"][topics.rig("A")] == 0, r
    assert r["queried"][topics.rig("A")] == 0, r
    assert r["queried"]["ti/A/**"] == 0, r  # a wildcard query is refused whole


@pytest.mark.slow
def test_another_site_cannot_forge_delete_or_answer_for_A(
    fed: Path, tmp_path: Path, routers: list[Router]
) -> None:
    ra, tls_a = start_router("A", fed, tmp_path)
    routers.append(ra)
    rc, _ = start_router("C", fed, tmp_path, connect=tls_a)  # a third site, linked to A
    routers.append(rc)
    a, c = local_client(ra.local), local_client(rc.local)
    seen: dict[str, list[bytes]] = {"a": [], "c": [], "a-b": []}
    try:
        subs = [
            a.declare_subscriber("ti/A/**", lambda s: seen["a"].append(s.payload.to_bytes())),
            c.declare_subscriber(topics.frame("A"), lambda s: seen["c"].append(s.payload.to_bytes())),
            a.declare_subscriber(topics.frame("B"), lambda s: seen["a-b"].append(s.payload.to_bytes())),
        ]
        # C sees A's real frames: the A-C link carries A's stream.
        deadline = time.monotonic() + 20
        while not seen["c"] and time.monotonic() < deadline:
            a.put(topics.frame("A"), b"real")
            time.sleep(0.1)
        assert seen["c"], "A's stream never reached site C"
        seen["a"].clear()
        seen["c"].clear()
        forged = FORGED_FRAME.hex()
        plan = {
            "connect": tls_a,
            **identity(fed, "B"),
            "queryables": [topics.model("A"), topics.rig("A")],
            "puts": [
                [topics.frame("A"), forged, 20],
                [topics.model("A"), forged, 5],
                [topics.control("A"), forged, 5],
                [topics.capture("A", "c00"), forged, 5],
                [topics.frame("B"), "62", 20],  # B's own stream: allowed
            ],
            "deletes": [topics.frame("A"), topics.model("A")],
            "wait_s": 1.5,
        }
        b = Stranger(plan)
        r = b.result()
        # What A's own services get when they ask for A's model and rig: never B's answer.
        replies = [x.ok.payload.to_bytes() for x in a.get("ti/A/**", timeout=2.0) if x.ok is not None]
        for s in subs:
            s.undeclare()
    finally:
        a.close()
        c.close()
    assert r["opened"] and r["answered"] == {topics.model("A"): 0, topics.rig("A"): 0}, r
    assert len(seen["a-b"]) >= 10, "B's own stream must still reach A (the link works)"
    assert seen["a"] == [], "a put or delete from B's certificate reached a subscriber at A"
    assert seen["c"] == [], "a forged frame from B's certificate reached site C through A"
    assert b"forged" not in replies


@pytest.mark.slow
def test_another_site_may_send_only_its_own_controls(
    fed: Path, tmp_path: Path, routers: list[Router]
) -> None:
    ra, tls_a = start_router("A", fed, tmp_path)
    routers.append(ra)
    a = local_client(ra.local)
    got: dict[str, int] = {}

    def count(s: zenoh.Sample) -> None:
        got[str(s.key_expr)] = got.get(str(s.key_expr), 0) + 1

    try:
        subs = [a.declare_subscriber(topics.control("A"), count)]
        subs.append(a.declare_subscriber(controls.remote_all("A"), count))
        msg = _ctl("set_residual_level", 10.0).hex()
        plan = {
            "connect": tls_a,
            **identity(fed, "B"),
            "puts": [
                [topics.control_remote("A", "B"), msg, 5],  # its own key: allowed
                [topics.control_remote("A", "C"), msg, 5],  # posing as site C
                [topics.control("A"), msg, 5],  # A's own processes' key
            ],
        }
        r = Stranger(plan).result()
        for s in subs:
            s.undeclare()
    finally:
        a.close()
    assert r["opened"]
    assert got == {topics.control_remote("A", "B"): 5}, got


@pytest.mark.slow
@pytest.mark.parametrize("who", ["no certificate", "self-signed", "another CA", "expired"])
def test_refused_identities_get_no_link(fed: Path, tmp_path: Path, routers: list[Router], who: str) -> None:
    ra, tls_a = start_router("A", fed, tmp_path)
    routers.append(ra)
    ids = {
        "no certificate": {"ca": str(fed / "ca.pem")},
        "self-signed": identity(fed, "B", "self"),
        "another CA": identity(fed, "B", "other-ca"),
        "expired": identity(fed, "B", "expired"),
    }
    a = local_client(ra.local)
    try:
        # The same plan with B's valid certificate gets the stream: only the identity differs.
        base = {"connect": tls_a, "subs": [topics.frame("A")], "wait_s": 3.0, "timeout_ms": 3000}
        bad = Stranger({**base, **ids[who]})  # refused at open (3 s), or ready
        good = Stranger({**base, **identity(fed, "B")})
        pump(a, {topics.frame("A"): b"f"}, 2.0)
        g, r = good.result(), bad.result()
    finally:
        a.close()
    assert g["opened"] and g["got"][topics.frame("A")] >= 10, g
    assert not r["opened"] or (r["routers"] == 0 and r["got"][topics.frame("A")] == 0), r
    # The refused peer retried for 3 s (a handshake every 200 ms or so): zenoh's line per attempt
    # is said once (a minute), not per attempt.
    ra.stop()
    lines = ra.log.read_text().strip().splitlines()
    assert not any("ThreadId" in x for x in lines), lines  # none of zenoh's own lines
    reasons = [x for x in lines if "WARNING zenoh warn: zenoh_link_tls" in x]
    assert 1 <= len(reasons) <= 2 and len(lines) <= 5, lines  # a reason once (two: one changed)
    assert lines[-1].startswith("router: stopped"), lines  # our own stderr still reaches the log


@pytest.mark.slow
def test_encoder_obeys_another_sites_viewer_controls_but_not_set_live_and_rate_limits(
    fed: Path, tmp_path: Path, routers: list[Router], live_capture: Path
) -> None:
    ra, tls_a = start_router("A", fed, tmp_path)
    routers.append(ra)
    local = f"tcp/127.0.0.1:{ra.local}"
    summary = tmp_path / "encoder.json"
    procs = []
    for argv in (
        ["encoder", "--site", "A", "--connect", local, "--input-stride", "2", "--summary", str(summary)],
        [
            "replay",
            str(live_capture),
            *given_skeleton(live_capture),
            "--site",
            "A",
            "--connect",
            local,
            "--loop",
        ],
    ):
        with (tmp_path / f"{argv[0]}.log").open("wb") as log:
            procs.append(
                subprocess.Popen(
                    _cli(*argv), cwd=ROOT, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                    start_new_session=True,
                )
            )  # fmt: skip
    a = local_client(ra.local)

    def enc() -> dict[str, Any]:
        try:
            d: dict[str, Any] = json.loads(summary.read_text())
        except (OSError, ValueError):
            return {}
        return d

    def wait(what: str, cond: Any, timeout_s: float = 90.0) -> None:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if cond():
                return
            assert all(p.poll() is None for p in procs), (tmp_path / "encoder.log").read_text()[-2000:]
            time.sleep(0.3)
        raise AssertionError(f"timed out waiting for {what}: {enc()}")

    try:
        wait("frames encoded", lambda: (enc().get("frames_encoded") or 0) >= 2)
        pause, level = _ctl("set_live", False).hex(), _ctl("set_residual_level", 37.0).hex()
        flood = _ctl("request_model", None).hex()
        # B's viewer: set_live refused, the level obeyed; then a flood of 300 controls.
        Stranger(
            {"connect": tls_a, **identity(fed, "B"), "puts": [[topics.control_remote("A", "B"), pause, 3]]}
        ).result()
        Stranger(
            {"connect": tls_a, **identity(fed, "B"), "puts": [[topics.control_remote("A", "B"), level, 1]]}
        ).result()
        wait("the level from B", lambda: enc().get("residual_level") == 37.0)
        assert enc()["live"] is True and enc()["controls_refused"] == 3
        plan = {
            "connect": tls_a,
            **identity(fed, "B"),
            "puts": [[topics.control_remote("A", "B"), flood, 300]],
        }
        Stranger(plan).result()
        wait("dropped controls counted", lambda: (enc().get("controls_dropped") or 0) > 0)
        # The same set_live from A's own processes is obeyed: the refusal is about the sender.
        a.put(topics.control("A"), _ctl("set_live", False))
        wait("paused by its own site", lambda: enc().get("live") is False)
    finally:
        a.close()
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in procs:
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
    e = enc()
    assert e["controls_by_site"]["B"] >= 2 and e["controls_dropped"] >= 200, e
    log = (tmp_path / "encoder.log").read_text()
    # Logged once each (a minute's window), not once per packet.
    assert log.count("refused set_live from site B") == 1, log
    assert log.count("controls from B over") == 1, log
