"""Tests for skelcomp_core.synth.motion: BVH/DeepMimic parsing, forward kinematics, resampling, validation."""

from __future__ import annotations

import importlib.util
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from skelcomp_core.synth.motion import (
    CANONICAL_NAMES,
    CMU_UNIT_M,
    Motion,
    MotionFormatError,
    parse_bvh,
    parse_deepmimic,
)

BVH_DIR = Path("/usr/share/assimp/models/BVH")
S2 = math.sqrt(0.5)


def _read_or_skip(path: Path) -> str:
    if not path.is_file():
        pytest.skip(f"{path} not installed (apt package assimp-testmodels / CI provides it)")
    return path.read_text()


@pytest.fixture(scope="module")
def cmu_text() -> str:
    return _read_or_skip(BVH_DIR / "01_01.bvh")


@pytest.fixture(scope="module")
def cmu(cmu_text: str) -> Motion:
    return parse_bvh(cmu_text)


# --------------------------------------------------------------------------------------- tiny BVH
def tiny_bvh(
    order: str = "Zrotation Yrotation Xrotation",
    arm_values: str = "90 0 0",
    hand_channels: str = "CHANNELS 3 Zrotation Yrotation Xrotation",
    hand_values: str = "0 0 0",
) -> str:
    """Hips -> Arm -> Hand -> End Site, unit offsets along +x; frame 0 all zero, frame 1 posed."""
    n_hand = len(hand_values.split())
    return f"""HIERARCHY
ROOT Hips
{{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
  JOINT Arm
  {{
    OFFSET 1 0 0
    CHANNELS 3 {order}
    JOINT Hand
    {{
      OFFSET 1 0 0
      {hand_channels}
      End Site
      {{
        OFFSET 1 0 0
      }}
    }}
  }}
}}
MOTION
Frames: 2
Frame Time: 0.5
0 0 0 0 0 0 0 0 0 {" ".join(["0"] * n_hand)}
10 20 30 0 0 0 {arm_values} {hand_values}
"""


def _world(m: Motion) -> dict[str, np.ndarray]:
    pos = m.global_transforms()[..., :3, 3]
    out = {name: pos[:, i] for i, name in enumerate(m.joint_names)}
    out["End"] = np.stack([m.end_site_positions_m()["Hand"][f] / m.unit_m for f in range(m.frame_count)])
    return out


def test_tiny_bvh_structure_and_rest_frame() -> None:
    m = parse_bvh(tiny_bvh(), unit_m=0.01)
    assert m.joint_names == ("Hips", "Arm", "Hand")
    assert m.parents.tolist() == [-1, 0, 1]
    assert m.frame_count == 2 and m.frame_time_s == 0.5 and m.fps == 2.0
    assert m.unit_m == 0.01 and m.up_axis == "y"
    assert m.local_translations is None
    np.testing.assert_array_equal(m.end_sites["Hand"], [1, 0, 0])
    np.testing.assert_array_equal(m.rest_positions(), [[0, 0, 0], [1, 0, 0], [2, 0, 0]])
    w = _world(m)
    np.testing.assert_allclose(w["End"][0], [3, 0, 0], atol=1e-12)
    assert m.is_rest_pose_frame(0) and not m.is_rest_pose_frame(1)
    np.testing.assert_allclose(m.joint_positions_m()[1, 2], [0.11, 0.21, 0.30], atol=1e-12)


def test_tiny_bvh_hand_checked_rotation_about_z() -> None:
    # Frame 1: root translated to (10, 20, 30), Arm rotated +90 deg about Z, so the +x bones turn to +y.
    w = _world(parse_bvh(tiny_bvh()))
    np.testing.assert_allclose(w["Hips"][1], [10, 20, 30], atol=1e-12)
    np.testing.assert_allclose(w["Arm"][1], [11, 20, 30], atol=1e-12)
    np.testing.assert_allclose(w["Hand"][1], [11, 21, 30], atol=1e-12)
    np.testing.assert_allclose(w["End"][1], [11, 22, 30], atol=1e-12)


def test_channel_order_is_honoured() -> None:
    # Same angles (Z = 90, Y = 90, X = 0), two orders.  Hand-computed on the +x bone (1, 0, 0):
    #   ZYX: Rz(90) @ Ry(90) @ x = Rz(90) @ (0, 0, -1) = (0, 0, -1)
    #   XYZ: Rx(0) @ Ry(90) @ Rz(90) @ x = Ry(90) @ (0, 1, 0) = (0, 1, 0)
    zyx = _world(parse_bvh(tiny_bvh("Zrotation Yrotation Xrotation", "90 90 0")))
    xyz = _world(parse_bvh(tiny_bvh("Xrotation Yrotation Zrotation", "0 90 90")))
    np.testing.assert_allclose(zyx["Hand"][1], [11, 20, 29], atol=1e-12)
    np.testing.assert_allclose(zyx["End"][1], [11, 20, 28], atol=1e-12)
    np.testing.assert_allclose(xyz["Hand"][1], [11, 21, 30], atol=1e-12)
    np.testing.assert_allclose(xyz["End"][1], [11, 22, 30], atol=1e-12)


def test_position_channels_on_non_root_joint_and_partial_channels() -> None:
    # Hand carries its own translation (0, 3, 0) in Arm's frame (replacing OFFSET), Arm turned 90 about Z:
    # Hand = Arm + Rz(90) @ (0, 3, 0) = (11, 20, 30) + (-3, 0, 0).  Hand has only a Y rotation channel.
    m = parse_bvh(
        tiny_bvh(hand_channels="CHANNELS 4 Xposition Yposition Zposition Yrotation", hand_values="0 3 0 0")
    )
    assert m.local_translations is not None
    np.testing.assert_array_equal(m.local_translations[0, 2], [0, 0, 0])
    w = _world(m)
    np.testing.assert_allclose(w["Hand"][1], [8, 20, 30], atol=1e-12)
    np.testing.assert_allclose(w["End"][1], [8, 21, 30], atol=1e-12)
    # Resample and slice carry the per-frame translations along.
    assert m.slice(1).local_translations is not None
    half = m.resample(4.0).local_translations
    assert half is not None
    np.testing.assert_allclose(half[1, 2], [0, 1.5, 0])


def test_root_without_position_channels_uses_offset() -> None:
    text = """HIERARCHY
ROOT Body
{
\tOFFSET 5 0 0
\tCHANNELS 1 Yrotation
\tEnd Site
\t{
\t\tOFFSET 0 0 2
\t}
}
MOTION
Frames: 1
Frame Time: 0.0333667
90
"""
    m = parse_bvh(text)
    np.testing.assert_array_equal(m.root_positions, [[5, 0, 0]])
    np.testing.assert_allclose(m.end_site_positions_m()["Body"][0] / m.unit_m, [7, 0, 0], atol=1e-12)
    assert m.frame_time_s == 0.0333667  # 29.97 fps is genuine, not snapped to 30
    assert m.is_rest_pose_frame(0)  # root rotation is ignored


def test_whitespace_crlf_tabs_and_names_with_spaces() -> None:
    base = tiny_bvh()
    messy = "\r\n".join("\t" + ln.replace(" ", " \t ") + "   " for ln in base.splitlines()) + "\r\n\r\n"
    a, b = parse_bvh(base), parse_bvh(messy)
    np.testing.assert_array_equal(a.local_rotations, b.local_rotations)
    np.testing.assert_array_equal(a.root_positions, b.root_positions)
    spaced = parse_bvh(base.replace("JOINT Hand", "JOINT Left Hand"))
    assert spaced.joint_names[2] == "Left Hand"


def test_frame_time_snapping() -> None:
    m = parse_bvh(tiny_bvh().replace("Frame Time: 0.5", "Frame Time: .0083333"))
    assert m.frame_time_s == 1 / 120 and m.fps == 120.0
    m = parse_bvh(tiny_bvh().replace("Frame Time: 0.5", "Frame Time: 0.03"))
    assert m.frame_time_s == 0.03  # too few digits to claim 1/33


def test_unit_guess_picks_closest_convention() -> None:
    # Rest height of the tiny skeleton along y is 0, so give it a vertical chain of 170 units: cm.
    text = tiny_bvh().replace("OFFSET 1 0 0", "OFFSET 0 -85 0", 2)
    assert parse_bvh(text).unit_m == 0.01
    assert parse_bvh(text, unit_m=0.5).unit_m == 0.5
    text_m = tiny_bvh().replace("OFFSET 1 0 0", "OFFSET 0 0.8 0", 2)
    assert parse_bvh(text_m).unit_m == 1.0


# ----------------------------------------------------------------------------------------- real BVH
def _joint_offsets_from_text(text: str) -> dict[str, np.ndarray]:
    """Independent scan: the OFFSET following each ROOT/JOINT line (End Site offsets skipped)."""
    out: dict[str, np.ndarray] = {}
    current: str | None = None
    for line in text.splitlines():
        words = line.split()
        if words[:1] in (["ROOT"], ["JOINT"]):
            current = words[1]
        elif words[:1] == ["End"]:
            current = None
        elif words[:1] == ["OFFSET"] and current is not None:
            out[current] = np.array([float(v) for v in words[1:4]])
            current = None
        elif words[:1] == ["MOTION"]:
            break
    return out


def test_cmu_rest_positions_are_cumulative_offsets(cmu: Motion, cmu_text: str) -> None:
    rest = cmu.rest_positions()
    idx = cmu.joint_index
    # Hand-computed from the file: Hips (0) + LHipJoint (0) + LeftUpLeg (1.36306 -1.79463 0.83929).
    np.testing.assert_allclose(rest[idx("LeftUpLeg")], [1.36306, -1.79463, 0.83929], atol=1e-12)
    # ... + LeftLeg (2.44811 -6.72613 0).
    np.testing.assert_allclose(rest[idx("LeftLeg")], [3.81117, -8.52076, 0.83929], atol=1e-12)
    # LowerBack (0) + Spine + Spine1 + LeftShoulder (0) + LeftArm + LeftForeArm + LeftHand.
    left_hand = (
        np.array([0.02827, 2.03559, -0.19338])
        + np.array([0.05672, 2.04885, -0.04275])
        + np.array([3.36241, 1.20089, -0.31121])
        + np.array([4.98300, 0.0, 0.0])
        + np.array([3.48356, 0.0, 0.0])
    )
    np.testing.assert_allclose(rest[idx("LeftHand")], left_hand, atol=1e-12)
    scanned = _joint_offsets_from_text(cmu_text)
    assert list(scanned) == list(cmu.joint_names)
    for j, name in enumerate(cmu.joint_names):
        np.testing.assert_array_equal(cmu.offsets[j], scanned[name])
        if j:
            np.testing.assert_allclose(rest[j], rest[cmu.parents[j]] + scanned[name], atol=1e-12)


def test_cmu_clip_facts(cmu: Motion) -> None:
    assert cmu.frame_count == 2752
    assert cmu.fps == 120.0
    assert cmu.unit_m == CMU_UNIT_M
    assert len(cmu.joint_names) == 31 and cmu.joint_names[0] == "Hips"
    assert 1.3 < cmu.rest_height() * cmu.unit_m < 1.8
    # Frame 0 is CMU's calibration T-pose.  It is NOT the identity pose: the thighs are turned +-17 deg
    # about Z (the rest legs are splayed ~20 deg) and the upper arms +-5 deg; motion frames deviate far more.
    assert cmu.rest_pose_deviation_deg(0) == pytest.approx(17.0, abs=1e-9)
    assert cmu.is_rest_pose_frame(0, tol_deg=18.0)
    assert not cmu.is_rest_pose_frame(0)
    assert not cmu.is_rest_pose_frame(100, tol_deg=18.0)
    # Feet stay near the floor and the head up high in world space (metres).
    pos = cmu.joint_positions_m()
    assert pos.shape == (2752, 31, 3)
    assert -0.05 < pos[..., 1].min() < 0.15
    assert 1.3 < pos[:, cmu.joint_index("Head"), 1].max() < 1.9


def test_cmu_fk_matches_scipy_intrinsic_euler(cmu: Motion, cmu_text: str) -> None:
    lines = cmu_text.splitlines()
    row = np.array(lines[lines.index("MOTION") + 3 + 100].split(), dtype=np.float64)
    # Column layout: Hips 6 channels (xyz pos, then ZYX rotation), then 3 ZYX rotation channels per joint.
    rots = [Rotation.from_euler("ZYX", row[3:6], degrees=True).as_matrix()]
    rots += [
        Rotation.from_euler("ZYX", row[6 + 3 * k : 9 + 3 * k], degrees=True).as_matrix() for k in range(30)
    ]
    np.testing.assert_allclose(cmu.local_rotations[100], np.stack(rots), atol=1e-12)
    np.testing.assert_array_equal(cmu.root_positions[100], row[:3])
    world = np.eye(4)[None].repeat(31, axis=0)
    g = cmu.global_transforms()[100]
    for j in range(31):
        local = np.eye(4)
        local[:3, :3] = rots[j]
        local[:3, 3] = row[:3] if j == 0 else cmu.offsets[j]
        world[j] = local if j == 0 else world[cmu.parents[j]] @ local
    np.testing.assert_allclose(g, world, atol=1e-9)


def test_boxing_toes_own_channel_order() -> None:
    text = _read_or_skip(BVH_DIR / "Boxing_Toes.bvh")
    m = parse_bvh(text)
    assert m.frame_time_s == 0.01 and m.fps == 100.0
    assert m.unit_m == 0.01  # centimetres
    assert m.frame_count == 3069  # declared count; the file carries one extra row (exporter off-by-one)
    lines = text.splitlines()
    row = np.array(lines[lines.index("MOTION") + 3].split(), dtype=np.float64)
    # Root channels are "Xposition Yposition Zposition Zrotation Xrotation Yrotation": R = Rz @ Rx @ Ry.
    expected = Rotation.from_euler("ZXY", row[3:6], degrees=True).as_matrix()
    np.testing.assert_allclose(m.local_rotations[0, 0], expected, atol=1e-12)
    np.testing.assert_array_equal(m.root_positions[0], row[:3])
    assert 1.6 < m.rest_height() * m.unit_m < 1.85


def test_cmu_01_03_parses() -> None:
    m = parse_bvh(_read_or_skip(BVH_DIR / "01_03.bvh"))
    assert m.fps == 120.0 and m.unit_m == CMU_UNIT_M and m.is_rest_pose_frame(0, tol_deg=18.0)


# ------------------------------------------------------------------------------------ resample / slice
def test_resample_120_to_15_takes_every_8th_frame(cmu: Motion) -> None:
    clip = cmu.slice(0, 241)  # 2 s
    low = clip.resample(15.0)
    assert low.frame_count == 31 and low.fps == 15.0
    np.testing.assert_allclose(low.local_rotations, clip.local_rotations[::8], atol=1e-9, rtol=0)
    np.testing.assert_allclose(low.root_positions, clip.root_positions[::8], atol=1e-9, rtol=0)
    # Whole clip too: indices stay exact far from the start (no drift from the written .0083333).
    full = cmu.resample(15.0)
    assert full.frame_count == (2752 - 1) // 8 + 1
    np.testing.assert_allclose(
        full.local_rotations[-1], cmu.local_rotations[8 * (full.frame_count - 1)], atol=1e-9
    )


def test_resample_interpolates_between_frames(cmu: Motion) -> None:
    # t = 10.25 frames: 1/4 of the way from frame 10 to frame 11.
    out = cmu.resample(120.0, start_s=10.25 / 120.0, count=1)
    np.testing.assert_allclose(
        out.root_positions[0], 0.75 * cmu.root_positions[10] + 0.25 * cmu.root_positions[11], atol=1e-12
    )
    for j in (0, 2, 18):
        ref = Slerp([0.0, 1.0], Rotation.from_matrix(cmu.local_rotations[10:12, j]))([0.25]).as_matrix()[0]
        np.testing.assert_allclose(out.local_rotations[0, j], ref, atol=1e-12)


def test_resample_hand_checked_and_clamped() -> None:
    m = parse_bvh(tiny_bvh())  # Arm goes 0 -> 90 deg about Z over 0.5 s
    mid = m.resample(4.0)  # t = 0, 0.25, 0.5
    assert mid.frame_count == 3
    c = math.cos(math.radians(45))
    np.testing.assert_allclose(mid.local_rotations[1, 1], [[c, -c, 0], [c, c, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(mid.root_positions[1], [5, 10, 15], atol=1e-12)
    late = m.resample(10.0, start_s=2.0, count=3)  # past the end: clamps to the last frame
    np.testing.assert_array_equal(late.local_rotations, m.local_rotations[[1, 1, 1]])
    early = m.resample(10.0, start_s=-1.0, count=2)
    np.testing.assert_array_equal(early.local_rotations, m.local_rotations[[0, 0]])
    with pytest.raises(ValueError, match="fps"):
        m.resample(0.0)


def test_slice(cmu: Motion) -> None:
    part = cmu.slice(10, 20)
    assert part.frame_count == 10
    np.testing.assert_array_equal(part.local_rotations, cmu.local_rotations[10:20])
    assert cmu.slice(-5).frame_count == 5
    with pytest.raises(ValueError, match="empty"):
        cmu.slice(5, 5)
    assert not part.root_positions.flags.writeable


# -------------------------------------------------------------------------------------------- DeepMimic
# Minimal structure of pybullet_data/humanoid/humanoid.urdf (4x-scale): joint origins, types, axes, and
# the collision shapes used for End Sites.  Values copied from the real file.
MINI_URDF = """<robot name="dumpUrdf">
  <link name="base"/><link name="root"/><link name="chest"/>
  <link name="neck"><collision><origin rpy="0 0 0" xyz="0 0.7 0"/>
    <geometry><sphere radius="0.41"/></geometry></collision></link>
  <link name="right_hip"/><link name="right_knee"/><link name="right_shoulder"/><link name="right_elbow"/>
  <link name="right_wrist"/><link name="left_hip"/><link name="left_knee"/><link name="left_shoulder"/>
  <link name="left_elbow"/><link name="left_wrist"/>
  <link name="right_ankle"><collision><origin rpy="0 0 0" xyz="0.18 -0.09 0"/>
    <geometry><box size="0.708 0.22 0.36"/></geometry></collision></link>
  <link name="left_ankle"><collision><origin rpy="0 0 0" xyz="0.18 -0.09 0"/>
    <geometry><box size="0.708 0.22 0.36"/></geometry></collision></link>
  <joint name="root" type="fixed"><parent link="base"/><child link="root"/><origin xyz="0 0 0"/></joint>
  <joint name="chest" type="spherical"><parent link="root"/><child link="chest"/>
    <origin rpy="0 0 0" xyz="0 0.944604 0"/></joint>
  <joint name="neck" type="spherical"><parent link="chest"/><child link="neck"/>
    <origin xyz="0 0.895576 0"/></joint>
  <joint name="right_hip" type="spherical"><parent link="root"/><child link="right_hip"/>
    <origin xyz="0 0 0.339548"/></joint>
  <joint name="right_knee" type="revolute"><parent link="right_hip"/><child link="right_knee"/>
    <origin xyz="0 -1.686184 0"/><axis xyz="0 0 1"/></joint>
  <joint name="right_ankle" type="spherical"><parent link="right_knee"/><child link="right_ankle"/>
    <origin xyz="0 -1.639480 0"/></joint>
  <joint name="right_shoulder" type="spherical"><parent link="chest"/><child link="right_shoulder"/>
    <origin xyz="-0.0962 0.974 0.73244"/></joint>
  <joint name="right_elbow" type="revolute"><parent link="right_shoulder"/><child link="right_elbow"/>
    <origin xyz="0 -1.099152 0"/><axis xyz="0 0 1"/></joint>
  <joint name="right_wrist" type="fixed"><parent link="right_elbow"/><child link="right_wrist"/>
    <origin xyz="0 -1.035788 0"/></joint>
  <joint name="left_hip" type="spherical"><parent link="root"/><child link="left_hip"/>
    <origin xyz="0 0 -0.339548"/></joint>
  <joint name="left_knee" type="revolute"><parent link="left_hip"/><child link="left_knee"/>
    <origin xyz="0 -1.686184 0"/><axis xyz="0 0 1"/></joint>
  <joint name="left_ankle" type="spherical"><parent link="left_knee"/><child link="left_ankle"/>
    <origin xyz="0 -1.639480 0"/></joint>
  <joint name="left_shoulder" type="spherical"><parent link="chest"/><child link="left_shoulder"/>
    <origin xyz="-0.0962 0.974 -0.73244"/></joint>
  <joint name="left_elbow" type="revolute"><parent link="left_shoulder"/><child link="left_elbow"/>
    <origin xyz="0 -1.099152 0"/><axis xyz="0 0 1"/></joint>
  <joint name="left_wrist" type="fixed"><parent link="left_elbow"/><child link="left_wrist"/>
    <origin xyz="0 -1.035788 0"/></joint>
</robot>
"""

IDENTITY_Q = [1.0, 0.0, 0.0, 0.0]


def dm_frame(
    dt: float = 0.0166660007,
    root: tuple[float, float, float] = (0.0, 0.9, 0.0),
    root_q: list[float] | None = None,
    r_knee: float = 0.0,
    r_elbow: float = 0.0,
) -> list[float]:
    """One 44-value DeepMimic frame; every unlisted joint at identity."""
    q = IDENTITY_Q
    return [
        *[dt, *root, *(root_q or q)],
        *[*q, *q, *q, r_knee, *q, *q, r_elbow],  # chest, neck, right hip, knee, ankle, shoulder, elbow
        *[*q, 0.0, *q, *q, 0.0],  # left hip, knee, ankle, shoulder, elbow
    ]


def dm_text(frames: list[list[float]]) -> str:
    return json.dumps({"Loop": "wrap", "Frames": frames})


def test_deepmimic_layout_hand_checked() -> None:
    frames = [
        dm_frame(),
        # Root turned 90 deg about +y, stored (w, x, y, z); right knee -90 deg, right elbow +90 deg.
        dm_frame(root_q=[S2, 0.0, S2, 0.0], r_knee=-math.pi / 2, r_elbow=math.pi / 2),
        dm_frame(dt=0.0),  # DeepMimic writes dt = 0 on the last frame
    ]
    m = parse_deepmimic(dm_text(frames), MINI_URDF)
    assert m.joint_names == (
        "Hips", "Spine1", "Neck", "RightArm", "RightForeArm", "RightHand", "LeftArm", "LeftForeArm",
        "LeftHand", "RightUpLeg", "RightLeg", "RightFoot", "LeftUpLeg", "LeftLeg", "LeftFoot",
    )  # fmt: skip
    assert set(m.joint_names) <= set(CANONICAL_NAMES.values())
    names = m.joint_names
    assert [names[p] if p >= 0 else None for p in m.parents] == [
        None, "Hips", "Spine1", "Spine1", "RightArm", "RightForeArm", "Spine1", "LeftArm", "LeftForeArm",
        "Hips", "RightUpLeg", "RightLeg", "Hips", "LeftUpLeg", "LeftLeg",
    ]  # fmt: skip
    assert m.frame_count == 3 and m.fps == 60.0 and m.unit_m == 0.25 and m.up_axis == "y"
    np.testing.assert_allclose(m.root_positions[0], [0.0, 3.6, 0.0])  # 0.9 m in 4x URDF units
    p = m.joint_positions_m()
    i = m.joint_index
    # Frame 0, all identity: straight legs below the hips, arms hanging down.
    np.testing.assert_allclose(p[0, i("Hips")], [0, 0.9, 0], atol=1e-12)
    np.testing.assert_allclose(p[0, i("RightUpLeg")], [0, 0.9, 0.084887], atol=1e-12)
    np.testing.assert_allclose(p[0, i("RightFoot")], [0, 0.9 - 0.831416, 0.084887], atol=1e-12)
    np.testing.assert_allclose(p[0, i("Neck")], [0, 0.9 + 0.460045, 0], atol=1e-12)
    # Frame 1: Ry(90) maps the right hip offset +z to +x.
    np.testing.assert_allclose(p[1, i("RightUpLeg")], [0.084887, 0.9, 0], atol=1e-12)
    # Knee -90 about z (in the unrotated hip frame: shank (0,-1,0) -> (-1,0,0), backwards), then Ry(90)
    # maps -x to +z.  Elbow +90 about z: forearm (0,-1,0) -> (1,0,0) forward, then Ry(90) maps +x to -z.
    np.testing.assert_allclose(p[1, i("RightFoot")] - p[1, i("RightLeg")], [0, 0, 1.639480 / 4], atol=1e-12)
    np.testing.assert_allclose(
        p[1, i("RightHand")] - p[1, i("RightForeArm")], [0, 0, -1.035788 / 4], atol=1e-12
    )
    # End Sites: head-top to toe-sole spans ~1.62 m in the rest pose.
    np.testing.assert_allclose(m.end_sites["Neck"], [0, 1.11, 0])
    np.testing.assert_allclose(m.end_sites["RightFoot"], [0.534, -0.2, 0])
    assert m.rest_height() * m.unit_m == pytest.approx(1.619, abs=1e-3)
    assert m.is_rest_pose_frame(0)


def test_deepmimic_nonuniform_dt_is_resampled() -> None:
    frames = [
        dm_frame(dt=0.1, root=(0, 1, 0)),
        dm_frame(dt=0.2, root=(1, 1, 0)),
        dm_frame(dt=0, root=(3, 1, 0)),
    ]
    m = parse_deepmimic(dm_text(frames), MINI_URDF)  # source times 0, 0.1, 0.3 -> grid 0, 0.1, 0.2, 0.3
    assert m.frame_time_s == pytest.approx(0.1)
    np.testing.assert_allclose(m.root_positions[:, 0] / 4, [0, 1, 2, 3], atol=1e-12)


def test_deepmimic_matches_real_urdf_and_clip() -> None:
    spec = importlib.util.find_spec("pybullet_data")
    if spec is None or not spec.submodule_search_locations:
        pytest.skip("pybullet_data not importable (install the 'deepmimic' extra)")
    data = Path(next(iter(spec.submodule_search_locations)))
    urdf = (data / "humanoid" / "humanoid.urdf").read_text()
    clip = parse_deepmimic((data / "data" / "motions" / "humanoid3d_dance_a.txt").read_text(), urdf)
    mini = parse_deepmimic(dm_text([dm_frame()]), MINI_URDF)
    real = parse_deepmimic(dm_text([dm_frame()]), urdf)
    assert real.joint_names == mini.joint_names
    np.testing.assert_allclose(real.offsets, mini.offsets, atol=1e-9)
    assert real.end_sites.keys() == mini.end_sites.keys()

    assert clip.fps == 60.0 and clip.frame_count == 98
    assert 1.5 < clip.rest_height() * clip.unit_m < 1.8
    ends = clip.end_site_positions_m()
    top = ends["Neck"][:, 1] - np.minimum(ends["RightFoot"][:, 1], ends["LeftFoot"][:, 1])
    assert 1.3 < np.median(top) < 1.8  # dancing, slightly crouched
    toes = np.minimum(ends["RightFoot"][:, 1], ends["LeftFoot"][:, 1])
    assert np.all(np.abs(toes) < 0.06)  # the lower toe touches the floor every frame
    hips = clip.joint_positions_m()[:, 0, 1]
    assert hips.min() > 0.7 and hips.max() < 1.0


# ------------------------------------------------------------------------------------------- bad input
def _motion_block(rows: str, frames: int = 2, frame_time: str = "0.5") -> str:
    head = tiny_bvh().split("MOTION")[0]
    return f"{head}MOTION\nFrames: {frames}\nFrame Time: {frame_time}\n{rows}"


ZERO_ROW = " ".join(["0"] * 12)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "empty"),
        ("  \n\t\r\n", "empty"),
        ("HIERARCHY\nROOT A\n{\nOFFSET 0 0 0\n}\n", "no MOTION"),
        (tiny_bvh().split("Frames")[0], "truncated"),
        (_motion_block(ZERO_ROW + "\n", frames=3), r"line 24: MOTION is truncated: 'Frames: 3' but 1 row"),
        (_motion_block(f"{ZERO_ROW}\n" * 4), "too many frame rows"),
        (_motion_block(f"{ZERO_ROW}\n{ZERO_ROW} 0\n"), r"line 25: expected 12 values .* found 13"),
        (_motion_block(f"{ZERO_ROW}\n0 0 nan {ZERO_ROW[6:]}\n"), r"line 25: non-finite value 'nan'"),
        (_motion_block(f"{ZERO_ROW}\n0 0 x {ZERO_ROW[6:]}\n"), r"line 25: 'x' is not a number"),
        (_motion_block(f"{ZERO_ROW}\n" * 2, frame_time="0"), r"line 23: frame time must be positive"),
        (_motion_block(f"{ZERO_ROW}\n" * 2, frame_time="abc"), "not a number"),
        (_motion_block(f"{ZERO_ROW}\n" * 2, frames=0), "declares no frames"),
        (
            tiny_bvh().replace("Xrotation\n  JOINT", "Wrotation\n  JOINT"),
            r"line 5: unknown channel name 'Wrotation'",
        ),
        (tiny_bvh().replace("CHANNELS 3 Zrotation", "CHANNELS x Zrotation", 1), "channel count"),
        (tiny_bvh().replace("OFFSET 1 0 0\n    CHANNELS", "CHANNELS", 1), "joint 'Arm' has no OFFSET"),
        (tiny_bvh().replace("OFFSET 1 0 0", "OFFSET 1 zero 0", 1), "expected a number in OFFSET"),
        (tiny_bvh().replace("}\n}\nMOTION", "}\nMOTION"), "is closed"),
        (tiny_bvh().replace("ROOT Hips", "ROOT Hips\nBOGUS"), r"line 3: expected '\{' after ROOT Hips"),
        (tiny_bvh().replace("OFFSET 0 0 0\n", "OFFSET 0 0 0\n  BOGUS 1\n"), r"line 5: unexpected 'BOGUS'"),
        (tiny_bvh().replace("JOINT Hand", "JOINT Arm"), "duplicate joint name"),
        (tiny_bvh().replace("HIERARCHY", "HIERARCHIE"), "must start with HIERARCHY"),
    ],
)
def test_bad_bvh_raises_with_clear_message(text: str, message: str) -> None:
    with pytest.raises(MotionFormatError, match=message) as info:
        parse_bvh(text)
    assert "\n" not in str(info.value)


def test_one_extra_row_is_tolerated() -> None:
    m = parse_bvh(_motion_block(f"{ZERO_ROW}\n" * 3))
    assert m.frame_count == 2


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "empty"),
        ("{not json", "line 1: .*not valid JSON"),
        (json.dumps({"Loop": "wrap"}), "'Frames' list"),
        (json.dumps({"Frames": []}), "empty"),
        (json.dumps({"Frames": [dm_frame()[:43]]}), "frame 0: expected a list of 44 numbers, got 43"),
        (json.dumps({"Frames": [dm_frame(), [*dm_frame()[:5], "x", *dm_frame()[6:]]]}), "frame 1: .*numbers"),
        (dm_text([dm_frame(), dm_frame(root=(math.nan, 0, 0))]), "frame 1: non-finite"),
        (dm_text([dm_frame(root_q=[0.0, 0.0, 0.0, 0.0])]), "zero quaternion for root"),
        (dm_text([dm_frame(dt=0.0), dm_frame()]), "frame 0: dt must be positive"),
    ],
)
def test_bad_deepmimic_raises(text: str, message: str) -> None:
    with pytest.raises(MotionFormatError, match=message):
        parse_deepmimic(text, MINI_URDF)


def test_bad_urdf_raises() -> None:
    good = dm_text([dm_frame()])
    spherical_knee = re.sub(r'(name="right_knee" type=)"revolute"', r'\1"spherical"', MINI_URDF)
    with pytest.raises(MotionFormatError, match=r"'right_knee' is 'spherical'.*1 value"):
        parse_deepmimic(good, spherical_knee)
    with pytest.raises(MotionFormatError, match="no joint 'neck'"):
        parse_deepmimic(good, MINI_URDF.replace('joint name="neck"', 'joint name="head"'))
    with pytest.raises(MotionFormatError, match="not valid XML"):
        parse_deepmimic(good, "<robot>")
    with pytest.raises(MotionFormatError, match="rpy"):
        parse_deepmimic(
            good, MINI_URDF.replace('rpy="0 0 0" xyz="0 0.944604 0"', 'rpy="0 0.1 0" xyz="0 1 0"')
        )
