"""Which joint of a motion clip drives which joint of the body's CMU-named rig.

Clips name their joints by many conventions: CMU's ``LeftUpLeg``, Biovision's ``LeftHip``, Mixamo's
``mixamorig:LeftUpLeg``, 3ds Max Biped's ``Bip01 L Thigh``, Unreal's ``thigh_l``, Poser's ``lThigh``.
The same word can mean different bones: ``LeftShoulder`` is the clavicle for CMU and Mixamo but the
upper arm for Biovision (whose clavicle is ``LeftCollar``), and ``Spine1`` is the chest for CMU but the
middle of the back for Mixamo.  So names are read through one alias table per convention, never word
by word.

The map is decided by names first: every table in ``CONVENTIONS`` is tried, and the one that names the
most joints wins, provided its map is a humanoid the hierarchy agrees with (hips above each leg's hip,
knee, ankle, toes in that order; each arm's clavicle, shoulder, elbow, wrist in order; the spine and
neck in order; the four limbs in separate subtrees).  Where no table names a complete humanoid, the map
is decided by structure alone, from the hierarchy's topology, bone lengths and the rest pose's geometry
(``map_by_structure``).  A clip whose names are replaced by meaningless ones therefore still maps as
its named original does, as long as its rest pose is an upright person.

The module is pure: a ``Motion`` in, a ``JointMap`` out; nothing is read or printed.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from itertools import pairwise
from types import MappingProxyType
from typing import Final

import numpy as np
import numpy.typing as npt

from skelcomp_core.synth.motion import Motion, MotionFormatError

FloatArray = npt.NDArray[np.float64]

__all__ = [
    "CONVENTIONS",
    "REQUIRED_JOINTS",
    "RIG_JOINTS",
    "Convention",
    "JointMap",
    "NotHumanoidError",
    "map_by_names",
    "map_by_structure",
    "map_joints",
    "name_key",
]

_SIDES: Final[tuple[tuple[str, str], ...]] = (("Left", "L"), ("Right", "R"))


def _both_sides(*templates: str) -> tuple[str, ...]:
    # "{S}" is the side word (Left/Right), "{s}" its letter (L/R): CMU writes LeftUpLeg but LHipJoint.
    return tuple(t.format(S=word, s=letter) for word, letter in _SIDES for t in templates)


#: The body rig's joints (CMU names) that a clip can drive; the rig's others (fingers) follow their parent.
RIG_JOINTS: Final[tuple[str, ...]] = (
    "Hips",
    "LowerBack",
    "Spine",
    "Spine1",
    "Neck",
    "Neck1",
    "Head",
    *_both_sides(
        "{s}HipJoint",
        "{S}UpLeg",
        "{S}Leg",
        "{S}Foot",
        "{S}ToeBase",
        "{S}Shoulder",
        "{S}Arm",
        "{S}ForeArm",
        "{S}Hand",
        "{S}FingerBase",
        "{s}Thumb",
    ),
)

#: What a clip must drive to be followed: the hips, and hip, knee, ankle, shoulder, elbow, wrist per side.
REQUIRED_JOINTS: Final[tuple[str, ...]] = (
    "Hips",
    *_both_sides("{S}UpLeg", "{S}Leg", "{S}Foot", "{S}Arm", "{S}ForeArm", "{S}Hand"),
)

# Chains of rig joints from the body's root outwards: the joints a map names must descend in this order.
_CHAINS: Final[tuple[tuple[str, ...], ...]] = (
    ("Hips", "LowerBack", "Spine", "Spine1", "Neck", "Neck1", "Head"),
    *(
        tuple(t.format(S=word, s=letter) for t in chain)
        for word, letter in _SIDES
        for chain in (
            ("Hips", "{s}HipJoint", "{S}UpLeg", "{S}Leg", "{S}Foot", "{S}ToeBase"),
            ("Hips", "{S}Shoulder", "{S}Arm", "{S}ForeArm", "{S}Hand", "{S}FingerBase"),
            ("{S}Hand", "{s}Thumb"),
        )
    ),
)
_LIMB_ROOTS: Final[tuple[str, ...]] = _both_sides("{S}UpLeg", "{S}Arm")


class NotHumanoidError(MotionFormatError):
    """The clip's skeleton is not a person the body can follow; the message says what is missing."""


@dataclass(frozen=True)
class Convention:
    """One joint naming convention, as keys of ``name_key``.

    Attributes:
        name: what the convention is called in ``JointMap.method`` (``"Mixamo"``).
        center: unsided part key -> rig joint (``"spine2"`` -> ``"Spine1"`` for Mixamo).
        sided: sided part key -> rig joint template, ``{S}`` = Left/Right, ``{s}`` = L/R
            (``"thigh"`` -> ``"{S}UpLeg"`` for Biped).
    """

    name: str
    center: Mapping[str, str]
    sided: Mapping[str, str]

    def __post_init__(self) -> None:
        rig = set(RIG_JOINTS)
        targets = [*self.center.values(), *(t.format(S="Left", s="L") for t in self.sided.values())]
        unknown = sorted(set(targets) - rig)
        if unknown:
            raise ValueError(f"convention {self.name!r} maps to joints the rig lacks: {unknown}")
        object.__setattr__(self, "center", MappingProxyType(dict(self.center)))
        object.__setattr__(self, "sided", MappingProxyType(dict(self.sided)))

    def rig_joint(self, name: str) -> str | None:
        """The rig joint a clip joint called ``name`` drives under this convention, or None."""
        side, part = name_key(name)
        if side is None:
            return self.center.get(part)
        template = self.sided.get(part)
        return None if template is None else template.format(S=side, s=side[0])


#: Alias tables, tried in this order (the first wins a tie in the number of joints named).  Spines are
#: mapped by where the bones are, not by the words: the rig's Spine1 is the chest the arms hang from,
#: Spine the joint below it, LowerBack the one at the small of the back.
CONVENTIONS: Final[tuple[Convention, ...]] = (
    Convention(  # the cgspeed conversion of the CMU database; also DeepMimic after parse_deepmimic
        "CMU",
        {n.lower(): n for n in ("Hips", "LowerBack", "Spine", "Spine1", "Neck", "Neck1", "Head")},
        {
            "hipjoint": "{s}HipJoint",
            "upleg": "{S}UpLeg",
            "leg": "{S}Leg",
            "foot": "{S}Foot",
            "toebase": "{S}ToeBase",
            "shoulder": "{S}Shoulder",
            "arm": "{S}Arm",
            "forearm": "{S}ForeArm",
            "hand": "{S}Hand",
            "fingerbase": "{S}FingerBase",
            "thumb": "{s}Thumb",
        },
    ),
    Convention(  # Biovision's original BVH (Hips, LeftHip, LeftKnee ...), e.g. assimp's Boxing_Toes.bvh
        "Biovision",
        {
            "hips": "Hips",
            "ab": "Spine",
            "abdomen": "Spine",
            "chest": "Spine1",
            "neck": "Neck",
            "head": "Head",
        },
        {
            "hip": "{S}UpLeg",
            "upleg": "{S}UpLeg",
            "knee": "{S}Leg",
            "lowleg": "{S}Leg",
            "ankle": "{S}Foot",
            "foot": "{S}Foot",
            "toe": "{S}ToeBase",
            "toes": "{S}ToeBase",
            "collar": "{S}Shoulder",
            "shoulder": "{S}Arm",
            "uparm": "{S}Arm",
            "elbow": "{S}ForeArm",
            "lowarm": "{S}ForeArm",
            "wrist": "{S}Hand",
            "hand": "{S}Hand",
        },
    ),
    Convention(  # Adobe Mixamo (and MotionBuilder HumanIK), with or without the "mixamorig:" namespace
        "Mixamo",
        {
            "hips": "Hips",
            "spine": "LowerBack",
            "spine1": "Spine",
            "spine2": "Spine1",
            "neck": "Neck",
            "head": "Head",
        },
        {
            "upleg": "{S}UpLeg",
            "leg": "{S}Leg",
            "foot": "{S}Foot",
            "toebase": "{S}ToeBase",
            "shoulder": "{S}Shoulder",
            "arm": "{S}Arm",
            "forearm": "{S}ForeArm",
            "hand": "{S}Hand",
        },
    ),
    Convention(  # 3ds Max Biped, "Bip01 L Thigh" (the "Bip01"/"Bip001" prefix is dropped by name_key)
        "Biped",
        {
            "pelvis": "Hips",
            "spine": "LowerBack",
            "spine1": "Spine",
            "spine2": "Spine1",
            "neck": "Neck",
            "neck1": "Neck1",
            "head": "Head",
        },
        {
            "thigh": "{S}UpLeg",
            "calf": "{S}Leg",
            "foot": "{S}Foot",
            "toe0": "{S}ToeBase",
            "clavicle": "{S}Shoulder",
            "upperarm": "{S}Arm",
            "forearm": "{S}ForeArm",
            "hand": "{S}Hand",
        },
    ),
    Convention(  # Unreal Engine's mannequin, "thigh_l", "spine_01"
        "Unreal",
        {
            "pelvis": "Hips",
            "spine01": "LowerBack",
            "spine02": "Spine",
            "spine03": "Spine1",
            "neck01": "Neck",
            "head": "Head",
        },
        {
            "thigh": "{S}UpLeg",
            "calf": "{S}Leg",
            "foot": "{S}Foot",
            "ball": "{S}ToeBase",
            "clavicle": "{S}Shoulder",
            "upperarm": "{S}Arm",
            "lowerarm": "{S}ForeArm",
            "hand": "{S}Hand",
        },
    ),
    Convention(  # Poser and DAZ figures' BVH export: "hip", "abdomen", "lThigh", "lShldr"; DAZ Genesis
        # splits limbs into bend and twist joints ("lShldrBend", "lShldrTwist"): the bend joints drive the
        # rig, the twists follow (their turn reaches the rig through the next joint's world rotation).
        "Poser",
        {
            "hip": "Hips",
            "abdomen": "Spine",
            "chest": "Spine1",
            "neck": "Neck",
            "head": "Head",
            "abdomenlower": "LowerBack",
            "abdomenupper": "Spine",
            "chestupper": "Spine1",
            "necklower": "Neck",
            "neckupper": "Neck1",
        },
        {
            "thigh": "{S}UpLeg",
            "thighbend": "{S}UpLeg",
            "shin": "{S}Leg",
            "foot": "{S}Foot",
            "toe": "{S}ToeBase",
            "collar": "{S}Shoulder",
            "shldr": "{S}Arm",
            "shldrbend": "{S}Arm",
            "forearm": "{S}ForeArm",
            "forearmbend": "{S}ForeArm",
            "hand": "{S}Hand",
        },
    ),
)

_NAMESPACE_RE: Final[re.Pattern[str]] = re.compile(r"^.*[:|]")  # "mixamorig:", Maya paths "a|b|"
_BIPED_RE: Final[re.Pattern[str]] = re.compile(r"^bip0*1(?:[\s_]+|$)", re.IGNORECASE)
_SIDE_WORD_RE: Final[re.Pattern[str]] = re.compile(r"^(left|right)[\s_.\-]*(.+)$", re.IGNORECASE)
# A side letter needs a separator or a capital after it, so "LowerBack" and "Ribs" stay unsided.
_SIDE_LETTER_RE: Final[re.Pattern[str]] = re.compile(r"^([LlRr])(?:[\s_.\-]+|(?=[A-Z]))(.+)$")
_SIDE_SUFFIX_RE: Final[re.Pattern[str]] = re.compile(r"^(.+?)[\s_.\-]+(left|right|l|r)$", re.IGNORECASE)


def name_key(name: str) -> tuple[str | None, str]:
    """(side, part) of a joint name: side ``"Left"``, ``"Right"`` or None, part lower-case alphanumerics.

    Drops a namespace (``mixamorig:``, ``Armature|``) and Biped's ``Bip01 `` prefix, then reads the side
    from a prefix (``Left``, ``L_``, ``L ``, ``lShldr``) or a suffix (``_l``, ``.L``, ``_Right``):
    ``"mixamorig:LeftUpLeg"`` -> ``("Left", "upleg")``, ``"Bip01 R Calf"`` -> ``("Right", "calf")``,
    ``"upperarm_l"`` -> ``("Left", "upperarm")``, ``"Spine1"`` -> ``(None, "spine1")``.
    """
    bare = _BIPED_RE.sub("", _NAMESPACE_RE.sub("", name.strip()))
    side: str | None = None
    for pattern, side_group, part_group in (
        (_SIDE_WORD_RE, 1, 2),
        (_SIDE_LETTER_RE, 1, 2),
        (_SIDE_SUFFIX_RE, 2, 1),
    ):
        m = pattern.match(bare)
        if m is not None:
            side = "Left" if m.group(side_group)[0] in "lL" else "Right"
            bare = m.group(part_group)
            break
    return side, re.sub(r"[^0-9a-z]", "", bare.lower())


@dataclass(frozen=True)
class JointMap:
    """Which clip joint drives each rig joint, and how that was decided.

    Attributes:
        joints: rig (CMU) joint name -> index of the clip joint that drives it.  Rig joints absent here
            move rigidly with their parent.  Always holds ``REQUIRED_JOINTS``.
        method: ``"names (<convention>)"`` or ``"structure"``.
    """

    joints: Mapping[str, int]
    method: str

    def __post_init__(self) -> None:
        missing = [n for n in REQUIRED_JOINTS if n not in self.joints]
        if missing:
            raise ValueError(f"a joint map needs {missing}")
        object.__setattr__(self, "joints", MappingProxyType({n: int(i) for n, i in self.joints.items()}))

    def names(self, motion: Motion) -> dict[str, str]:
        """Rig joint name -> the clip joint's name (for messages and provenance)."""
        return {rig: motion.joint_names[i] for rig, i in self.joints.items()}


def map_joints(motion: Motion) -> JointMap:
    """The rig joints a clip drives: by names if a convention names a humanoid, else by structure.

    Raises:
        NotHumanoidError: neither names nor structure find hips, two legs and two arms; the one-line
            message says what was missing.
    """
    by_names = map_by_names(motion.joint_names, motion.parents)
    if by_names is not None:
        return by_names
    try:
        return map_by_structure(motion)
    except NotHumanoidError as exc:
        known = ", ".join(c.name for c in CONVENTIONS)
        raise NotHumanoidError(
            f"{exc}, and no naming convention ({known}) names its hips, legs and arms"
        ) from None


def map_by_names(joint_names: Sequence[str], parents: npt.ArrayLike) -> JointMap | None:
    """The map of the convention that names the most joints consistently with the tree, or None.

    ``parents`` is the ``(J,)`` parent index of each joint (-1 for the root), parents first.  A
    convention's map counts only if it holds ``REQUIRED_JOINTS``, every ``_CHAINS`` chain descends in
    order and the four limbs lie in separate subtrees.  A rig joint two clip joints claim goes to the
    first in file order (parents come first).
    """
    parent = np.asarray(parents, dtype=np.int64)
    best: JointMap | None = None
    for convention in CONVENTIONS:
        joints: dict[str, int] = {}
        for i, name in enumerate(joint_names):
            rig = convention.rig_joint(name)
            if rig is not None and rig not in joints:
                joints[rig] = i
        if best is not None and len(joints) <= len(best.joints):
            continue
        if _consistent(joints, parent):
            best = JointMap(joints, f"names ({convention.name})")
    return best


def _is_ancestor(a: int, b: int, parent: npt.NDArray[np.int64]) -> bool:
    """True if joint ``a`` is a proper ancestor of joint ``b``."""
    while b >= 0:
        b = int(parent[b])
        if b == a:
            return True
    return False


def _consistent(joints: Mapping[str, int], parent: npt.NDArray[np.int64]) -> bool:
    if any(n not in joints for n in REQUIRED_JOINTS):
        return False
    for chain in _CHAINS:
        present = [joints[n] for n in chain if n in joints]
        if not all(_is_ancestor(a, b, parent) for a, b in pairwise(present)):
            return False
    roots = [joints[n] for n in _LIMB_ROOTS]
    return not any(
        a == b or _is_ancestor(a, b, parent) or _is_ancestor(b, a, parent)
        for k, a in enumerate(roots)
        for b in roots[k + 1 :]
    )


# =========================================================================================== structure
#: A leg's tip is on the floor if it is within this share of the skeleton's height of the lowest tip.
_FLOOR_SHARE: Final[float] = 0.15
#: Two floor chains are separate legs only if they part at least this share of the height above the floor
#: (the pelvis, ~0.5; two tips of one foot part at the ankle, < 0.1).
_FORK_SHARE: Final[float] = 0.3
#: An arm reaches at least this share of the height from the spine joint it hangs from (a real one ~0.45).
_ARM_SHARE: Final[float] = 0.2


class _Tree:
    """A clip's rest skeleton as a tree: children, rest positions, tips and longest paths (file units)."""

    def __init__(self, motion: Motion) -> None:
        n = motion.joint_count
        self.parent = np.asarray(motion.parents, dtype=np.int64)
        self.children: list[list[int]] = [[] for _ in range(n)]
        for j in range(1, n):
            self.children[int(self.parent[j])].append(j)
        self.pos = motion.rest_positions()
        self.end = {motion.joint_index(name): off for name, off in motion.end_sites.items()}
        self.up = np.zeros(3)
        self.up["xyz".index(motion.up_axis)] = 1.0
        self.height = max(motion.rest_height(), 1e-12)
        # Longest path from each joint down to a tip (End Site or leaf joint), children after parents.
        self.reach = np.zeros(n)
        self.next: list[int | None] = [None] * n
        for j in range(n - 1, -1, -1):
            best = float(np.linalg.norm(self.end[j])) if j in self.end else -1.0
            for c in self.children[j]:
                length = float(np.linalg.norm(motion.offsets[c])) + self.reach[c]
                if length > best:
                    best, self.next[j] = length, c
            self.reach[j] = max(best, 0.0)

    def h(self, point: FloatArray) -> float:
        """Height of a rest point along the up axis, file units."""
        return float(point @ self.up)

    def tip(self, j: int) -> FloatArray:
        """A leaf's tip: its End Site if it has one, else the joint."""
        out: FloatArray = self.pos[j] + self.end[j] if j in self.end else self.pos[j]
        return out

    def leaves(self) -> list[int]:
        return [j for j, c in enumerate(self.children) if not c]

    def ancestors(self, j: int) -> list[int]:
        """``j`` and its ancestors, ``j`` first."""
        out = [j]
        while self.parent[out[-1]] >= 0:
            out.append(int(self.parent[out[-1]]))
        return out

    def lca(self, *joints: int) -> int:
        common = set(self.ancestors(joints[0]))
        for j in joints[1:]:
            common &= set(self.ancestors(j))
        return next(a for a in self.ancestors(joints[0]) if a in common)

    def path(self, top: int, j: int) -> list[int]:
        """Joints from ``top`` (exclusive) down to ``j`` (inclusive); ``top`` is an ancestor of ``j``."""
        up = self.ancestors(j)
        return up[: up.index(top)][::-1]

    def longest(self, j: int) -> list[int]:
        """``j`` and the joints on the longest path below it."""
        out = [j]
        while (nxt := self.next[out[-1]]) is not None:
            out.append(nxt)
        return out

    def subtree_points(self, j: int) -> FloatArray:
        """Rest joints and End Sites strictly below ``j``, ``(N, 3)``."""
        points = []
        stack = list(self.children[j])
        if j in self.end:
            points.append(self.tip(j))
        while stack:
            k = stack.pop()
            points.append(self.pos[k])
            if k in self.end:
                points.append(self.pos[k] + self.end[k])
            stack.extend(self.children[k])
        return np.array(points).reshape(-1, 3)


def map_by_structure(motion: Motion) -> JointMap:
    """The rig joints a clip drives, found from its hierarchy and rest pose alone (names are ignored).

    The rest pose must be an upright person (Y up unless ``Motion.up_axis`` says otherwise, T-, A- or
    arms-down pose):

    * Legs are the two chains whose tips reach the floor (within 15% of the height of the lowest tip)
      and part at least 30% of the height above it.  Along each, the thigh and shin are the two
      consecutive bones of greatest total length: their joints are hip, knee and ankle, the next joint
      is the toes and a joint between the hips and the hip joint is CMU's ``LHipJoint``.
    * The hips are where the legs and the spine part; the head is the highest tip of the rest.
    * Arms are the two chains that reach furthest off the spine between hips and head.  Along each
      arm's longest path the wrist is the first joint that branches (fingers), else the last joint;
      the two joints before it are elbow and shoulder, and one more is the clavicle.  A wrist with two
      children has a finger base (on the longest path) and a thumb.
    * The spine joints between the hips and the chest (where the arms hang) become LowerBack and Spine,
      those between the chest and the head Neck and Neck1.
    * Left is ``up x forward``, forward being where the toes point from the ankles.

    Raises:
        NotHumanoidError: no two legs, no head above the hips, no two arms, a limb of fewer than three
            joints, or no forward (feet without toes) to tell left from right.
    """
    t = _Tree(motion)
    height = t.height
    legs = _find_legs(t)
    fork = t.lca(*legs)
    leg_roots = {t.path(fork, tip)[0] for tip in legs}
    above = [j for j in t.leaves() if not any(r in t.ancestors(j) for r in leg_roots)]
    if not above:
        raise NotHumanoidError("not a humanoid skeleton: nothing but the two legs (no spine, head or arms)")
    head = max(above, key=lambda j: t.h(t.tip(j)))
    hips = t.lca(legs[0], legs[1], head)
    if t.h(t.tip(head)) - t.h(t.pos[hips]) < _ARM_SHARE * height or head == hips:
        raise NotHumanoidError("not a humanoid skeleton: no spine and head above the hips")
    spine = t.path(hips, head)

    joints: dict[str, int] = {"Hips": hips}
    forward = np.zeros(3)
    legs_found = []
    for tip in legs:
        top = t.path(fork, tip)[0]  # the first joint of this leg alone
        leg = _leg(t, t.path(hips, top) + t.longest(top)[1:], top)
        legs_found.append(leg)
        toe_points = t.subtree_points(leg["{S}Foot"])
        if len(toe_points):
            ankle = t.pos[leg["{S}Foot"]]
            far = toe_points[np.argmax(np.linalg.norm(toe_points - ankle, axis=1))] - ankle
            forward += far - (far @ t.up) * t.up
    if np.linalg.norm(forward) < 0.02 * height:
        raise NotHumanoidError("not a humanoid skeleton: the feet have no toes to tell front from back")
    left = np.cross(t.up, forward / np.linalg.norm(forward))

    arms = _find_arms(t, spine, leg_roots)
    chest = min((a[0] for a in arms), key=spine.index)
    for limbs, first in ((legs_found, "{S}UpLeg"), ([a[1] for a in arms], "{S}Arm")):
        lateral = [float((t.pos[limb[first]] - t.pos[hips]) @ left) for limb in limbs]
        if abs(lateral[0] - lateral[1]) < 1e-6 * height:
            raise NotHumanoidError(
                f"not a humanoid skeleton: cannot tell the left {first[3:].lower()} from the right"
            )
        order = (0, 1) if lateral[0] > lateral[1] else (1, 0)
        for (word, letter), k in zip(_SIDES, order, strict=True):
            joints.update({role.format(S=word, s=letter): j for role, j in limbs[k].items()})

    between = spine[: spine.index(chest)]
    neck = spine[spine.index(chest) + 1 : -1]
    joints["Spine1"] = chest
    joints["Head"] = head
    if between:
        joints["Spine"] = between[-1]
    if len(between) >= 2:
        joints["LowerBack"] = between[0]
    if neck:
        joints["Neck"] = neck[0]
    if len(neck) >= 2:
        joints["Neck1"] = neck[-1]
    return JointMap(joints, "structure")


def _find_legs(t: _Tree) -> tuple[int, int]:
    """The two leaves whose tips reach the floor on separate legs."""
    leaves = sorted(t.leaves(), key=lambda j: t.h(t.tip(j)))
    floor = t.h(t.tip(leaves[0]))
    legs = [leaves[0]]
    for j in leaves[1:]:
        if t.h(t.tip(j)) - floor > _FLOOR_SHARE * t.height:
            break
        if all(t.h(t.pos[t.lca(j, k)]) - floor >= _FORK_SHARE * t.height for k in legs):
            legs.append(j)
    if len(legs) != 2:
        found = "only one chain reaches" if len(legs) == 1 else f"{len(legs)} separate chains reach"
        raise NotHumanoidError(
            f"not a humanoid skeleton: {found} the floor in the rest pose (two legs needed)"
        )
    return legs[0], legs[1]


def _leg(t: _Tree, chain: list[int], own_top: int) -> dict[str, int]:
    """Rig role templates -> joint for one leg; ``chain`` runs from below the hips to the leg's tip
    and ``own_top`` is its first joint not shared with the other leg."""
    if len(chain) < 3:
        raise NotHumanoidError(
            "not a humanoid skeleton: a leg has fewer than three joints (hip, knee, ankle)"
        )
    bone = [float(np.linalg.norm(t.pos[j] - t.pos[int(t.parent[j])])) for j in chain]
    upper = max(range(len(chain) - 2), key=lambda i: bone[i + 1] + bone[i + 2])
    out = {"{S}UpLeg": chain[upper], "{S}Leg": chain[upper + 1], "{S}Foot": chain[upper + 2]}
    if upper + 3 < len(chain):
        out["{S}ToeBase"] = chain[upper + 3]
    own = chain[chain.index(own_top) :]
    if upper >= 1 and chain[upper - 1] in own:
        out["{s}HipJoint"] = chain[upper - 1]
    return out


def _find_arms(t: _Tree, spine: list[int], leg_roots: set[int]) -> list[tuple[int, dict[str, int]]]:
    """(spine joint, role templates -> joint) for the two chains reaching furthest off the spine."""
    offs = [
        (t.reach[c] + float(np.linalg.norm(t.pos[c] - t.pos[p])), p, c)
        for p in spine[:-1]
        for c in t.children[p]
        if c not in spine and c not in leg_roots
    ]
    offs.sort(reverse=True)
    long_enough = [o for o in offs if o[0] >= _ARM_SHARE * t.height]
    if len(long_enough) < 2:
        n = len(long_enough)
        raise NotHumanoidError(
            f"not a humanoid skeleton: {n} chain{'' if n == 1 else 's'} longer than {_ARM_SHARE:.0%} of the "
            f"height branch{'es' if n == 1 else ''} off the spine (two arms needed)"
        )
    arms = []
    for _, p, c in long_enough[:2]:
        chain = t.longest(c)
        wrist = next((i for i, j in enumerate(chain) if len(t.children[j]) >= 2), len(chain) - 1)
        if wrist < 2:
            raise NotHumanoidError(
                "not a humanoid skeleton: an arm has fewer than three joints (shoulder, elbow, wrist)"
            )
        roles = {"{S}Arm": chain[wrist - 2], "{S}ForeArm": chain[wrist - 1], "{S}Hand": chain[wrist]}
        if wrist >= 3:
            roles["{S}Shoulder"] = chain[wrist - 3]
        hand_children = t.children[chain[wrist]]
        if len(hand_children) == 2 and wrist + 1 < len(chain):
            roles["{S}FingerBase"] = chain[wrist + 1]
            roles["{s}Thumb"] = next(c for c in hand_children if c != chain[wrist + 1])
        arms.append((p, roles))
    return arms
