"""docker/: no Docker engine here, so check what the compose file runs against the real CLI parser."""

from __future__ import annotations

import re
import shlex
import tomllib
from pathlib import Path
from typing import Any

import pytest
import yaml

from services.cli import build_parser

ROOT = Path(__file__).resolve().parent.parent
DOCKER = ROOT / "docker"
SERVICES = {"router", "replay", "encoder", "decoder"}


def _compose() -> dict[str, Any]:
    d = yaml.safe_load((DOCKER / "compose.yaml").read_text())
    assert isinstance(d, dict)
    return d


def _interpolate(s: str) -> str:
    """Compose's ${VAR:-default}, with every VAR unset (the one-machine setup)."""
    return re.sub(r"\$\{[A-Za-z_][A-Za-z0-9_]*:-([^}]*)\}", r"\1", s)


def _command(svc: dict[str, Any]) -> list[str]:
    cmd = svc["command"]
    argv = shlex.split(cmd) if isinstance(cmd, str) else [str(c) for c in cmd]
    return [_interpolate(c) for c in argv]


def _parse(argv: list[str]) -> Any:
    try:
        return build_parser().parse_args(argv)
    except SystemExit as e:  # argparse rejected it: report which command
        raise AssertionError(f"not a valid skelcomp command line: {argv}") from e


def _dockerfile_instructions() -> list[tuple[str, str]]:
    text = (DOCKER / "Dockerfile").read_text().replace("\\\n", " ")
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            word, _, rest = line.partition(" ")
            out.append((word.upper(), rest.strip()))
    return out


def test_every_compose_command_is_a_valid_skelcomp_command_line() -> None:
    services = _compose()["services"]
    kinds: dict[str, set[str]] = {}
    for name, svc in services.items():
        argv = _command(svc)
        assert "$" not in " ".join(argv), f"{name}: a variable without a default: {argv}"
        a = _parse(argv)
        assert callable(a.func), name
        kinds.setdefault(a.command, set()).add(name)
    # Two sites: two routers, and a replay, encoder and decoder per site.
    assert {k: len(v) for k, v in kinds.items() if k in SERVICES} == {
        "router": 2,
        "replay": 2,
        "encoder": 2,
        "decoder": 2,
    }


def test_a_bad_command_would_be_caught() -> None:
    # The check above must be able to fail: a misspelt flag or subcommand is rejected.
    with pytest.raises(AssertionError):
        _parse(["encoder", "--sight", "A"])
    with pytest.raises(AssertionError):
        _parse(["routr", "--listen", "tcp/0.0.0.0:7447"])


def _router_ends(a: Any) -> tuple[int, int]:
    """A compose router's (tls/ port for other sites, loopback tcp/ port for its own services)."""
    tls = [int(ep.rpartition(":")[2]) for ep in a.listen if ep.startswith("tls/")]
    tcp = [ep for ep in a.listen if ep.startswith("tcp/")]
    assert len(tls) == 1 and len(tcp) == 1, a.listen
    assert tcp[0].startswith("tcp/127.0.0.1:"), f"plain TCP only on loopback, got {tcp[0]}"
    return tls[0], int(tcp[0].rpartition(":")[2])


def test_sites_are_wired_router_to_router() -> None:
    services = _compose()["services"]
    parsed = {n: _parse(_command(s)) for n, s in services.items()}
    routers = {n: a for n, a in parsed.items() if a.command == "router"}
    ends = {n: _router_ends(a) for n, a in routers.items()}
    # Exactly one router dials the other, over tls/, by its compose service name and TLS port.
    links = [(n, ep) for n, a in routers.items() for ep in a.connect]
    assert len(links) == 1
    src, ep = links[0]
    assert ep.startswith("tls/")
    host, _, port = ep[4:].rpartition(":")
    assert host in routers and host != src and int(port) == ends[host][0]
    # Every other service is in the network namespace of a router of its own site and dials it on
    # that router's loopback endpoint.
    site_of_router: dict[str, str] = {}
    for n, a in parsed.items():
        if a.command in ("replay", "encoder"):
            host = services[n]["network_mode"].partition(":")[2]
            assert host in routers and a.connect == [f"tcp/127.0.0.1:{ends[host][1]}"], n
            site_of_router.setdefault(host, a.site)
            assert site_of_router[host] == a.site, f"{n} is on {host} with another site's services"
    assert sorted(site_of_router.values()) == ["A", "B"]
    for n, a in parsed.items():
        if a.command == "decoder":
            host = services[n]["network_mode"].partition(":")[2]
            assert a.connect == [f"tcp/127.0.0.1:{ends[host][1]}"], n
            # A site's decoder watches the other site.
            assert a.watch != site_of_router[host] and a.watch in site_of_router.values(), n
            assert a.site == site_of_router[host], n
        if a.command == "router":
            assert a.site == site_of_router[n], n


def test_routers_link_over_mtls_with_the_certs_service() -> None:
    services = _compose()["services"]
    parsed = {n: _parse(_command(s)) for n, s in services.items()}
    routers = {n: a for n, a in parsed.items() if a.command == "router"}
    (certs_name,) = [n for n, a in parsed.items() if a.command == "certs"]
    made = dict(parsed[certs_name].sites)  # site -> SANs
    certs_vol = next(v.split(":") for v in services[certs_name]["volumes"])
    for n, a in routers.items():
        svc = services[n]
        assert not a.insecure, n
        # The certificate directory is the certs service's volume, read-only.
        mount = [v.split(":") for v in svc["volumes"] if v.split(":")[0] == certs_vol[0]]
        assert mount == [[certs_vol[0], str(a.certs), "ro"]], n
        assert svc["depends_on"][certs_name]["condition"] == "service_completed_successfully", n
        assert a.site in made and set(a.peer) == set(made) - {a.site}, n
        # Only the TLS port is published.
        tls_port, _ = _router_ends(a)
        assert [p.rpartition(":")[2] for p in svc["ports"]] == [str(tls_port)], n
        for ep in a.connect:  # the dialled router's certificate names the name it is dialled by
            host = ep[4:].rpartition(":")[0]
            assert host in made[routers[host].site], (n, ep)


def test_shared_memory_and_volumes() -> None:
    services = _compose()["services"]
    for name, svc in services.items():
        if _parse(_command(svc)).command not in SERVICES:
            continue  # no Zenoh session (the one-shot capture synthesis)
        ipc = svc.get("ipc", "")
        if ipc.startswith("service:"):
            owner = services[ipc.partition(":")[2]]
            assert owner.get("ipc") == "shareable", name
            svc = owner
        size = str(svc.get("shm_size", ""))
        m = re.fullmatch(r"(\d+)\s*([kmg])b?", size.lower())
        assert m, f"{name}: no shm_size for Zenoh's shared memory"
        mib = int(m.group(1)) * {"k": 1 / 1024, "m": 1, "g": 1024}[m.group(2)]
        assert mib >= 256, f"{name}: shm_size {size} is too small for 4 Zenoh pools and raw frames"
    # Replays read captures from a mounted volume; decoders write their .rrd into one.
    for name, svc in services.items():
        a = _parse(_command(svc))
        mounts = [v.split(":")[1] for v in svc.get("volumes", [])]
        if a.command == "replay":
            assert any(str(a.capture).startswith(m + "/") for m in mounts), name
        if a.command == "decoder":
            assert a.rerun.startswith("save:"), name
            assert any(a.rerun[5:].startswith(m + "/") for m in mounts), name
        for dep in svc.get("depends_on", {}):
            assert dep in services, f"{name} depends on unknown service {dep}"
    for vol in {v.split(":")[0] for s in services.values() for v in s.get("volumes", [])}:
        assert vol in _compose()["volumes"]


def test_dockerfile_builds_what_compose_runs() -> None:
    ins = _dockerfile_instructions()
    assert ins[0] == ("FROM", "python:3.11-slim")
    build = _compose()["services"]["router-a"]["build"]
    assert (DOCKER / build["context"] / build["dockerfile"]).resolve() == (DOCKER / "Dockerfile").resolve()
    # Everything it copies exists in the build context (the repository root).
    for word, rest in ins:
        if word == "COPY":
            for src in rest.split()[:-1]:
                assert (ROOT / src).exists(), src
    # The same apt packages as scripts/setup.sh.
    setup = (ROOT / "scripts" / "setup.sh").read_text()
    wanted = set(re.findall(r"need_apt\+=\(([^)]*)\)", setup))
    run = " ".join(rest for word, rest in ins if word == "RUN")
    assert wanted and all(pkg in run for pkg in wanted)
    # The entrypoint is the project's console script, which points at a real function.
    entry = next(rest for word, rest in ins if word == "ENTRYPOINT")
    assert entry.startswith("[")
    exe = yaml.safe_load(entry)[0]
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert exe in scripts
    module, _, func = scripts[exe].partition(":")
    mod = __import__(module, fromlist=[func])
    assert callable(getattr(mod, func))
    assert "pip install" in run and "'.[pose]'" in run.split("pip install", 1)[1].split()
    # The pose model of `skelcomp init`, as setup.sh installs it (the same pinned wheel, no deps).
    pose = "--no-deps 'mediapipe==0.10.14'"
    assert pose in run and pose in setup
    # The kernels are compiled at build time, into the image's SKELCOMP_CACHE, as setup.sh does:
    # no container compiles them on its live path.
    assert "skelcomp kernels" in run and "skelcomp kernels" in setup
    env = " ".join(rest for word, rest in ins if word == "ENV")
    assert "SKELCOMP_CACHE=" in env
