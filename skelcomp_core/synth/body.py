"""A skinned human body driven by motion capture.

The body is the MakeHuman base mesh (CC0) with its CMU-named rig and skin weights: a real human
surface whose flesh blends smoothly across joints under linear blend skinning. Motion from any humanoid
clip (CMU, Biovision, Mixamo, Biped ... BVH, DeepMimic) is retargeted onto it by world-frame bone
rotations; `skelcomp_core.synth.humanoid` decides which clip joint drives which rig joint, by names
where a known convention names them and by the skeleton's structure otherwise.

Frames: the body lives in the skelcomp world frame (Z up, metres, floor at z = 0, the person faces -y
at rest). Source clips are Y-up and are turned by `Y_UP_TO_Z_UP`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import numpy as np
import numpy.typing as npt

from skelcomp_core.skeleton import Link, Skeleton
from skelcomp_core.synth.humanoid import JointMap, _is_ancestor, map_joints
from skelcomp_core.synth.motion import Motion

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


class Region(IntEnum):
    """What a surface point is dressed in; drives its colour texture."""

    SKIN = 0
    SHIRT = 1
    TROUSERS = 2
    HAIR = 3
    SHOES = 4
    GARMENT = 5


# Bones whose rest directions are aligned between clip and body (joint, child). This absorbs
# rest-pose differences (the body's A-pose, CMU's splayed legs, DeepMimic's arms-down rest) so each
# body bone points where the clip's bone points.
ALIGN_BONES: tuple[tuple[str, str], ...] = (
    *(
        (f"{side}{j}", f"{side}{c}")
        for side in ("Left", "Right")
        for j, c in (
            ("UpLeg", "Leg"),
            ("Leg", "Foot"),
            ("Foot", "ToeBase"),
            ("Arm", "ForeArm"),
            ("ForeArm", "Hand"),
        )
    ),
    ("LeftShoulder", "LeftArm"),
    ("RightShoulder", "RightArm"),
    ("LowerBack", "Spine"),
    ("Spine", "Spine1"),
)

# The body joints of the hand links' own bones (the finger joints on them are their children).
HAND_JOINTS = frozenset({"LeftHand", "RightHand"})

# The tracked skeleton: 15 cylinder links. (name, parent, proximal joint, distal end)
LINK_TABLE: tuple[tuple[str, str, str, str], ...] = (
    ("pelvis", "", "Hips", "Spine"),
    ("chest", "pelvis", "Spine", "Neck"),
    ("head", "chest", "Neck", "head_top"),
    ("l_upperarm", "chest", "LeftArm", "LeftForeArm"),
    ("l_forearm", "l_upperarm", "LeftForeArm", "LeftHand"),
    ("l_hand", "l_forearm", "LeftHand", "l_hand_tip"),
    ("r_upperarm", "chest", "RightArm", "RightForeArm"),
    ("r_forearm", "r_upperarm", "RightForeArm", "RightHand"),
    ("r_hand", "r_forearm", "RightHand", "r_hand_tip"),
    ("l_thigh", "pelvis", "LeftUpLeg", "LeftLeg"),
    ("l_shin", "l_thigh", "LeftLeg", "LeftFoot"),
    ("l_foot", "l_shin", "LeftFoot", "l_toe_tip"),
    ("r_thigh", "pelvis", "RightUpLeg", "RightLeg"),
    ("r_shin", "r_thigh", "RightLeg", "RightFoot"),
    ("r_foot", "r_shin", "RightFoot", "r_toe_tip"),
)

# Which rig bones' vertices belong to which link (for link radii and the model's ground truth).
_LINK_OF_JOINT: dict[str, str] = {
    "Hips": "pelvis",
    "LowerBack": "pelvis",
    "LHipJoint": "pelvis",
    "RHipJoint": "pelvis",
    "Spine": "chest",
    "Spine1": "chest",
    "LeftShoulder": "chest",
    "RightShoulder": "chest",
    "Neck": "head",
    "Neck1": "head",
    "Head": "head",
}
for _s in ("Left", "Right"):
    _l = _s[0].lower()
    _LINK_OF_JOINT.update(
        {
            f"{_s}Arm": f"{_l}_upperarm",
            f"{_s}ForeArm": f"{_l}_forearm",
            f"{_s}Hand": f"{_l}_hand",
            f"{_s}FingerBase": f"{_l}_hand",
            f"{_s}HandFinger1": f"{_l}_hand",
            f"{_s[0]}Thumb": f"{_l}_hand",
            f"{_s}UpLeg": f"{_l}_thigh",
            f"{_s}Leg": f"{_l}_shin",
            f"{_s}Foot": f"{_l}_foot",
            f"{_s}ToeBase": f"{_l}_foot",
        }
    )

_REGION_OF_JOINT: dict[str, Region] = {
    **{n: Region.TROUSERS for n in ("Hips", "LHipJoint", "RHipJoint")},
    **{n: Region.SHIRT for n in ("LowerBack", "Spine", "Spine1", "LeftShoulder", "RightShoulder")},
}
for _s in ("Left", "Right"):
    _REGION_OF_JOINT.update(
        {
            f"{_s}Arm": Region.SHIRT,
            f"{_s}UpLeg": Region.TROUSERS,
            f"{_s}Leg": Region.TROUSERS,
            f"{_s}Foot": Region.SHOES,
            f"{_s}ToeBase": Region.SHOES,
        }
    )


@dataclass(frozen=True)
class BodyMesh:
    """A skinned mesh at rest, in the world frame (standing on the floor)."""

    rest_vertices: F64  # (V, 3) metres
    faces: npt.NDArray[np.int32]  # (F, 3)
    skin_joints: I64  # (V, K) joint index per influence
    skin_weights: F64  # (V, K), rows sum to 1
    joint_names: tuple[str, ...]  # (J,) parents before children
    parents: I64  # (J,), -1 for the root
    rest_joints: F64  # (J, 3) metres
    region: npt.NDArray[np.uint8]  # (V,) Region per vertex
    rest_tips: dict[str, F64]  # named end points that are not joints (head_top, l_hand_tip, ...)

    def joint(self, name: str) -> int:
        return self.joint_names.index(name)

    @property
    def dominant_joint(self) -> I64:
        """(V,) the joint with the largest skin weight for each vertex."""
        k = np.argmax(self.skin_weights, axis=1)
        out: I64 = np.take_along_axis(self.skin_joints, k[:, None], axis=1)[:, 0]
        return out


def parse_obj_group(obj_text: str, group: str) -> tuple[F64, npt.NDArray[np.int64]]:
    """Vertices (all of them, file units) and the triangulated faces of one OBJ group."""
    verts: list[list[float]] = []
    faces: list[list[int]] = []
    current = ""
    for line in obj_text.splitlines():
        if line.startswith("v "):
            verts.append([float(x) for x in line.split()[1:4]])
        elif line.startswith("g "):
            current = line.split(maxsplit=1)[1].strip()
        elif line.startswith("f ") and current == group:
            idx = [int(t.split("/")[0]) - 1 for t in line.split()[1:]]
            faces.extend([idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1))
    if not faces:
        raise ValueError(f"OBJ has no faces in group {group!r}")
    return np.asarray(verts, dtype=np.float64), np.asarray(faces, dtype=np.int64)


def body_from_makehuman(
    obj_text: str, rig: Mapping[str, Any], weights: Mapping[str, Any], influences: int = 4
) -> BodyMesh:
    """Build the body from MakeHuman's base.obj (decimetres, Y up), rig and weights (metres, Z up).

    Only the `body` group is kept (the OBJ also holds helper geometry: tights, hair and joint cubes).
    Each vertex keeps its `influences` strongest bone weights, renormalised.
    """
    all_v, faces = parse_obj_group(obj_text, "body")
    used = np.unique(faces)
    remap = np.full(len(all_v), -1, np.int64)
    remap[used] = np.arange(len(used))
    verts = all_v[used] * 0.1 @ Y_UP_TO_Z_UP.T
    names = _topological(rig)
    parents = np.array([names.index(rig[n]["parent"]) if rig[n]["parent"] else -1 for n in names])
    joints = np.array([rig[n]["head"]["default_position"] for n in names], dtype=np.float64)
    dense = np.zeros((len(used), len(names)))
    for bone, pairs in weights.get("weights", weights).items():
        if bone not in names:
            continue
        arr = np.asarray(pairs, dtype=np.float64).reshape(-1, 2)
        vi = remap[arr[:, 0].astype(np.int64)]
        keep = vi >= 0
        dense[vi[keep], names.index(bone)] += arr[keep, 1]
    if np.any(dense.sum(1) <= 0):
        raise ValueError("some body vertices have no skin weights")
    sj = np.argsort(dense, axis=1)[:, -influences:]
    sw = np.take_along_axis(dense, sj, axis=1)
    sw /= sw.sum(axis=1, keepdims=True)
    floor = verts[:, 2].min()
    verts[:, 2] -= floor
    joints[:, 2] -= floor
    body = BodyMesh(
        rest_vertices=verts,
        faces=remap[faces].astype(np.int32),
        skin_joints=sj.astype(np.int64),
        skin_weights=sw,
        joint_names=tuple(names),
        parents=parents.astype(np.int64),
        rest_joints=joints,
        region=np.zeros(len(verts), np.uint8),
        rest_tips={},
    )
    return _dress(body)


def _topological(rig: Mapping[str, Any]) -> list[str]:
    """Bone names with every parent before its children, the root first."""
    out: list[str] = []
    pending = sorted(rig)
    while pending:
        ready = [n for n in pending if not rig[n]["parent"] or rig[n]["parent"] in out]
        if not ready:
            raise ValueError("rig has a cycle or an unknown parent")
        out.extend(ready)
        pending = [n for n in pending if n not in ready]
    return out


def _dress(body: BodyMesh) -> BodyMesh:
    """Assign clothing regions and find the link end points that are not joints."""
    names = np.array(body.joint_names, dtype=object)
    dom = names[body.dominant_joint]
    v = body.rest_vertices
    region = np.full(len(v), Region.SKIN, np.uint8)
    for jn, reg in _REGION_OF_JOINT.items():
        region[dom == jn] = reg
    head = body.rest_joints[body.joint("Head")]
    on_head = np.isin(dom, ["Head", "Neck1"])
    # Hair covers the crown and the back of the head; the face (towards -y) stays skin.
    hair = on_head & ((v[:, 2] > head[2] + 0.09) | ((v[:, 1] > head[1] + 0.03) & (v[:, 2] > head[2] - 0.02)))
    region[hair] = Region.HAIR
    tips = {"head_top": np.array([head[0], head[1], v[on_head, 2].max()])}
    for side in ("Left", "Right"):
        s = side[0].lower()
        wrist = body.rest_joints[body.joint(f"{side}Hand")]
        elbow = body.rest_joints[body.joint(f"{side}ForeArm")]
        d = (wrist - elbow) / np.linalg.norm(wrist - elbow)
        hand_v = v[np.isin(dom, [n for n, lk in _LINK_OF_JOINT.items() if lk == f"{s}_hand"])]
        reach = float(np.max((hand_v - wrist) @ d))
        tips[f"{s}_hand_tip"] = wrist + reach * d
        ankle = body.rest_joints[body.joint(f"{side}Foot")]
        toe_joint = body.rest_joints[body.joint(f"{side}ToeBase")]
        foot_v = v[np.isin(dom, [f"{side}Foot", f"{side}ToeBase"])]
        toe = foot_v[np.argmin(foot_v[:, 1])]  # most forward (-y) point of the shoe
        tips[f"{s}_toe_tip"] = np.array([toe_joint[0], toe[1], toe_joint[2]])
        del ankle
    return BodyMesh(**{**body.__dict__, "region": region, "rest_tips": tips})


@dataclass(frozen=True)
class BodyMotion:
    """The body posed for every frame: world rotation deltas from rest and joint positions."""

    rotations: F64  # (F, J, 3, 3) R_world(t) @ R_world(rest)^-1 per body joint
    joints: F64  # (F, J, 3) world positions, metres

    @property
    def frame_count(self) -> int:
        return int(self.joints.shape[0])


def rest_motion(body: BodyMesh) -> BodyMotion:
    """A one-frame motion holding the rest pose."""
    J = len(body.joint_names)
    return BodyMotion(np.broadcast_to(np.eye(3), (1, J, 3, 3)).copy(), body.rest_joints[None].copy())


def _min_rotation(a: F64, b: F64) -> F64:
    """The smallest rotation taking unit direction a onto unit direction b."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    if c < -1.0 + 1e-9:
        axis = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    out: F64 = np.eye(3) + vx + vx @ vx / (1.0 + c)
    return out


def retarget(
    motion: Motion,
    body: BodyMesh,
    center: bool = True,
    stage_radius_m: float | None = 0.8,
    joint_map: JointMap | None = None,
) -> BodyMotion:
    """Pose the body with a clip's world bone rotations.

    Each body joint takes the world rotation of the clip joint that `joint_map` (default:
    `map_joints(motion)`) says drives it, times a fixed rest alignment (ALIGN_BONES), so bone
    directions match the clip even where the rest poses differ; joints the clip lacks move rigidly
    with their parent. Joint positions follow by forward kinematics over the body's own bone lengths;
    the hips move with the clip's hips, scaled by the ratio of leg lengths. With `center`, the clip's
    mean floor position is moved to the origin and the lowest foot contact over the clip is put on
    the floor. With `stage_radius_m`, the root's floor position is softly limited to that radius
    (r -> R tanh(r / R)), so a clip that walks across a playground stays on the TI stage in view of
    the cameras; well inside the stage the motion is unchanged.

    Raises `NotHumanoidError` (a `MotionFormatError`) if the clip has no hips, two legs and two arms.
    """
    M = Y_UP_TO_Z_UP
    src = dict((joint_map or map_joints(motion)).joints)
    G = motion.global_transforms()  # (F, Js, 4, 4), file units
    Rs = np.einsum("ij,fkjl,ml->fkim", M, G[:, :, :3, :3], M)  # world (Z-up) rotations
    src_rest = motion.rest_positions() @ M.T
    align = dict(ALIGN_BONES)
    # Bones without a direction to align (pelvis, head) still need the clip's facing: clips
    # differ in which way the rest pose looks (CMU: -y here, DeepMimic: +x).
    face = _facing_alignment(body, src_rest, src)
    hands = _hand_alignments(motion, body, src, src_rest)
    F = motion.frame_count
    J = len(body.joint_names)
    rot = np.zeros((F, J, 3, 3))
    for j, name in enumerate(body.joint_names):
        if name not in src:
            p = int(body.parents[j])
            rot[:, j] = rot[:, p] if p >= 0 else np.eye(3)
            continue
        A, driver = hands.get(_LINK_OF_JOINT.get(name, ""), (face, src[name]))
        if name not in HAND_JOINTS:
            driver = src[name]  # the finger joints on a hand turn with their own clip joints
        child = align.get(name)
        if child is not None and child in src:
            A = _bone_alignment(
                body, j, body.rest_joints[body.joint(child)], src_rest, src[name], src_rest[src[child]], A
            )
        rot[:, j] = Rs[:, driver] @ A
    # Scale the root translation by leg length so stride and jump height fit the body.
    scale = _leg_length(body.rest_joints, body.joint) / max(_leg_length(src_rest, src.__getitem__), 1e-9)
    # The hips' world position: the root's for CMU and Biovision, but a Biped's pelvis hangs below Bip01.
    root = G[:, src["Hips"], :3, 3] @ M.T * scale
    pos = np.zeros((F, J, 3))
    pos[:, 0] = root - root[0] + body.rest_joints[0]
    for j in range(1, J):
        p = int(body.parents[j])
        pos[:, j] = pos[:, p] + rot[:, p] @ (body.rest_joints[j] - body.rest_joints[p])
    if center:
        pos[..., :2] -= pos[:, 0, :2].mean(axis=0)
        feet = [body.joint(n) for n in ("LeftFoot", "RightFoot", "LeftToeBase", "RightToeBase")]
        lift = pos[:, feet, 2] - body.rest_joints[feet, 2]
        pos[..., 2] -= lift.min()
    if stage_radius_m is not None:
        xy = pos[:, 0, :2]
        r = np.linalg.norm(xy, axis=1, keepdims=True)
        limited = stage_radius_m * np.tanh(r / stage_radius_m)
        pos[..., :2] += (xy * (limited / np.maximum(r, 1e-12)) - xy)[:, None, :]
    return BodyMotion(rotations=rot, joints=pos)


def _bone_alignment(
    body: BodyMesh, j: int, body_end: F64, src_rest: F64, s: int, src_end: F64, default: F64
) -> F64:
    """The rest alignment taking body joint j's bone (towards body_end) onto the clip joint s's bone
    (towards src_end), both at rest; `default` where either bone has no length."""
    d_src = src_end - src_rest[s]
    d_body = body_end - body.rest_joints[j]
    if np.linalg.norm(d_src) > 1e-9 and np.linalg.norm(d_body) > 1e-9:
        return _min_rotation(d_body, d_src)
    return default


def _hand_alignments(
    motion: Motion, body: BodyMesh, src: dict[str, int], src_rest: F64
) -> dict[str, tuple[F64, int]]:
    """Each hand link's rest alignment and the clip joint whose rotation turns it, by link name
    ("l_hand", "r_hand"); the hand and the finger joints on it take the alignment.

    A hand has no child joint in ALIGN_BONES, and aligned by the clip's facing alone it kept the
    body's A-pose rest angle against a forearm aligned to the clip's T-pose: every wrist bent by 59
    degrees (75 on the Biovision clip). The body's hand points from its wrist to its tip (along its
    forearm at rest); the clip's from its wrist to the farthest point the clip hangs on the hand
    (CMU: the LFingers End Site; Biovision: the wrist's End Site), and it turns with the joint that
    moves that point first (CMU: LeftFingerBase, whose child is the first off the wrist; Biovision:
    the wrist itself). A clip with nothing on its hand takes the forearm's alignment (its wrist is
    straight at rest, as in the BVH conventions) and the hand joint's rotation."""
    rest = motion.rest_positions()  # file frame; src_rest is the same turned Z-up
    out: dict[str, tuple[F64, int]] = {}
    for side in ("Left", "Right"):
        hand, fore = f"{side}Hand", f"{side}ForeArm"
        if hand not in src or fore not in src:
            continue
        h = src[hand]
        # (point at rest, the joint it hangs on) for the hand's joints and their End Sites.
        pts = [(rest[k], k) for k in range(motion.joint_count) if _is_ancestor(h, k, motion.parents)]
        pts += [
            (rest[k] + off, k)
            for name, off in motion.end_sites.items()
            if (k := motion.joint_index(name)) == h or _is_ancestor(h, k, motion.parents)
        ]
        jh, jf = body.joint(hand), body.joint(fore)
        fore_a = _bone_alignment(body, jf, body.rest_joints[jh], src_rest, src[fore], src_rest[h], np.eye(3))
        link = f"{side[0].lower()}_hand"
        if not pts:
            out[link] = (fore_a, h)
            continue
        far, owner = max(pts, key=lambda q: float(np.linalg.norm(q[0] - rest[h])))
        chain = [owner]
        while chain[-1] != h:
            chain.append(int(motion.parents[chain[-1]]))
        chain.reverse()  # h ... owner
        driver = next(
            (int(motion.parents[k]) for k in chain[1:] if np.linalg.norm(motion.offsets[k]) > 1e-9), owner
        )
        tip = body.rest_tips[f"{side[0].lower()}_hand_tip"]
        out[link] = (_bone_alignment(body, jh, tip, src_rest, h, Y_UP_TO_Z_UP @ far, fore_a), driver)
    return out


def _facing_alignment(body: BodyMesh, src_rest: F64, src: dict[str, int]) -> F64:
    """Rotation about the vertical taking the body's rest hip axis onto the clip's."""
    if "LeftUpLeg" not in src or "RightUpLeg" not in src:
        return np.eye(3)
    a = body.rest_joints[body.joint("LeftUpLeg")] - body.rest_joints[body.joint("RightUpLeg")]
    b = src_rest[src["LeftUpLeg"]] - src_rest[src["RightUpLeg"]]
    a[2] = b[2] = 0.0
    if np.linalg.norm(a) < 1e-9 or np.linalg.norm(b) < 1e-9:
        return np.eye(3)
    return _min_rotation(a, b)


def _leg_length(rest: F64, index: Any) -> float:
    hip, knee, ankle = (rest[index(n)] for n in ("LeftUpLeg", "LeftLeg", "LeftFoot"))
    return float(np.linalg.norm(knee - hip) + np.linalg.norm(ankle - knee))


def skinning_transforms(body: BodyMesh, rotations: F64, joints: F64) -> tuple[F64, F64]:
    """Per-joint skinning transforms for one frame: x' = R_j x + t_j with t_j = p_j - R_j rest_j."""
    t = joints - np.einsum("jab,jb->ja", rotations, body.rest_joints)
    return rotations, t


def skin(body: BodyMesh, rotations: F64, joints: F64) -> F64:
    """Linear blend skinning of the rest mesh for one frame.

    rotations: (J, 3, 3) world rotation deltas; joints: (J, 3) world joint positions.
    Returns (V, 3) posed vertices, metres, world frame.
    """
    R, t = skinning_transforms(body, rotations, joints)
    Rv = np.einsum("vk,vkab->vab", body.skin_weights, R[body.skin_joints])
    tv = np.einsum("vk,vka->va", body.skin_weights, t[body.skin_joints])
    out: F64 = np.einsum("vab,vb->va", Rv, body.rest_vertices) + tv
    return out


def vertex_normals(vertices: F64, faces: npt.NDArray[np.int32]) -> F64:
    """(V, 3) unit area-weighted vertex normals."""
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    fn = np.cross(b - a, c - a)
    n = np.zeros_like(vertices)
    for k in range(3):
        for d in range(3):
            n[:, d] += np.bincount(faces[:, k], weights=fn[:, d], minlength=len(vertices))
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    out: F64 = np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)
    return out


def tracked_points(body: BodyMesh, motion: BodyMotion, frame: int) -> dict[str, F64]:
    """World positions of every named skeleton end point (joints and tips) at one frame."""
    out: dict[str, F64] = {}
    rot, pos = motion.rotations[frame], motion.joints[frame]
    for _, _, jname, ename in LINK_TABLE:
        for n in (jname, ename):
            if n in out:
                continue
            if n in body.rest_tips:
                owner = body.joint(_TIP_OWNER[n])
                out[n] = pos[owner] + rot[owner] @ (body.rest_tips[n] - body.rest_joints[owner])
            else:
                out[n] = pos[body.joint(n)].copy()
    return out


_TIP_OWNER = {
    "head_top": "Head",
    "l_hand_tip": "LeftHand",
    "r_hand_tip": "RightHand",
    "l_toe_tip": "LeftFoot",
    "r_toe_tip": "RightFoot",
}

TRACKED_POINT_NAMES: tuple[str, ...] = tuple(
    dict.fromkeys(n for _, _, j, e in LINK_TABLE for n in (j, e)).keys()
)


def link_of_vertex(body: BodyMesh) -> I64:
    """(V,) index into LINK_TABLE of the link each rest vertex belongs to (its dominant joint's link)."""
    link_index = {row[0]: i for i, row in enumerate(LINK_TABLE)}
    lut = np.array([link_index[_LINK_OF_JOINT.get(n, "pelvis")] for n in body.joint_names], np.int64)
    out: I64 = lut[body.dominant_joint]
    return out


def initial_skeleton(body: BodyMesh, motion: BodyMotion, frame: int = 0) -> Skeleton:
    """The 15-link cylinder skeleton at one frame, with radii measured from the body surface."""
    pts = tracked_points(body, motion, frame)
    owner = link_of_vertex(body)
    links = []
    names = [row[0] for row in LINK_TABLE]
    rest = tracked_points(body, rest_motion(body), 0)
    for i, (name, parent, jname, ename) in enumerate(LINK_TABLE):
        j0, j1 = rest[jname], rest[ename]
        axis = j1 - j0
        length = float(np.linalg.norm(axis))
        v = body.rest_vertices[owner == i] - j0
        along = v @ axis / length
        radial = np.linalg.norm(v - np.outer(along, axis / length), axis=1)
        inside = (along > 0.1 * length) & (along < 0.9 * length)
        radius = float(np.median(radial[inside] if inside.sum() > 10 else radial))
        d = pts[ename] - pts[jname]
        links.append(
            Link(
                name=name,
                parent=names.index(parent) if parent else -1,
                joint_m=pts[jname],
                axis=d,
                length_m=float(np.linalg.norm(d)),
                radius_m=radius,
                joint_name=jname,
                end_name=ename,
            )
        )
    return Skeleton(tuple(links))


def link_poses(body: BodyMesh, motion: BodyMotion, skeleton0: Skeleton) -> F64:
    """(F, L, 4, 4) ground-truth T_world_link per frame, starting from the frame-0 link frames."""
    F = motion.frame_count
    out = np.zeros((F, len(skeleton0), 4, 4))
    out[:, :, 3, 3] = 1.0
    for i, (lk, row) in enumerate(zip(skeleton0.links, LINK_TABLE, strict=True)):
        j = body.joint(row[2])
        T0 = lk.frame()
        dR = motion.rotations[:, j] @ motion.rotations[0, j].T
        out[:, i, :3, :3] = dR @ T0[:3, :3]
        out[:, i, :3, 3] = motion.joints[:, j]
    return out
