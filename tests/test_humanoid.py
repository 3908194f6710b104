"""Tests for skelcomp_core.synth.humanoid: which clip joint drives which body joint, by names or structure."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pytest

from skelcomp_core.synth.body import Y_UP_TO_Z_UP, BodyMesh, retarget, tracked_points
from skelcomp_core.synth.humanoid import (
    REQUIRED_JOINTS,
    JointMap,
    NotHumanoidError,
    map_by_names,
    map_by_structure,
    map_joints,
    name_key,
)
from skelcomp_core.synth.motion import Motion, MotionFormatError, parse_bvh
from tests.conftest import BVH_DIR, require_cmu


def _read_or_skip(path: Path) -> str:
    if not path.is_file():
        pytest.skip(f"{path} not installed (apt package assimp-testmodels / CI provides it)")
    return path.read_text()


@pytest.fixture(scope="module")
def cmu() -> Motion:
    return parse_bvh(require_cmu().read_text())


@pytest.fixture(scope="module")
def boxing() -> Motion:
    return parse_bvh(_read_or_skip(BVH_DIR / "Boxing_Toes.bvh"))


def _renamed(motion: Motion, new_name: Mapping[str, str]) -> Motion:
    """The same clip with its joints renamed (names missing from ``new_name`` are kept)."""
    rename = {n: new_name.get(n, n) for n in motion.joint_names}
    return Motion(
        joint_names=tuple(rename[n] for n in motion.joint_names),
        parents=motion.parents,
        offsets=motion.offsets,
        end_sites={rename[n]: off for n, off in motion.end_sites.items()},
        root_positions=motion.root_positions,
        local_rotations=motion.local_rotations,
        frame_time_s=motion.frame_time_s,
        unit_m=motion.unit_m,
        up_axis=motion.up_axis,
        local_translations=motion.local_translations,
    )


def _meaningless(motion: Motion, seed: int = 0) -> Motion:
    """The clip with every joint renamed ``bone<k>``, the numbers shuffled (hierarchy unchanged)."""
    order = np.random.default_rng(seed).permutation(motion.joint_count)
    return _renamed(motion, {n: f"bone{k}" for n, k in zip(motion.joint_names, order, strict=True)})


# ------------------------------------------------------------------------------------------------ names
@pytest.mark.parametrize(
    ("name", "key"),
    [
        ("LeftUpLeg", ("Left", "upleg")),
        ("mixamorig:LeftUpLeg", ("Left", "upleg")),
        ("Armature|mixamorig1:RightHand", ("Right", "hand")),
        ("Bip01 L Thigh", ("Left", "thigh")),
        ("Bip001 R Calf", ("Right", "calf")),
        ("Bip01 Pelvis", (None, "pelvis")),
        ("Bip01_Spine1", (None, "spine1")),
        ("LHipJoint", ("Left", "hipjoint")),
        ("lShldr", ("Left", "shldr")),
        ("upperarm_l", ("Left", "upperarm")),
        ("thigh.R", ("Right", "thigh")),
        ("spine_01", (None, "spine01")),
        ("LowerBack", (None, "lowerback")),
        ("Right Elbow", ("Right", "elbow")),
    ],
)
def test_name_key_reads_namespace_prefix_and_side(name: str, key: tuple[str | None, str]) -> None:
    assert name_key(name) == key


def test_cmu_clip_maps_by_its_own_names(cmu: Motion) -> None:
    jm = map_joints(cmu)
    assert jm.method == "names (CMU)"
    names = jm.names(cmu)
    assert all(rig == clip for rig, clip in names.items())
    assert {"LHipJoint", "LowerBack", "Spine1", "Neck1", "LeftFingerBase", "RThumb"} <= set(names)


BIOVISION_MAP = {
    "Hips": "Hips",
    "Spine": "Ab",
    "Spine1": "Chest",
    "Neck": "Neck",
    "Head": "Head",
    **{
        f"{side}{rig}": f"{side}{clip}"
        for side in ("Left", "Right")
        for rig, clip in (
            ("Shoulder", "Collar"),  # Biovision's collar is CMU's shoulder, its shoulder CMU's arm
            ("Arm", "Shoulder"),
            ("ForeArm", "Elbow"),
            ("Hand", "Wrist"),
            ("UpLeg", "Hip"),
            ("Leg", "Knee"),
            ("Foot", "Ankle"),
            ("ToeBase", "Toes"),
        )
    },
}


def test_biovision_names(boxing: Motion) -> None:
    jm = map_joints(boxing)
    assert jm.method == "names (Biovision)"
    assert jm.names(boxing) == BIOVISION_MAP


_BOXING_SIDED = ("Collar", "Shoulder", "Elbow", "Wrist", "Hip", "Knee", "Ankle", "Toes")


def _sided(template: str) -> dict[str, str]:
    """Boxing_Toes' sided joints (collar .. toes) renamed by ``template``, eight space-separated names in
    which {S}, {s} and {l} stand for Left, L and l (Right, R, r); ``~`` stands for a space."""
    out = {}
    for side in ("Left", "Right"):
        for part, new in zip(_BOXING_SIDED, template.split(), strict=True):
            out[f"{side}{part}"] = new.format(S=side, s=side[0], l=side[0].lower()).replace("~", " ")
    return out


# Boxing_Toes' joints renamed into other conventions: the same bones, so the same map must result.
OTHER_CONVENTIONS = {
    "Mixamo": {
        "Hips": "mixamorig:Hips",
        "Ab": "mixamorig:Spine1",
        "Chest": "mixamorig:Spine2",
        "Neck": "mixamorig:Neck",
        "Head": "mixamorig:Head",
        **_sided(
            "mixamorig:{S}Shoulder mixamorig:{S}Arm mixamorig:{S}ForeArm mixamorig:{S}Hand "
            "mixamorig:{S}UpLeg mixamorig:{S}Leg mixamorig:{S}Foot mixamorig:{S}ToeBase"
        ),
    },
    "Biped": {
        "Hips": "Bip01 Pelvis",
        "Ab": "Bip01 Spine1",
        "Chest": "Bip01 Spine2",
        "Neck": "Bip01 Neck",
        "Head": "Bip01 Head",
        **_sided(
            "Bip01~{s}~Clavicle Bip01~{s}~UpperArm Bip01~{s}~Forearm Bip01~{s}~Hand "
            "Bip01~{s}~Thigh Bip01~{s}~Calf Bip01~{s}~Foot Bip01~{s}~Toe0"
        ),
    },
    "Unreal": {
        "Hips": "pelvis",
        "Ab": "spine_02",
        "Chest": "spine_03",
        "Neck": "neck_01",
        "Head": "head",
        **_sided("clavicle_{l} upperarm_{l} lowerarm_{l} hand_{l} thigh_{l} calf_{l} foot_{l} ball_{l}"),
    },
    "Poser": {
        "Hips": "hip",
        "Ab": "abdomen",
        "Chest": "chest",
        "Neck": "neck",
        "Head": "head",
        **_sided("{l}Collar {l}Shldr {l}ForeArm {l}Hand {l}Thigh {l}Shin {l}Foot {l}Toe"),
    },
}


@pytest.mark.parametrize("convention", sorted(OTHER_CONVENTIONS))
def test_other_conventions_name_the_same_joints(boxing: Motion, convention: str) -> None:
    renamed = _renamed(boxing, OTHER_CONVENTIONS[convention])
    jm = map_joints(renamed)
    assert jm.method == f"names ({convention})"
    assert dict(jm.joints) == dict(map_joints(boxing).joints)


def test_mixamo_namespace_variants_and_spine_count() -> None:
    """Mixamo's Spine, Spine1, Spine2 are CMU's LowerBack, Spine, Spine1 (the chest the arms hang from)."""
    names = ["mixamorig1:Hips", "mixamorig1:Spine", "mixamorig1:Spine1", "mixamorig1:Spine2"]
    parents = [-1, 0, 1, 2]
    for side in ("Left", "Right"):
        names += [f"mixamorig1:{side}{p}" for p in ("Shoulder", "Arm", "ForeArm", "Hand")]
        parents += [3, len(parents), len(parents) + 1, len(parents) + 2]
        names += [f"mixamorig1:{side}{p}" for p in ("UpLeg", "Leg", "Foot")]
        parents += [0, len(parents), len(parents) + 1]
    jm = map_by_names(names, np.array(parents))
    assert jm is not None and jm.method == "names (Mixamo)"
    assert [names[jm.joints[n]] for n in ("LowerBack", "Spine", "Spine1")] == names[1:4]


def test_daz_genesis_bend_joints_drive_and_twists_follow() -> None:
    names = ["hip", "pelvis", "abdomenLower", "abdomenUpper", "chestLower", "chestUpper", "neckLower", "head"]
    parents = [-1, 0, 0, 2, 3, 4, 5, 6]
    for s in "lr":
        names += [
            f"{s}{p}" for p in ("Collar", "ShldrBend", "ShldrTwist", "ForearmBend", "ForearmTwist", "Hand")
        ]
        parents += [5, *range(len(parents), len(parents) + 5)]
        names += [f"{s}{p}" for p in ("ThighBend", "ThighTwist", "Shin", "Foot", "Toe")]
        parents += [1, *range(len(parents), len(parents) + 4)]
    jm = map_by_names(names, np.array(parents))
    assert jm is not None and jm.method == "names (Poser)"
    got = {rig: names[i] for rig, i in jm.joints.items()}
    assert {
        k: got[k] for k in ("LowerBack", "Spine1", "LeftArm", "LeftForeArm", "RightUpLeg", "RightLeg")
    } == {
        "LowerBack": "abdomenLower",
        "Spine1": "chestUpper",
        "LeftArm": "lShldrBend",
        "LeftForeArm": "lForearmBend",
        "RightUpLeg": "rThighBend",
        "RightLeg": "rShin",
    }


# -------------------------------------------------------------------------------------------- structure
@pytest.mark.parametrize("clip", ["cmu", "boxing"])
def test_structure_maps_meaningless_names_like_the_real_ones(
    clip: str, request: pytest.FixtureRequest
) -> None:
    motion: Motion = request.getfixturevalue(clip)
    shuffled = _meaningless(motion)
    jm = map_joints(shuffled)
    assert jm.method == "structure"
    assert dict(jm.joints) == dict(map_joints(motion).joints)
    assert dict(map_by_structure(motion).joints) == dict(map_joints(motion).joints)


def test_meaningless_names_retarget_to_the_same_motion(cmu: Motion, body: BodyMesh) -> None:
    """CMU 01_01 with shuffled meaningless names: every body joint within 1 mm of the original's."""
    clip = cmu.resample(15.0, start_s=1 / 120, count=12)
    original = retarget(clip, body)
    shuffled = retarget(_meaningless(clip, seed=1), body)
    assert np.max(np.linalg.norm(shuffled.joints - original.joints, axis=-1)) < 1e-3
    for f in (0, 6, 11):
        a, b = tracked_points(body, original, f), tracked_points(body, shuffled, f)
        assert max(float(np.linalg.norm(a[n] - b[n])) for n in a) < 1e-3


def test_boxing_retargets_left_to_left_on_the_floor(boxing: Motion, body: BodyMesh) -> None:
    """The Biovision clip drives the body: the body's left limbs are where the clip's left limbs are."""
    clip = boxing.resample(15.0, count=10)
    bm = retarget(clip, body)
    clip_joints = clip.joint_positions_m() @ Y_UP_TO_Z_UP.T
    for body_pair, clip_pair in (
        (("LeftUpLeg", "RightUpLeg"), ("LeftHip", "RightHip")),
        (("LeftHand", "RightHand"), ("LeftWrist", "RightWrist")),
        (("LeftFoot", "RightFoot"), ("LeftAnkle", "RightAnkle")),
    ):
        d_body = bm.joints[:, body.joint(body_pair[0])] - bm.joints[:, body.joint(body_pair[1])]
        d_clip = (
            clip_joints[:, clip.joint_index(clip_pair[0])] - clip_joints[:, clip.joint_index(clip_pair[1])]
        )
        cos = (
            np.sum(d_body * d_clip, axis=1) / np.linalg.norm(d_body, axis=1) / np.linalg.norm(d_clip, axis=1)
        )
        assert np.all(cos > 0.99), (body_pair, cos)
    head = np.array([tracked_points(body, bm, f)["head_top"][2] for f in range(clip.frame_count)])
    assert np.all((head > 1.5) & (head < 2.0))
    feet = [body.joint(n) for n in ("LeftFoot", "RightFoot", "LeftToeBase", "RightToeBase")]
    assert 0.0 <= bm.joints[:, feet, 2].min() < 0.05


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0))))


@pytest.mark.parametrize(
    ("clip_name", "wrist", "hand_end"),
    [("cmu", ("ForeArm", "Hand"), "{s}Fingers"), ("boxing", ("Elbow", "Wrist"), "{side}Wrist")],
)
def test_the_body_bends_its_wrists_as_the_clip_does(
    clip_name: str, wrist: tuple[str, str], hand_end: str, body: BodyMesh, request: pytest.FixtureRequest
) -> None:
    """The angle between forearm and hand, body against clip, within 4 degrees on every frame (CMU's
    hand points at its LFingers End Site, which its LFingers joint turns by another 2-3 degrees).
    Aligned by the clip's facing alone the body's hands kept its A-pose rest angle: 59 degrees off
    on CMU, 75 on the Biovision clip."""
    motion: Motion = request.getfixturevalue(clip_name)
    clip = motion.resample(15.0, start_s=1 / 120, count=12)
    bm = retarget(clip, body)
    joints, ends = clip.joint_positions_m(), clip.end_site_positions_m()
    for f in range(clip.frame_count):
        tp = tracked_points(body, bm, f)
        for side in ("Left", "Right"):
            elbow, hand = (joints[f, clip.joint_index(side + n)] for n in wrist)
            end = ends[hand_end.format(s=side[0], side=side)][f]
            want = _angle_deg(hand - elbow, end - hand)
            got = _angle_deg(
                tp[f"{side}Hand"] - tp[f"{side}ForeArm"],
                tp[f"{side[0].lower()}_hand_tip"] - tp[f"{side}Hand"],
            )
            assert abs(got - want) < 4.0, (side, f, got, want)


# -------------------------------------------------------------------------------------- not a humanoid
Node = tuple[str, tuple[float, float, float], list["Node"]]


def _leg(side: str, x: float, z: float = 0.0) -> Node:
    return (
        f"{side}a",
        (x, 0.0, z),
        [
            (
                f"{side}b",
                (0.0, -42.0, 0.0),
                [(f"{side}c", (0.0, -43.0, 0.0), [(f"{side}d", (0.0, -6.0, 15.0), [])])],
            )
        ],
    )


def _arm(side: str, x: float, joints: int = 4) -> Node:
    """Collar, shoulder, elbow, wrist (the last ``joints`` of them), along ``x`` = +1 or -1."""
    spec = [
        ("t", (0.0, 15.0, 0.0)),
        ("u", (18 * x, 0.0, 0.0)),
        ("v", (28 * x, 0.0, 0.0)),
        ("w", (25 * x, 0.0, 0.0)),
    ]
    node: Node | None = None
    for name, offset in reversed(spec[len(spec) - joints :]):
        node = (f"{side}{name}", offset, [] if node is None else [node])
    assert node is not None
    return node


def _bvh(root: Node) -> str:
    """A one-frame BVH (all zero channels) of a joint tree; leaves have no End Site."""
    lines = ["HIERARCHY"]
    channels = 0

    def emit(node: Node, depth: int) -> None:
        nonlocal channels
        name, (x, y, z), children = node
        pad = "  " * depth
        lines.append(f"{pad}{'ROOT' if depth == 0 else 'JOINT'} {name}")
        lines.append(pad + "{")
        lines.append(f"{pad}  OFFSET {x} {y} {z}")
        if depth == 0:
            lines.append(f"{pad}  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation")
            channels += 6
        else:
            lines.append(f"{pad}  CHANNELS 3 Zrotation Xrotation Yrotation")
            channels += 3
        for child in children:
            emit(child, depth + 1)
        lines.append(pad + "}")

    emit(root, 0)
    lines += ["MOTION", "Frames: 1", "Frame Time: 0.01", " ".join(["0"] * channels)]
    return "\n".join(lines) + "\n"


def _person(arms: list[Node]) -> Node:
    head: Node = ("n", (0.0, 20.0, 0.0), [("h", (0.0, 15.0, 0.0), [])])
    chest: Node = ("c", (0.0, 25.0, 0.0), [head, *arms])
    return ("p", (0.0, 0.0, 0.0), [_leg("l", 10.0), _leg("r", -10.0), ("s", (0.0, 10.0, 0.0), [chest])])


def test_made_up_person_maps_by_structure() -> None:
    m = parse_bvh(_bvh(_person([_arm("l", 1.0), _arm("r", -1.0)])))
    jm = map_joints(m)
    assert jm.method == "structure"
    names = jm.names(m)
    assert {k: names[k] for k in ("LeftUpLeg", "LeftArm", "LeftHand", "RightShoulder", "Spine1", "Head")} == {
        "LeftUpLeg": "la",
        "LeftArm": "lu",
        "LeftHand": "lw",
        "RightShoulder": "rt",
        "Spine1": "c",
        "Head": "h",
    }
    assert set(REQUIRED_JOINTS) <= set(names)


@pytest.mark.parametrize(
    ("root", "message"),
    [
        (
            ("p", (0.0, 0.0, 0.0), [("a", (1.0, 0.0, 0.0), [("b", (1.0, 0.0, 0.0), [])])]),
            "only one chain reaches the floor",
        ),
        (_person([]), r"0 chains longer than 20% of the height branch off the spine \(two arms needed\)"),
        (_person([_arm("l", 1.0), _arm("r", -1.0, joints=2)]), "an arm has fewer than three joints"),
        (
            (
                "p",
                (0.0, 0.0, 0.0),
                [
                    _leg("l", 10.0),
                    _leg("r", -10.0),
                    (
                        "s",
                        (0.0, 0.0, 60.0),
                        [_leg("fl", 10.0), _leg("fr", -10.0), ("h", (0.0, 20.0, 20.0), [])],
                    ),
                ],
            ),
            "4 separate chains reach the floor",
        ),
    ],
    ids=["chain", "no-arms", "short-arm", "quadruped"],
)
def test_not_a_humanoid_raises_one_clear_line(root: Node, message: str) -> None:
    motion = parse_bvh(_bvh(root))
    with pytest.raises(NotHumanoidError, match=message) as info:
        map_joints(motion)
    assert "\n" not in str(info.value) and str(info.value).startswith("not a humanoid skeleton: ")
    assert isinstance(info.value, MotionFormatError)


def test_joint_map_needs_the_required_joints() -> None:
    with pytest.raises(ValueError, match="a joint map needs"):
        JointMap({"Hips": 0}, "structure")
