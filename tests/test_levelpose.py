"""The compiled pose updates of a tree depth equal the tracker's numpy methods."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from skelcomp_core.camera import FusedCloud
from skelcomp_core.synth.body import initial_skeleton
from skelcomp_core.track import icp
from skelcomp_core.track.articp import Tracker
from skelcomp_core.track.config import TrackerConfig
from skelcomp_core.track.levelpose import align, limit_twist
from tests.conftest import require_cmu


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    out: np.ndarray = v / np.linalg.norm(v)
    return out


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    out: np.ndarray = q * np.sign(np.linalg.det(q))
    return out


def test_align_and_limit_twist_equal_their_numpy_versions() -> None:
    rng = np.random.default_rng(0)
    for _ in range(300):
        a, b = _unit(rng), _unit(rng)
        np.testing.assert_allclose(align(a, b), icp.align(a, b), atol=1e-12)
        R, gain = _rotation(rng), float(rng.choice([0.0, 0.5, 1.0]))
        np.testing.assert_allclose(limit_twist(R, a, gain), icp.limit_twist(R, a, gain), atol=1e-12)
    np.testing.assert_allclose(align(a, -a), icp.align(a, -a), atol=1e-12)  # the half-turn case


@pytest.fixture(scope="module")
def tracker_pair():  # type: ignore[no-untyped-def]
    from services.tools.synth import SynthConfig, build_scene
    from skelcomp_core.synth.body import skin, vertex_normals

    cfg = SynthConfig(motion=str(require_cmu()), out=Path("unused"), frames=2, noise="none")
    scene, _ = build_scene(cfg)
    v = skin(scene.body, scene.motion.rotations[0], scene.motion.joints[0])
    n = vertex_normals(v, scene.body.faces)
    cloud = FusedCloud(v.astype(np.float32), np.full((len(v), 3), 128, np.uint8), np.zeros(len(v), np.uint8),
                       n.astype(np.float32))  # fmt: skip
    skel = initial_skeleton(scene.body, scene.motion, 0)
    return Tracker(skel, cloud), Tracker(skel, cloud, replace(TrackerConfig(), compiled=False))


def test_apply_level_equals_the_numpy_updates(tracker_pair) -> None:  # type: ignore[no-untyped-def]
    """Random updates of each depth's links, some bent past their limits, give the same poses."""
    fast, ref = tracker_pair
    rng = np.random.default_rng(1)
    T0 = fast.poses
    bent = 0
    for trial in range(20):
        Ta, Tb = T0.copy(), T0.copy()
        for lv in fast.levels:
            steps = np.tile(np.eye(4), (len(lv), 1, 1))
            for n, i in enumerate(lv):
                axis = np.cross(T0[i, :3, 2], _unit(rng))
                angle = rng.uniform(0, 2.6 if trial % 2 else 0.3)
                R = icp._axis_angle_matrix(*(axis / np.linalg.norm(axis)), np.sin(angle), np.cos(angle))
                c = Ta[i, :3, 3]
                steps[n, :3, :3] = R @ _rotation(rng) if i == 0 else R
                steps[n, :3, 3] = c - steps[n, :3, :3] @ c + rng.normal(scale=0.01, size=3)
            fast._apply(Ta, lv, steps)
            ref._apply(Tb, lv, steps.copy())
            np.testing.assert_allclose(Ta, Tb, atol=1e-10, err_msg=f"trial {trial}, level {list(lv)}")
        bend = [np.degrees(np.arccos(np.clip(Ta[i, :3, 2] @ Ta[p, :3, 2], -1, 1))) for i, p in
                enumerate(fast.parents) if p >= 0]  # fmt: skip
        bent += int(max(bend) > 149.0)  # a limit was reached
    assert bent > 0
