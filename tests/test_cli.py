"""Bad input to the CLI: one clear line on stderr, a non-zero exit, never a traceback."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import require_cmu


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "services.cli", *args],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


def _assert_clean_error(r: subprocess.CompletedProcess[str], needle: str) -> None:
    assert r.returncode != 0
    assert "Traceback" not in r.stderr
    assert needle in r.stderr, r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("skelcomp")


def test_help_lists_subcommands() -> None:
    r = _run("--help")
    assert r.returncode == 0
    for cmd in ("synth", "inspect", "demo"):
        assert cmd in r.stdout
    r = _run("synth", "--help")
    assert r.returncode == 0 and "--noise" in r.stdout and "--garment" in r.stdout


def test_missing_motion_file(tmp_path: Path) -> None:
    _assert_clean_error(
        _run("synth", "--motion", str(tmp_path / "x.bvh"), "--out", str(tmp_path / "c")), "not found"
    )


def test_not_a_motion_file(tmp_path: Path) -> None:
    p = tmp_path / "x.bvh"
    p.write_text("hello world\n")
    _assert_clean_error(_run("synth", "--motion", str(p), "--out", str(tmp_path / "c")), "not a BVH")


def test_corrupt_bvh(tmp_path: Path) -> None:
    p = tmp_path / "x.bvh"
    p.write_text(require_cmu().read_text()[:5000])  # cut off before MOTION
    _assert_clean_error(_run("synth", "--motion", str(p), "--out", str(tmp_path / "c")), str(p))


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--frames", "0"], "--frames"),
        (["--frames", "many"], "--frames"),
        (["--width", "8"], "--width"),
        (["--noise", "loud"], "--noise"),
        (["--fps", "-3"], "--fps"),
        (["--start", "99999"], "--start"),
        (["--frames", "100000"], "at most"),
    ],
)
def test_impossible_arguments(tmp_path: Path, args: list[str], needle: str) -> None:
    r = _run("synth", "--motion", str(require_cmu()), "--out", str(tmp_path / "c"), *args)
    _assert_clean_error(r, needle)
    assert not (tmp_path / "c").exists()


def test_refuses_to_overwrite_without_force(tmp_path: Path) -> None:
    out = tmp_path / "c"
    out.mkdir()
    (out / "precious.txt").write_text("keep me")
    r = _run("synth", "--motion", str(require_cmu()), "--out", str(out), "--frames", "1", "--force")
    _assert_clean_error(r, "not a capture")
    assert (out / "precious.txt").read_text() == "keep me"


def test_inspect_wrong_path(tmp_path: Path) -> None:
    _assert_clean_error(_run("inspect", str(tmp_path)), "capture.json")


def test_the_live_encoder_tracks_without_denoising_unless_asked(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """Denoising costs the live encoder 5-7 ms a frame (two sites on two cores fell below 15 fps),
    so it is off there by default; `--denoise` turns it on. Offline tracking has it on."""
    from services.cli import main
    from services.live import encoder
    from skelcomp_core.track.config import TrackerConfig

    seen: list[encoder.EncoderConfig] = []

    class Stop(Exception):
        pass

    def fake(cfg, log):  # type: ignore[no-untyped-def]
        seen.append(cfg)
        raise Stop

    monkeypatch.setattr(encoder, "Encoder", fake)
    for flags, want in (([], False), (["--denoise"], True)):
        with pytest.raises(Stop):
            main(["encoder", "--site", "S", *flags])
        assert seen[-1].denoise is want
        assert encoder.live_tracker(seen[-1].denoise).denoise.enabled is want
    assert TrackerConfig().denoise.enabled
