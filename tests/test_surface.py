"""The noise-free surface of a synthesized capture (`SurfaceReference`, `evaluate --reference surface`)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from tests.conftest import require_cmu


@pytest.fixture(scope="module")
def clean_2(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    """CMU 01_01, 2 frames, default rig, no noise at all."""
    from services.tools.synth import SynthConfig, synthesize

    out = tmp_path_factory.mktemp("clean") / "c2"
    return synthesize(SynthConfig(motion=str(require_cmu()), out=out, frames=2, noise="none"), progress=False)


def _edited(cap_path: Path, tmp: Path, edit) -> Path:  # type: ignore[no-untyped-def]
    """A copy of the capture with its capture.json's source edited in place by `edit(source)`."""
    out = tmp / "edited"
    shutil.copytree(cap_path, out)
    meta = json.loads((out / "capture.json").read_text())
    edit(meta["source"])
    (out / "capture.json").write_text(json.dumps(meta))
    return out


def test_without_noise_the_surface_is_the_capture_itself(clean_2) -> None:  # type: ignore[no-untyped-def]
    from services.tools.synth import SurfaceReference

    s = SurfaceReference(clean_2)
    for i in (0, 1):
        a, b = s.cloud(i, 2), clean_2.fuse(i, stride=2)
        assert np.array_equal(a.points_world, b.points_world) and np.array_equal(a.colors, b.colors)


def test_a_noisy_capture_is_near_its_surface_but_not_on_it(capture_30) -> None:  # type: ignore[no-untyped-def]
    from services.tools.synth import SurfaceReference

    _, cap = capture_30
    s = SurfaceReference(cap)
    for i in (0, 29):
        truth, own = s.cloud(i, 2), cap.fuse(i, stride=2)
        d, _ = cKDTree(truth.points_world).query(own.points_world)
        # ti noise: about 10 mm of depth noise at 2.6-3.4 m and a few mm of calibration error.
        assert 0.002 < float(np.median(d)) < 0.015, float(np.median(d))
        assert len(truth) > len(own)  # the noise model drops pixels (edges, dark texture); truth does not


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        (lambda src: src.clear(), "no synthesis source"),
        (lambda src: src.update(start_frame=src["start_frame"] + 40), "does not render the capture's frame"),
        (lambda src: src.update(motion="/nonexistent/clip.bvh"), "motion file not found"),
        (lambda src: src.update(synth_version=1), "synth version 1"),
    ],
)
def test_a_capture_its_source_does_not_rebuild_is_refused(clean_2, tmp_path: Path, edit, needle: str) -> None:  # type: ignore[no-untyped-def]
    from services.errors import UserError
    from services.tools.synth import SurfaceReference
    from skelcomp_core.capture import Capture

    with pytest.raises(UserError, match=needle):
        SurfaceReference(Capture(_edited(clean_2.path, tmp_path, edit)))


def test_a_different_noise_seed_is_a_different_rig(capture_30, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """The calibration error is drawn from the seed: another seed does not rebuild the rig."""
    from services.errors import UserError
    from services.tools.synth import SurfaceReference
    from skelcomp_core.capture import Capture

    _, cap = capture_30
    edited = _edited(cap.path, tmp_path, lambda src: src.update(seed=src["seed"] + 1))
    with pytest.raises(UserError, match="does not rebuild the capture's rig"):
        SurfaceReference(Capture(edited))


def _evaluate(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "services.cli", "evaluate", *args], capture_output=True, text=True, check=False
    )


def test_evaluate_against_the_surface_scores_the_capture_too(clean_2, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    common = (str(clean_2.path), "--frames", "2", "--methods", "skelcomp-0,draco@11", "--json")
    r = _evaluate(*common, "--reference", "surface")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["reference"].startswith("the noise-free surface")
    # Without noise the capture is its surface: identical, infinite (null) on every metric.
    assert s["capture_own_cloud"] == {"render_psnr_db": None, "d1_psnr_db": None, "y_psnr_db": None}
    base = _evaluate(*common)
    assert base.returncode == 0, base.stderr
    b = json.loads(base.stdout)
    assert "capture_own_cloud" not in b
    # ... so both references score every method the same, and count bits per the same points.
    for e, f in zip(s["methods"], b["methods"], strict=True):
        assert e["name"] == f["name"] and e["bits_per_point"] == f["bits_per_point"]
        assert e["d1_psnr_db"] == pytest.approx(f["d1_psnr_db"], abs=1e-9)
        assert e["render_psnr_db"] == pytest.approx(f["render_psnr_db"], abs=1e-9)


def test_evaluate_surface_of_a_capture_synth_did_not_make_exits_2(clean_2, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    path = _edited(clean_2.path, tmp_path, lambda src: src.clear())
    r = _evaluate(str(path), "--frames", "1", "--methods", "draco@8", "--reference", "surface")
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "no synthesis source (not made by skelcomp synth)" in r.stderr
