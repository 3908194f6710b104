"""Shared fixtures: small synthetic captures, made once per test session."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

BVH_DIR = Path("/usr/share/assimp/models/BVH")
CMU_01_01 = BVH_DIR / "01_01.bvh"

os.environ.setdefault("CI", "true")  # rerun: no analytics banner


def require_cmu() -> Path:
    if not CMU_01_01.exists():
        pytest.skip("CMU BVH clips not installed (apt-get install assimp-testmodels; make test does it)")
    return CMU_01_01


@pytest.fixture(scope="session")
def body():  # type: ignore[no-untyped-def]
    from services.tools.assets import load_body

    return load_body()


@pytest.fixture(scope="session")
def capture_30(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    """The acceptance capture: CMU 01_01, 30 frames, default 10-cluster 640x480 rig, ti noise."""
    from services.tools.synth import SynthConfig, synthesize

    out = tmp_path_factory.mktemp("cap") / "c30"
    cfg = SynthConfig(motion=str(require_cmu()), out=out, frames=30, preview=True)
    return cfg, synthesize(cfg, progress=False)


def given_skeleton(capture: Path) -> tuple[str, str]:
    """`--skeleton PATH` of a synthesized capture's frame-0 skeleton, for a replay: the tests that are
    not about the initialization give the site's skeleton, as a site with one does, rather than have
    the encoder estimate it (a few seconds at every start)."""
    return ("--skeleton", str(capture / "truth" / "initial_skeleton.json"))


def encoder_of(cap, cfg):  # type: ignore[no-untyped-def]
    """A StreamEncoder on a synthesized capture's frame 0 (fused at stride 2) from its truth skeleton."""
    from services.stream import StreamEncoder
    from skelcomp_core.capture import load_initial_skeleton

    dense = cap.fuse(0, stride=2, normals=True)
    return StreamEncoder(load_initial_skeleton(cap.path), dense, raw_bytes_per_frame=1, fps=cap.fps, cfg=cfg)
