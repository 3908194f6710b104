"""`skelcomp site` and `skelcomp demo`: real child processes, real routers on loopback, real .rrd files.

Every test checks that nothing it started outlives it: no process whose command line names the
test's temporary directory, no member of a child's process group, and the router ports free again.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from rerun.chunk import RrdReader

from services.sites.site import free_port
from tests.conftest import require_cmu

CMU_01_03 = Path("/usr/share/assimp/models/BVH/01_03.bvh")

# Whole sites of processes on loopback: seconds to tens of seconds a test.
pytestmark = pytest.mark.slow


def _tiny_capture(out: Path, motion: Path) -> Path:
    """A small capture (4 clusters, 320x240, 12 frames) that a 2-core machine tracks in real time."""
    from services.tools.synth import SynthConfig, synthesize

    cfg = SynthConfig(motion=str(motion), out=out, frames=12, clusters=4, width=320, height=240, jobs=1)
    synthesize(cfg, progress=False)
    return out


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A --data folder whose default-a / default-b are tiny captures of the two built-in clips."""
    data = tmp_path_factory.mktemp("data")
    _tiny_capture(data / "default-a", require_cmu())
    _tiny_capture(data / "default-b", CMU_01_03)
    return data


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "services.cli", *args]


def _procs() -> dict[int, tuple[int, int, str]]:
    """pid -> (ppid, pgid, command line) of every process on this machine."""
    out = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2 :].split()
        if fields[0] == "Z":
            continue
        out[int(d.name)] = (int(fields[1]), int(fields[2]), cmd)
    return out


def _descendants(pid: int) -> set[int]:
    procs = _procs()
    found, todo = set(), [pid]
    while todo:
        p = todo.pop()
        kids = {q for q, (pp, _, _) in procs.items() if pp == p}
        todo += list(kids - found)
        found |= kids
    return found


def _leftovers(marker: str, pgids: set[int] = frozenset()) -> list[str]:  # type: ignore[assignment]
    return [
        f"{p}: {cmd}"
        for p, (_, pg, cmd) in _procs().items()
        if p != os.getpid() and (marker in cmd or pg in pgids)
    ]


def _port_free(port: int) -> bool:
    """Nothing listens on the port (closed connections may linger in TIME_WAIT, which is fine)."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _wait(cond, timeout_s: float, what: str) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(0.2)
    raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")


def _assert_one_line_error(r: subprocess.CompletedProcess[str], needle: str) -> None:
    assert r.returncode == 2, r
    assert "Traceback" not in r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("skelcomp") and needle in last, r.stderr


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["site", "--name", "A", "--capture", "x", "--listen", "7447", "--watch", "B"], "tcp/HOST:PORT"),
        (["site", "--name", "A/1", "--capture", "x", "--listen", "tcp/127.0.0.1:1", "--watch", "B"], "site"),
        (
            [
                "site",
                "--name",
                "A",
                "--capture",
                "x",
                "--listen",
                "tcp/127.0.0.1:1",
                "--watch",
                "B",
                "--rerun",
                "x",
            ],
            "save:PATH.rrd",
        ),
        (
            [
                "site",
                "--name",
                "A",
                "--capture",
                "/nonexistent",
                "--listen",
                "tcp/127.0.0.1:1",
                "--watch",
                "B",
            ],
            "not found",
        ),
        (["demo", "--duration", "0"], "must be positive"),
        (["demo", "--rerun", "spawn"], "invalid choice"),
        (["demo", "--keyframe-every", "0"], "--keyframe-every"),
        (["captures", "default-c", "--data", "/nonexistent"], "default-c"),
    ],
)
def test_bad_flags_exit_2_with_one_line(args: list[str], needle: str) -> None:
    r = subprocess.run(_cli(*args), capture_output=True, text=True, timeout=60, check=False)
    _assert_one_line_error(r, needle)


def _decoded(summary: Path) -> int:
    """frames_decoded of a decoder's summary file (0 while it is missing or half written)."""
    try:
        return int(json.loads(summary.read_text()).get("frames_decoded") or 0)
    except (OSError, ValueError):
        return 0


# One long scenario on purpose: a site starts once; the restart and the stop are checked on it.
def test_site_supervises_and_stops_all_children_on_sigterm(tiny_data: Path, tmp_path: Path) -> None:
    port = free_port()
    rrd, summary, wd = tmp_path / "a.rrd", tmp_path / "site.json", tmp_path / "wd"
    # One site watching itself: its decoder rebuilds its own stream, so all four children do real work.
    site = subprocess.Popen(
        _cli(
            "site",
            "--name",
            "A",
            "--capture",
            str(tiny_data / "default-a"),
            "--listen",
            f"tcp/127.0.0.1:{port}",
            "--watch",
            "A",
            "--rerun",
            f"save:{rrd}",
            "--summary",
            str(summary),
            "--workdir",
            str(wd),
            "--grace",
            "10",
        ),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        _wait(lambda: len(_descendants(site.pid)) >= 4, 30, "four children")
        kids = {p: _procs()[p] for p in _descendants(site.pid)}
        names = {
            p: next(s for s in ("router", "replay", "encoder", "decoder") if f"cli {s}" in c)
            for p, (_, _, c) in kids.items()
        }
        assert sorted(names.values()) == ["decoder", "encoder", "replay", "router"]
        # Each child leads its own process group, apart from the site's.
        assert all(pg == p for p, (_, pg, _) in kids.items())
        assert os.getpgid(site.pid) not in {pg for _, pg, _ in kids.values()}
        # The stream flows: the decoder rebuilds frames (its summary says so; the .rrd alone is
        # ~100 KB before the first frame, blueprint and all).
        _wait(lambda: _decoded(wd / "decoder.0.json") > 0, 45, "the decoder to rebuild frames")
        # A child that dies is restarted, the others keep running.
        enc = next(p for p, n in names.items() if n == "encoder")
        os.kill(enc, signal.SIGKILL)
        _wait(
            lambda: any(
                "cli encoder" in c
                for p, (_, _, c) in _procs().items()
                if p != enc and p in _descendants(site.pid)
            ),
            20,
            "the encoder's restart",
        )
        assert all(p in _procs() for p, n in names.items() if n != "encoder")
        # The restarted encoder has its signal handlers once it logs (the Runner comes first).
        restarted_log = wd / "encoder.1.log"
        _wait(lambda: restarted_log.exists() and restarted_log.stat().st_size > 0, 30, "encoder run 2")
        site.send_signal(signal.SIGTERM)
        out, err = site.communicate(timeout=60)
    finally:
        if site.poll() is None:
            site.kill()
            site.wait()
    assert site.returncode == 0, err
    assert "Traceback" not in err
    assert out.startswith("site A (watching A)"), out
    assert _leftovers(str(tmp_path), set(kids)) == []
    _wait(lambda: _port_free(port), 5, "the router port to be free")
    s = json.loads(summary.read_text())
    assert s["site"] == "A" and s["watching"] == "A" and s["error"] is None
    svc = s["services"]
    for name in ("router", "replay", "decoder"):
        assert svc[name]["restarts"] == 0
        assert [r["exit_code"] for r in svc[name]["runs"]] == [0], (name, svc[name])
        assert svc[name]["summary"] is not None, name
    assert svc["encoder"]["restarts"] == 1
    assert [r["exit_code"] for r in svc["encoder"]["runs"]] == [-signal.SIGKILL, 0]
    dec = svc["decoder"]["summary"]
    assert dec["site"] == "A" and dec["frames_decoded"] > 0
    assert rrd.is_file()


def test_demo_json_two_sites(tiny_data: Path, tmp_path: Path) -> None:
    rrd_dir = tmp_path / "rrd"
    r = subprocess.run(
        _cli(
            "demo",
            "--duration",
            "20",  # 10 s was too short once: on a slow host the sites took 10 s to start
            "--json",
            "--data",
            str(tiny_data),
            "--rerun-dir",
            str(rrd_dir),
            "--workdir",
            str(tmp_path / "wd"),
        ),
        capture_output=True,
        text=True,
        timeout=150,
        check=False,
        cwd=tmp_path,
        # This checkout's packages, not whichever the venv has installed (cwd is not the checkout).
        env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])},
    )
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    assert "demo:" in r.stderr  # progress while it runs
    out = json.loads(r.stdout)
    sites = out["sites"]
    assert [(s["site"], s["watching"]) for s in sites] == [("A", "B"), ("B", "A")]
    keys = {
        "site",
        "watching",
        "frames_decoded",
        "fps",
        "mbit_s",
        "ratio",
        "latency_ms_p50",
        "latency_ms_p95",
        "frames_lost",
        "rrd",
        "d1_psnr_db_median",
        "y_psnr_db_median",
    }
    for s in sites:
        assert keys <= set(s), set(s)
        assert s["frames_decoded"] > 0
        assert s["fps"] > 0 and s["mbit_s"] > 0 and s["ratio"] > 1
        assert 0 < s["latency_ms_p50"] <= s["latency_ms_p95"]
        assert s["frames_lost"] >= 0
        assert Path(s["rrd"]).is_file() and Path(s["rrd"]).parent == rrd_dir
        # The recording holds what the site says it decoded: one point cloud per frame, a skeleton.
        summary = str(RrdReader(s["rrd"]).store().summary())
        rows = sum(int(n) for n in re.findall(r"^/world/person rows=(\d+)", summary, re.M))
        assert rows == s["frames_decoded"]
        assert re.search(r"^/world/person .*LineStrips3D:strips.*Points3D:positions", summary, re.M)
    assert sites[0]["rrd"] != sites[1]["rrd"]
    assert _leftovers(str(tmp_path)) == []


def test_children_of_a_killed_site_exit_too(tiny_data: Path, tmp_path: Path) -> None:
    # SIGKILL gives the site no chance to clean up: the kernel's parent-death signal must.
    site = subprocess.Popen(
        _cli(
            "site",
            "--name",
            "A",
            "--capture",
            str(tiny_data / "default-a"),
            "--listen",
            f"tcp/127.0.0.1:{free_port()}",
            "--watch",
            "A",
            "--workdir",
            str(tmp_path / "wd"),
        ),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        _wait(lambda: len(_descendants(site.pid)) >= 4, 30, "four children")
        kids = _descendants(site.pid)
    finally:
        site.kill()
        site.wait()
    _wait(lambda: not (kids & set(_procs())), 30, "the orphaned children to exit")
    assert _leftovers(str(tmp_path), kids) == []


def test_the_view_line_names_the_senders_psnr_only_when_known() -> None:
    from services.sites.site import format_view

    view = {"frames_decoded": 9, "fps": 2.0, "mbit_s": 1.5, "ratio": 160.0, "frames_lost": 0}
    view |= {"latency_ms_p50": 400.0, "latency_ms_p95": 600.0}
    assert "PSNR" not in format_view(view)
    line = format_view(view | {"d1_psnr_db_median": 54.56, "y_psnr_db_median": 24.11})
    assert line.endswith("lost 0; PSNR at the sender D1 54.6 dB, Y 24.1 dB"), line


def test_demo_names_a_site_that_decoded_nothing(tmp_path: Path) -> None:
    """A site that ran without error but decoded no frame (e.g. its services spent the run
    compiling) is reported as an error that names the stream, and the demo exits 1 on it."""
    from services.sites.demo import _site_entry

    summary = tmp_path / "site-A.json"
    summary.write_text(
        json.dumps({"error": None, "services": {"decoder": {"summary": {"frames_decoded": 0}}}})
    )
    e = _site_entry("A", "B", summary, 0, tmp_path / "site-A.log")
    assert e["frames_decoded"] == 0
    assert e["error"] is not None and "no frame of B's stream" in e["error"]
    summary.write_text(
        json.dumps({"error": None, "services": {"decoder": {"summary": {"frames_decoded": 3}}}})
    )
    assert _site_entry("A", "B", summary, 0, tmp_path / "site-A.log")["error"] is None


def test_the_sites_encoder_gets_the_tail_rule_and_keyframes_only_when_asked(tmp_path: Path) -> None:
    from services.live import security
    from services.sites.site import Site, SiteConfig

    def encoder_argv(**kw: object) -> list[str]:
        cfg = SiteConfig(
            name="A",
            capture=tmp_path,
            listen="tcp/127.0.0.1:1",
            watch="B",
            sec=security.Security(site="A", insecure=True),
            workdir=tmp_path / "wd",
            **kw,  # type: ignore[arg-type]
        )
        return Site(cfg, log=lambda _: None).children["encoder"].argv

    assert "--adapt-tail-ms" not in encoder_argv()
    argv = encoder_argv(adapt_tail_ms=180.0)
    assert argv[argv.index("--adapt-tail-ms") + 1] == "180"
    assert "--keyframe-every" not in encoder_argv()  # the encoder's default
    argv = encoder_argv(keyframe_every=15)
    assert argv[argv.index("--keyframe-every") + 1] == "15"
