"""Skeletal motion clips: a joint tree with per-frame local rotations and root positions.

Readers for BVH (any hierarchy, any channel layout) and for DeepMimic ``humanoid3d_*.txt`` clips (skeleton
from pybullet's ``humanoid.urdf``).  The module is pure: parsers take the file's *text*, every function
returns arrays, nothing opens files, prints or reads the clock.

Conventions used throughout
---------------------------
* Frames are right-handed.  ``local_rotations[f, j]`` maps vectors expressed in joint ``j``'s frame into
  its parent's frame (for the root: into the world frame), so ``world_from_joint = world_from_parent @
  [R | t]`` with ``t`` the joint's translation in its parent frame (its OFFSET, or per-frame position
  channels for BVH joints that have them).
* Lengths are in *file units* unless a name ends in ``_m``; ``Motion.unit_m`` converts to metres.
* Times are in seconds; frame ``i`` is at ``i * frame_time_s``.
"""

from __future__ import annotations

import json
import math
import re
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from decimal import Decimal, InvalidOperation
from types import MappingProxyType
from typing import Final, TypeVar

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

__all__ = [
    "CANONICAL_NAMES",
    "CMU_UNIT_M",
    "DEEPMIMIC_LAYOUT",
    "DEEPMIMIC_URDF_SCALE",
    "UNIT_CONVENTIONS_M",
    "Motion",
    "MotionFormatError",
    "parse_bvh",
    "parse_deepmimic",
]

#: Metres per unit of the CMU BVH conversion (the ASF "length" scale of 0.45 inch units).
CMU_UNIT_M: Final[float] = 0.0254 / 0.45

#: Length conventions the BVH unit guess chooses from (name -> metres per file unit).
UNIT_CONVENTIONS_M: Final[Mapping[str, float]] = MappingProxyType(
    {"cmu": CMU_UNIT_M, "cm": 0.01, "m": 1.0, "inch": 0.0254, "mm": 0.001}
)

#: Height (metres) the unit guess aims for: a typical adult's rest-skeleton extent.
_TARGET_HEIGHT_M: Final[float] = 1.6

#: DeepMimic joint name (as in humanoid.urdf) -> CMU-style name, so one retarget table serves both sources.
#: ``right_wrist``/``left_wrist`` are fixed URDF joints; they become rotation-free joints named like CMU's
#: wrist joints.  DeepMimic has a single spine joint (``chest``, 0.24 m above the pelvis, parent of the
#: shoulders and neck), which matches CMU's ``Spine1`` in both height and topology.  Its ``neck`` joint is
#: the base of the neck and carries the head.
CANONICAL_NAMES: Final[Mapping[str, str]] = MappingProxyType(
    {
        "root": "Hips",
        "chest": "Spine1",
        "neck": "Neck",
        "right_hip": "RightUpLeg",
        "right_knee": "RightLeg",
        "right_ankle": "RightFoot",
        "right_shoulder": "RightArm",
        "right_elbow": "RightForeArm",
        "right_wrist": "RightHand",
        "left_hip": "LeftUpLeg",
        "left_knee": "LeftLeg",
        "left_ankle": "LeftFoot",
        "left_shoulder": "LeftArm",
        "left_elbow": "LeftForeArm",
        "left_wrist": "LeftHand",
    }
)

#: Per-frame layout of a DeepMimic humanoid frame after ``[dt, root xyz (3), root quat wxyz (4)]``:
#: (URDF joint name, number of values); 4 = quaternion (w, x, y, z), 1 = angle in radians about the URDF
#: joint axis.  8 * 4 + 4 * 1 = 36, so a frame has 1 + 3 + 4 + 36 = 44 values.
DEEPMIMIC_LAYOUT: Final[tuple[tuple[str, int], ...]] = (
    ("chest", 4),
    ("neck", 4),
    ("right_hip", 4),
    ("right_knee", 1),
    ("right_ankle", 4),
    ("right_shoulder", 4),
    ("right_elbow", 1),
    ("left_hip", 4),
    ("left_knee", 1),
    ("left_ankle", 4),
    ("left_shoulder", 4),
    ("left_elbow", 1),
)
_DEEPMIMIC_FRAME_LEN: Final[int] = 8 + sum(n for _, n in DEEPMIMIC_LAYOUT)

#: pybullet's humanoid.urdf is authored 4x life size (pybullet loads it with ``globalScaling=0.25``), while
#: the root positions in the clips are real metres.
DEEPMIMIC_URDF_SCALE: Final[float] = 4.0

_AXES: Final[Mapping[str, int]] = MappingProxyType({"x": 0, "y": 1, "z": 2})


class MotionFormatError(ValueError):
    """The text is not a valid motion file; the message says where (line) and what is wrong."""


_ScalarT = TypeVar("_ScalarT", bound=np.generic)


def _readonly(a: npt.NDArray[_ScalarT]) -> npt.NDArray[_ScalarT]:
    # A view gets its own writeable flag, so freezing it never touches the caller's array.
    v = a.view()
    v.flags.writeable = False
    return v


@dataclass(frozen=True, eq=False)
class Motion:
    """A skeletal motion clip: a joint tree with per-frame local rotations and root positions.

    Shapes use ``F`` = frame count and ``J`` = joint count.  Arrays are stored as read-only float64/int64
    views (not copies).  ``eq=False`` because element-wise array equality has no single truth value.

    Attributes:
        joint_names: ``J`` names, parents before children (joint 0 is the root).
        parents: ``(J,)`` int64 parent index, -1 for the root.
        offsets: ``(J, 3)`` rest translation of each joint in its parent frame, file units.  The root's
            entry is its rest offset (BVH ``OFFSET``); forward kinematics uses ``root_positions`` instead.
        end_sites: joint name -> ``(3,)`` End Site offset in that joint's frame, file units.
        root_positions: ``(F, 3)`` root translation in the world frame, file units.
        local_rotations: ``(F, J, 3, 3)`` rotation of each joint frame in its parent frame (root: world).
        frame_time_s: seconds between frames (> 0).
        unit_m: metres per file unit (best knowledge; BVH files declare none, see ``parse_bvh``).
        up_axis: world up axis, ``"x"``, ``"y"`` or ``"z"`` (``"y"`` for BVH and DeepMimic).
        local_translations: optional ``(F, J, 3)`` per-frame translation of each joint in its parent frame,
            file units, for files with position channels on non-root joints.  ``None`` means ``offsets`` every
            frame.  Column 0 is ignored (``root_positions`` is authoritative for the root).
    """

    joint_names: tuple[str, ...]
    parents: IntArray
    offsets: FloatArray
    end_sites: dict[str, FloatArray]
    root_positions: FloatArray
    local_rotations: FloatArray
    frame_time_s: float
    unit_m: float
    up_axis: str
    local_translations: FloatArray | None = None

    def __post_init__(self) -> None:
        # Validate once here so every method can trust the shapes; errors are programming errors of the
        # caller (parsers raise MotionFormatError before ever getting here).
        names = tuple(str(n) for n in self.joint_names)
        n_joints = len(names)
        if n_joints == 0:
            raise ValueError("Motion needs at least one joint")
        if len(set(names)) != n_joints:
            raise ValueError("joint names must be unique")
        parents = np.asarray(self.parents, dtype=np.int64)
        if parents.shape != (n_joints,):
            raise ValueError(f"parents must have shape ({n_joints},), got {parents.shape}")
        if parents[0] != -1 or np.any(parents[1:] < 0) or np.any(parents[1:] >= np.arange(1, n_joints)):
            raise ValueError("parents must be -1 for joint 0 only, and every parent must precede its child")
        offsets = np.asarray(self.offsets, dtype=np.float64)
        if offsets.shape != (n_joints, 3):
            raise ValueError(f"offsets must have shape ({n_joints}, 3), got {offsets.shape}")
        root_positions = np.asarray(self.root_positions, dtype=np.float64)
        if root_positions.ndim != 2 or root_positions.shape[1] != 3 or root_positions.shape[0] < 1:
            raise ValueError(f"root_positions must have shape (F>=1, 3), got {root_positions.shape}")
        n_frames = root_positions.shape[0]
        rotations = np.asarray(self.local_rotations, dtype=np.float64)
        if rotations.shape != (n_frames, n_joints, 3, 3):
            raise ValueError(
                f"local_rotations must have shape ({n_frames}, {n_joints}, 3, 3), got {rotations.shape}"
            )
        translations = None
        if self.local_translations is not None:
            translations = np.asarray(self.local_translations, dtype=np.float64)
            if translations.shape != (n_frames, n_joints, 3):
                raise ValueError(
                    f"local_translations must have shape ({n_frames}, {n_joints}, 3), "
                    f"got {translations.shape}"
                )
        end_sites: dict[str, FloatArray] = {}
        for name, off in self.end_sites.items():
            if name not in names:
                raise ValueError(f"end site belongs to unknown joint {name!r}")
            arr = np.asarray(off, dtype=np.float64)
            if arr.shape != (3,):
                raise ValueError(f"end site offset of {name!r} must have shape (3,), got {arr.shape}")
            end_sites[name] = _readonly(arr)
        if not (math.isfinite(self.frame_time_s) and self.frame_time_s > 0):
            raise ValueError(f"frame_time_s must be finite and > 0, got {self.frame_time_s}")
        if not (math.isfinite(self.unit_m) and self.unit_m > 0):
            raise ValueError(f"unit_m must be finite and > 0, got {self.unit_m}")
        if self.up_axis not in _AXES:
            raise ValueError(f"up_axis must be 'x', 'y' or 'z', got {self.up_axis!r}")
        set_ = object.__setattr__  # frozen dataclass: normalise the fields exactly once, here
        set_(self, "joint_names", names)
        set_(self, "parents", _readonly(parents))
        set_(self, "offsets", _readonly(offsets))
        set_(self, "end_sites", end_sites)
        set_(self, "root_positions", _readonly(root_positions))
        set_(self, "local_rotations", _readonly(rotations))
        set_(self, "local_translations", None if translations is None else _readonly(translations))
        set_(self, "frame_time_s", float(self.frame_time_s))
        set_(self, "unit_m", float(self.unit_m))

    # ----------------------------------------------------------------------------------------- basics
    @property
    def frame_count(self) -> int:
        """Number of frames ``F``."""
        return int(self.root_positions.shape[0])

    @property
    def joint_count(self) -> int:
        """Number of joints ``J``."""
        return len(self.joint_names)

    @property
    def fps(self) -> float:
        """Frames per second, ``1 / frame_time_s``."""
        return 1.0 / self.frame_time_s

    @property
    def duration_s(self) -> float:
        """Time of the last frame, ``(F - 1) * frame_time_s`` seconds."""
        return (self.frame_count - 1) * self.frame_time_s

    def joint_index(self, name: str) -> int:
        """Index of the joint called ``name`` (``KeyError`` if absent)."""
        try:
            return self.joint_names.index(name)
        except ValueError:
            raise KeyError(name) from None

    # ---------------------------------------------------------------------------------- kinematics
    def _translations(self) -> FloatArray:
        """``(F, J, 3)`` translation of every joint in its parent frame (root: world), file units."""
        if self.local_translations is None:
            t = np.broadcast_to(self.offsets, (self.frame_count, self.joint_count, 3)).copy()
        else:
            t = np.array(self.local_translations, dtype=np.float64)
        t[:, 0] = self.root_positions
        return t

    def global_transforms(self) -> FloatArray:
        """World-from-joint transforms, ``(F, J, 4, 4)``, translations in file units.

        Vectorised over frames; the loop runs over joints only (parents precede children).
        """
        n_frames, n_joints = self.frame_count, self.joint_count
        trans = self._translations()
        rot = np.empty((n_frames, n_joints, 3, 3))
        pos = np.empty((n_frames, n_joints, 3))
        rot[:, 0] = self.local_rotations[:, 0]
        pos[:, 0] = trans[:, 0]
        for j in range(1, n_joints):
            p = int(self.parents[j])
            rot[:, j] = rot[:, p] @ self.local_rotations[:, j]
            pos[:, j] = pos[:, p] + np.einsum("fab,fb->fa", rot[:, p], trans[:, j])
        out = np.zeros((n_frames, n_joints, 4, 4))
        out[..., :3, :3] = rot
        out[..., :3, 3] = pos
        out[..., 3, 3] = 1.0
        return out

    def joint_positions_m(self) -> FloatArray:
        """World joint positions, ``(F, J, 3)``, metres."""
        return self.global_transforms()[..., :3, 3] * self.unit_m

    def end_site_positions_m(self) -> dict[str, FloatArray]:
        """World End Site positions, joint name -> ``(F, 3)``, metres (e.g. head top, toe tips)."""
        g = self.global_transforms()
        out: dict[str, FloatArray] = {}
        for name, off in self.end_sites.items():
            j = self.joint_index(name)
            out[name] = (g[:, j, :3, :3] @ off + g[:, j, :3, 3]) * self.unit_m
        return out

    def rest_positions(self) -> FloatArray:
        """Joint positions with identity rotations and the root at the origin, ``(J, 3)``, file units.

        Every non-root joint sits at the sum of the ``offsets`` along its chain (the root's own offset is
        excluded because the root is placed at the origin).  Note the rest pose is the file's
        zero-rotation pose, which is not necessarily a T-pose (DeepMimic: arms hanging down; CMU: legs
        splayed ~20 degrees, see ``rest_pose_deviation_deg``).
        """
        pos = np.zeros((self.joint_count, 3))
        for j in range(1, self.joint_count):
            pos[j] = pos[int(self.parents[j])] + self.offsets[j]
        return pos

    def _rest_points(self) -> FloatArray:
        """Rest joint positions plus rest End Site positions, ``(J + E, 3)``, file units."""
        pos = self.rest_positions()
        ends = [pos[self.joint_index(n)] + off for n, off in self.end_sites.items()]
        return np.vstack([pos, *ends]) if ends else pos

    def rest_height(self) -> float:
        """Extent of the rest skeleton (joints and End Sites) along ``up_axis``, file units."""
        up = self._rest_points()[:, _AXES[self.up_axis]]
        return float(up.max() - up.min())

    # ------------------------------------------------------------------------------------ re-timing
    def slice(self, start: int, stop: int | None = None) -> Motion:
        """Frames ``start:stop`` (Python slice semantics, negative indices allowed) as a new Motion.

        The result shares memory with this clip (read-only views).  Raises ``ValueError`` if empty.
        """
        sl = slice(start, stop)
        n = len(range(*sl.indices(self.frame_count)))
        if n == 0:
            raise ValueError(f"slice({start}, {stop}) of a {self.frame_count}-frame motion is empty")
        return Motion(
            joint_names=self.joint_names,
            parents=self.parents,
            offsets=self.offsets,
            end_sites=dict(self.end_sites),
            root_positions=self.root_positions[sl],
            local_rotations=self.local_rotations[sl],
            frame_time_s=self.frame_time_s,
            unit_m=self.unit_m,
            up_axis=self.up_axis,
            local_translations=None if self.local_translations is None else self.local_translations[sl],
        )

    def resample(self, fps: float, start_s: float = 0.0, count: int | None = None) -> Motion:
        """Sample the clip at ``start_s + k / fps`` seconds, ``k = 0 .. count - 1``.

        Rotations are slerped (shortest arc, via scipy ``Rotation``), root positions (and per-frame joint
        translations, if any) are linearly interpolated.  Times outside ``[0, duration_s]`` are clamped to
        the first/last frame.  ``count=None`` samples up to and including the last time ``<= duration_s``
        (at least one frame).  A sample that lands on a source frame (within 1e-6 frame) copies it exactly.
        """
        if not (math.isfinite(fps) and fps > 0):
            raise ValueError(f"fps must be finite and > 0, got {fps}")
        if not math.isfinite(start_s):
            raise ValueError(f"start_s must be finite, got {start_s}")
        if count is None:
            count = max(1, math.floor((self.duration_s - start_s) * fps + 1e-6) + 1)
        if count < 1:
            raise ValueError(f"count must be >= 1, got {count}")
        times = start_s + np.arange(count) / fps
        # Work in fractional frame index: t / frame_time is exact enough, and near-integers are snapped so
        # that, e.g., 120 -> 15 fps reproduces every 8th source frame bit for bit.
        u = np.clip(times / self.frame_time_s, 0.0, self.frame_count - 1)
        return self._sample_at(u, 1.0 / fps)

    def _sample_at(self, u: FloatArray, frame_time_s: float) -> Motion:
        """New Motion whose frame ``k`` is this clip at fractional frame index ``u[k]`` (in ``[0, F-1]``)."""
        rounded = np.rint(u)
        u = np.where(np.abs(u - rounded) < 1e-6, rounded, u)
        i0 = np.minimum(np.floor(u).astype(np.int64), self.frame_count - 1)
        i1 = np.minimum(i0 + 1, self.frame_count - 1)
        alpha = u - i0  # 0 at the last frame, where i0 == i1

        def lerp(a: FloatArray) -> FloatArray:
            w = alpha.reshape((-1,) + (1,) * (a.ndim - 1))
            out: FloatArray = a[i0] + (a[i1] - a[i0]) * w
            return out

        rotations = _slerp(self.local_rotations[i0], self.local_rotations[i1], alpha)
        return Motion(
            joint_names=self.joint_names,
            parents=self.parents,
            offsets=self.offsets,
            end_sites=dict(self.end_sites),
            root_positions=lerp(self.root_positions),
            local_rotations=rotations,
            frame_time_s=frame_time_s,
            unit_m=self.unit_m,
            up_axis=self.up_axis,
            local_translations=None if self.local_translations is None else lerp(self.local_translations),
        )

    # ---------------------------------------------------------------------------------- pose tests
    def rest_pose_deviation_deg(self, i: int) -> float:
        """Largest rotation angle (degrees) of any non-root joint away from identity in frame ``i``."""
        if self.joint_count == 1:
            return 0.0
        mats = self.local_rotations[i, 1:]
        return float(np.degrees(Rotation.from_matrix(mats).magnitude().max()))

    def is_rest_pose_frame(self, i: int, tol_deg: float = 1.0) -> bool:
        """True if every non-root local rotation of frame ``i`` is within ``tol_deg`` of identity.

        The root's rotation and position are ignored (a rest pose may face anywhere).  Caution for CMU
        files: their frame-0 calibration T-pose is *not* the identity pose -- it rotates the thighs by
        +-17 degrees (about Z, to bring the 20-degree-splayed rest legs vertical) and the upper arms by
        +-5 degrees -- so it passes at ``tol_deg=18`` but not at the default 1 degree; ordinary motion
        frames deviate by far more (tens of degrees).
        """
        return self.rest_pose_deviation_deg(i) <= tol_deg


def _slerp(r0: FloatArray, r1: FloatArray, alpha: FloatArray) -> FloatArray:
    """Slerp ``(N, J, 3, 3)`` rotation stacks at per-frame weights ``alpha`` ``(N,)`` in ``[0, 1]``."""
    out = np.array(r0, dtype=np.float64)
    moving = alpha > 0.0
    if np.any(moving):
        n_joints = r0.shape[1]
        a = Rotation.from_matrix(r0[moving].reshape(-1, 3, 3))
        b = Rotation.from_matrix(r1[moving].reshape(-1, 3, 3))
        # slerp(a, b, w) = a * exp(w * log(a^-1 b)); as_rotvec picks the shortest arc.
        w = np.repeat(alpha[moving], n_joints)[:, None]
        step = Rotation.from_rotvec((a.inv() * b).as_rotvec() * w)
        out[moving] = (a * step).as_matrix().reshape(-1, n_joints, 3, 3)
    return out


def _elementary_rotations(axis: int, angles_rad: FloatArray) -> FloatArray:
    """``(N, 3, 3)`` rotations by ``angles_rad`` ``(N,)`` about coordinate axis 0/1/2 (right-handed)."""
    c, s = np.cos(angles_rad), np.sin(angles_rad)
    m = np.zeros((angles_rad.shape[0], 3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]  # the plane rotated by this axis, in right-handed order
    m[:, axis, axis] = 1.0
    m[:, i, i] = c
    m[:, j, j] = c
    m[:, i, j] = -s
    m[:, j, i] = s
    return m


def _snap_frame_time(value: float, abs_tol: float) -> float:
    """``1/n`` for the integer rate ``n`` nearest ``1/value`` if within ``abs_tol`` of ``value``.

    Files write 1/120 s as ``.0083333``; taking that literally makes 120 -> 15 fps resampling miss source
    frames by a growing fraction.  A genuine 29.97 fps (0.0333667 s) stays untouched at sane tolerances.
    """
    n = round(1.0 / value)
    if n >= 1 and abs(value - 1.0 / n) <= abs_tol:
        return 1.0 / n
    return value


# ================================================================================================ BVH
_CHANNEL_RE: Final[re.Pattern[str]] = re.compile(r"^([xyz])(position|rotation)$", re.IGNORECASE)
_FRAMES_RE: Final[re.Pattern[str]] = re.compile(r"^\s*frames\s*:\s*(\S+)\s*$", re.IGNORECASE)
_FRAME_TIME_RE: Final[re.Pattern[str]] = re.compile(r"^\s*frame\s+time\s*:\s*(\S+)\s*$", re.IGNORECASE)


@dataclass
class _BvhJoint:
    name: str
    parent: int
    line: int
    offset: tuple[float, float, float] | None = None
    channels: tuple[tuple[str, int], ...] | None = None  # (kind "position"/"rotation", axis 0..2)
    end_site: tuple[float, float, float] | None = None


@dataclass
class _EndSite:
    joint: int
    line: int
    offset: tuple[float, float, float] | None = None


def _tokenize(lines: Sequence[str]) -> list[tuple[str, int]]:
    """Whitespace tokens of ``lines`` with 1-based line numbers; braces are always separate tokens."""
    tokens: list[tuple[str, int]] = []
    for number, line in enumerate(lines, start=1):
        tokens.extend((tok, number) for tok in line.replace("{", " { ").replace("}", " } ").split())
    return tokens


def _parse_hierarchy(lines: Sequence[str]) -> list[_BvhJoint]:
    """Parse the HIERARCHY section (``lines`` stops before MOTION); joints in file (depth-first) order."""
    tokens = _tokenize(lines)
    if not tokens or tokens[0][0].upper() != "HIERARCHY":
        where = f"line {tokens[0][1]}" if tokens else "line 1"
        raise MotionFormatError(f"{where}: BVH must start with HIERARCHY")
    return _HierarchyParser(tokens).parse()


class _HierarchyParser:
    """Reads the tokens after HIERARCHY left to right: one method per keyword, a stack of open blocks."""

    def __init__(self, tokens: list[tuple[str, int]]) -> None:
        self.tokens = tokens
        self.k = 1
        self.joints: list[_BvhJoint] = []
        self.stack: list[_BvhJoint | _EndSite] = []
        self.closed_root = False

    def parse(self) -> list[_BvhJoint]:
        while self.k < len(self.tokens):
            tok, line = self.take("a keyword")
            key = tok.upper()
            top = self.stack[-1] if self.stack else None
            if key in ("ROOT", "JOINT"):
                self.joint(tok, key, line, top)
            elif key == "END":
                self.end_site(line, top)
            elif key == "OFFSET":
                self.offset(line, top)
            elif key == "CHANNELS":
                self.channels(line, top)
            elif tok == "}":
                self.close(line, top)
            else:
                raise MotionFormatError(f"line {line}: unexpected {tok!r} in HIERARCHY")
        if self.stack:
            top = self.stack[-1]
            name = "End Site" if isinstance(top, _EndSite) else f"joint {top.name!r}"
            raise MotionFormatError(
                f"line {self.tokens[-1][1]}: hierarchy ends before {name} (line {top.line}) is closed"
            )
        if not self.joints:
            raise MotionFormatError("line 1: HIERARCHY has no ROOT joint")
        return self.joints

    # -- tokens ---------------------------------------------------------------------------------
    def take(self, what: str) -> tuple[str, int]:
        if self.k >= len(self.tokens):
            last = self.tokens[-1][1]
            raise MotionFormatError(f"line {last}: hierarchy ends early, expected {what}")
        tok = self.tokens[self.k]
        self.k += 1
        return tok

    def take_floats(self, n: int, what: str) -> tuple[float, ...]:
        values = []
        for _ in range(n):
            tok, line = self.take(f"a number in {what}")
            try:
                v = float(tok)
            except ValueError:
                raise MotionFormatError(f"line {line}: expected a number in {what}, got {tok!r}") from None
            if not math.isfinite(v):
                raise MotionFormatError(f"line {line}: non-finite value {tok!r} in {what}")
            values.append(v)
        return tuple(values)

    def rest_of_line(self, line: int) -> list[str]:
        # Names may contain spaces; they run to the end of the line or to an opening brace.
        words = []
        while self.k < len(self.tokens) and self.tokens[self.k][1] == line and self.tokens[self.k][0] != "{":
            words.append(self.tokens[self.k][0])
            self.k += 1
        return words

    def expect_open(self, context: str) -> None:
        tok, line = self.take(f"'{{' after {context}")
        if tok != "{":
            raise MotionFormatError(f"line {line}: expected '{{' after {context}, got {tok!r}")

    # -- keywords -------------------------------------------------------------------------------
    def joint(self, tok: str, key: str, line: int, top: _BvhJoint | _EndSite | None) -> None:
        if key == "ROOT" and (self.stack or self.closed_root):
            msg = "only one ROOT hierarchy is supported" if self.closed_root else "ROOT inside a joint"
            raise MotionFormatError(f"line {line}: {msg}")
        if key == "JOINT" and not isinstance(top, _BvhJoint):
            where = "inside an End Site" if top is not None else "outside any ROOT"
            raise MotionFormatError(f"line {line}: JOINT {where}")
        name = " ".join(self.rest_of_line(line))
        if not name:
            raise MotionFormatError(f"line {line}: {tok} without a name")
        if any(j.name == name for j in self.joints):
            raise MotionFormatError(f"line {line}: duplicate joint name {name!r}")
        self.expect_open(f"{tok} {name}")
        parent = self.joints.index(top) if isinstance(top, _BvhJoint) else -1
        joint = _BvhJoint(name=name, parent=parent, line=line)
        self.joints.append(joint)
        self.stack.append(joint)

    def end_site(self, line: int, top: _BvhJoint | _EndSite | None) -> None:
        if not isinstance(top, _BvhJoint):
            raise MotionFormatError(f"line {line}: End Site outside a joint")
        if top.end_site is not None:
            raise MotionFormatError(f"line {line}: joint {top.name!r} has more than one End Site")
        self.rest_of_line(line)  # the word "Site"
        self.expect_open("End Site")
        self.stack.append(_EndSite(joint=self.joints.index(top), line=line))

    def offset(self, line: int, top: _BvhJoint | _EndSite | None) -> None:
        if top is None:
            raise MotionFormatError(f"line {line}: OFFSET outside a joint")
        if top.offset is not None:
            raise MotionFormatError(f"line {line}: second OFFSET in the same block")
        x, y, z = self.take_floats(3, "OFFSET")
        top.offset = (x, y, z)

    def channels(self, line: int, top: _BvhJoint | _EndSite | None) -> None:
        if not isinstance(top, _BvhJoint):
            raise MotionFormatError(f"line {line}: CHANNELS outside a joint")
        if top.channels is not None:
            raise MotionFormatError(f"line {line}: second CHANNELS for joint {top.name!r}")
        count_tok, count_line = self.take("the channel count")
        if not count_tok.isdigit():
            raise MotionFormatError(f"line {count_line}: channel count must be an integer, got {count_tok!r}")
        channels = []
        for _ in range(int(count_tok)):
            ch, ch_line = self.take(f"a channel name for joint {top.name!r}")
            m = _CHANNEL_RE.match(ch)
            if m is None:
                raise MotionFormatError(
                    f"line {ch_line}: unknown channel name {ch!r} (expected X/Y/Z position/rotation)"
                )
            channels.append((m.group(2).lower(), _AXES[m.group(1).lower()]))
        positions = [a for kind, a in channels if kind == "position"]
        if len(set(positions)) != len(positions):
            raise MotionFormatError(f"line {line}: repeated position channel for joint {top.name!r}")
        top.channels = tuple(channels)

    def close(self, line: int, top: _BvhJoint | _EndSite | None) -> None:
        if top is None:
            raise MotionFormatError(f"line {line}: unmatched '}}'")
        if top.offset is None:
            what = "End Site" if isinstance(top, _EndSite) else f"joint {top.name!r}"
            raise MotionFormatError(f"line {line}: {what} has no OFFSET")
        self.stack.pop()
        if isinstance(top, _EndSite):
            self.joints[top.joint].end_site = top.offset
        elif not self.stack:
            self.closed_root = True


def _guess_unit_m(height_units: float) -> float:
    """The entry of ``UNIT_CONVENTIONS_M`` making ``height_units`` closest to 1.6 m in log ratio."""
    if not height_units > 0:
        return 1.0  # degenerate (single point) skeleton: no evidence either way
    return min(UNIT_CONVENTIONS_M.values(), key=lambda u: abs(math.log(height_units * u / _TARGET_HEIGHT_M)))


def parse_bvh(text: str, unit_m: float | None = None, *, up_axis: str = "y") -> Motion:
    """Parse the text of a BVH file into a ``Motion``.

    General reader: any joint tree with End Sites (at most one per joint), each joint's own CHANNELS list
    in any order and subset of ``X/Y/Z position/rotation`` (case-insensitive; position channels allowed on
    any joint), tabs, CRLF and trailing whitespace.  Names may contain spaces.  One ROOT per file.

    Semantics:
        * Rotation channels are degrees, applied intrinsically in the listed order: ``Zrotation Yrotation
          Xrotation`` gives ``R = Rz @ Ry @ Rx`` (maps joint-frame vectors into the parent frame).
        * A position channel *replaces* the matching component of the joint's OFFSET for that frame (the
          common reading; the root OFFSET is zero in CMU/Boxing files, where both readings agree).
          Position channels on non-root joints populate ``Motion.local_translations``.
        * ``Frame Time`` close to ``1/n`` s (within one unit of its last written decimal, at least 4
          significant digits) is snapped to exactly ``1/n`` (``.0083333`` -> 1/120).
        * Exactly ``Frames`` non-blank rows must follow, except that one extra trailing row (a common
          exporter off-by-one) is ignored; fewer rows, or two or more extra, raise.
        * ``up_axis`` is not stored in BVH; ``"y"`` is the convention (override for Z-up exporters).

    Units: BVH declares none.  If ``unit_m`` is given it is used; otherwise it is guessed from the rest
    skeleton's height ``h`` (max - min of rest joint and End Site positions along ``up_axis``) as the entry
    of ``UNIT_CONVENTIONS_M`` -- CMU 0.0254/0.45 m, centimetres, metres, inches, millimetres -- for which
    ``h * unit`` is closest to 1.6 m in log ratio (CMU skeletons are ~25-30 units, Boxing_Toes ~173 cm).
    It is a heuristic (a 1 m child in cm reads as inches); pass ``unit_m`` when the source is known.

    Raises:
        MotionFormatError: on any syntax or consistency problem, naming the line and the problem: empty
            text, unknown keyword or channel, missing OFFSET, frame count not matching the rows, a row with
            the wrong number of values, non-numeric or non-finite values, non-positive frame time.
    """
    if up_axis not in _AXES:
        raise ValueError(f"up_axis must be 'x', 'y' or 'z', got {up_axis!r}")
    if not text.strip():
        raise MotionFormatError("BVH text is empty")
    lines = text.splitlines()
    motion_at = next((i for i, ln in enumerate(lines) if ln.strip().upper() == "MOTION"), None)
    if motion_at is None:
        raise MotionFormatError("no MOTION section (line 'MOTION' not found)")
    joints = _parse_hierarchy(lines[:motion_at])
    # "Frames: N" then "Frame Time: T", blank lines tolerated, then the frame rows.
    rest = [(i + 1, ln) for i, ln in enumerate(lines[motion_at + 1 :], start=motion_at + 1) if ln.strip()]
    n_frames, frame_time = _parse_motion_header(rest, motion_at)
    channel_lists = [j.channels or () for j in joints]
    data = _parse_frame_rows(rest[2:], n_frames, sum(len(c) for c in channel_lists), rest[1][0])
    offsets = np.array([j.offset for j in joints], dtype=np.float64)
    rotations, translations, moved = _apply_channels(channel_lists, offsets, data)
    parents = np.array([j.parent for j in joints], dtype=np.int64)
    end_sites = {j.name: np.array(j.end_site, dtype=np.float64) for j in joints if j.end_site is not None}
    local_translations = translations if moved[1:].any() else None
    motion = Motion(
        joint_names=tuple(j.name for j in joints),
        parents=parents,
        offsets=offsets,
        end_sites=end_sites,
        root_positions=translations[:, 0],
        local_rotations=rotations,
        frame_time_s=frame_time,
        unit_m=1.0 if unit_m is None else unit_m,
        up_axis=up_axis,
        local_translations=local_translations,
    )
    if unit_m is None:
        motion = _with_unit(motion, _guess_unit_m(motion.rest_height()))
    return motion


def _parse_motion_header(rest: list[tuple[int, str]], motion_at: int) -> tuple[int, float]:
    """(frame count, frame time in s, snapped to 1/n) from the non-blank (line, text) after MOTION."""
    if not rest:
        raise MotionFormatError(f"line {motion_at + 1}: MOTION section is truncated (no 'Frames:' line)")
    frames_line, frames_text = rest[0]
    m = _FRAMES_RE.match(frames_text)
    if m is None or not m.group(1).isdigit():
        raise MotionFormatError(
            f"line {frames_line}: expected 'Frames: <count>', got {frames_text.strip()!r}"
        )
    n_frames = int(m.group(1))
    if n_frames < 1:
        raise MotionFormatError(f"line {frames_line}: the file declares no frames")
    if len(rest) < 2:
        raise MotionFormatError(f"line {frames_line}: MOTION section is truncated (no 'Frame Time:' line)")
    time_line, time_text = rest[1]
    m = _FRAME_TIME_RE.match(time_text)
    if m is None:
        raise MotionFormatError(
            f"line {time_line}: expected 'Frame Time: <seconds>', got {time_text.strip()!r}"
        )
    try:
        frame_time_dec = Decimal(m.group(1))
        frame_time = float(frame_time_dec)
    except InvalidOperation:
        raise MotionFormatError(f"line {time_line}: frame time {m.group(1)!r} is not a number") from None
    if not (math.isfinite(frame_time) and frame_time > 0):
        raise MotionFormatError(
            f"line {time_line}: frame time must be positive and finite, got {m.group(1)!r}"
        )
    digits = frame_time_dec.as_tuple()
    significant = len(str(int("".join(map(str, digits.digits)) or "0")))
    exponent = digits.exponent if isinstance(digits.exponent, int) else 0
    return n_frames, _snap_frame_time(frame_time, 10.0**exponent if significant >= 4 else 0.0)


def _parse_frame_rows(
    rows: list[tuple[int, str]], n_frames: int, n_channels: int, time_line: int
) -> FloatArray:
    """(F, C) the values of the frame rows (line, text), checked: count, width, numbers, finite."""
    if len(rows) == n_frames + 1:
        # Exporter off-by-one (Boxing_Toes.bvh declares 3069 frames and has 3070 rows): read the declared
        # count and ignore the single extra row, as assimp and three.js do.
        rows = rows[:n_frames]
    if len(rows) != n_frames:
        last = rows[-1][0] if rows else time_line
        problem = "MOTION is truncated" if len(rows) < n_frames else "too many frame rows"
        raise MotionFormatError(
            f"line {last}: {problem}: 'Frames: {n_frames}' but {len(rows)} rows of values"
        )
    split_rows = [ln.split() for _, ln in rows]
    for (number, _), values in zip(rows, split_rows, strict=True):
        if len(values) != n_channels:
            raise MotionFormatError(
                f"line {number}: expected {n_channels} values (one per channel), found {len(values)}"
            )
    try:
        data = np.array([v for values in split_rows for v in values], dtype=np.float64)
    except ValueError:
        # Rare path: find the offending token so the message can name its line.
        for (number, _), values in zip(rows, split_rows, strict=True):
            for v in values:
                try:
                    float(v)
                except ValueError:
                    raise MotionFormatError(f"line {number}: {v!r} is not a number") from None
        raise  # pragma: no cover - numpy and float() disagree on a token
    data = data.reshape(n_frames, n_channels)
    finite = np.isfinite(data)
    if not finite.all():
        bad_row = int(np.argmin(finite.all(axis=1)))
        bad_col = int(np.argmin(finite[bad_row]))
        raise MotionFormatError(
            f"line {rows[bad_row][0]}: non-finite value {split_rows[bad_row][bad_col]!r} "
            f"(column {bad_col + 1})"
        )
    return data


def _apply_channels(
    channel_lists: list[tuple[tuple[str, int], ...]], offsets: FloatArray, data: FloatArray
) -> tuple[FloatArray, FloatArray, npt.NDArray[np.bool_]]:
    """Channels -> per-joint (F, J, 3, 3) rotations and (F, J, 3) translations, vectorised over
    frames, and (J,) which joints a position channel moves."""
    n_frames, n_joints = len(data), len(offsets)
    rotations = np.broadcast_to(np.eye(3), (n_frames, n_joints, 3, 3)).copy()
    translations = np.broadcast_to(offsets, (n_frames, n_joints, 3)).copy()
    moved = np.zeros(n_joints, dtype=bool)
    column = 0
    for j, channels in enumerate(channel_lists):
        rot = None
        for kind, axis in channels:
            channel = data[:, column]
            column += 1
            if kind == "position":
                translations[:, j, axis] = channel
                moved[j] = True
            else:
                step = _elementary_rotations(axis, np.radians(channel))
                rot = step if rot is None else rot @ step  # intrinsic: later channels act on the right
        if rot is not None:
            rotations[:, j] = rot
    return rotations, translations, moved


def _with_unit(motion: Motion, unit_m: float) -> Motion:
    return Motion(
        joint_names=motion.joint_names,
        parents=motion.parents,
        offsets=motion.offsets,
        end_sites=dict(motion.end_sites),
        root_positions=motion.root_positions,
        local_rotations=motion.local_rotations,
        frame_time_s=motion.frame_time_s,
        unit_m=unit_m,
        up_axis=motion.up_axis,
        local_translations=motion.local_translations,
    )


# ========================================================================================== DeepMimic
@dataclass(frozen=True)
class _UrdfJoint:
    name: str
    kind: str
    parent_link: str
    child_link: str
    xyz: tuple[float, float, float]
    axis: tuple[float, float, float]


def _floats_attr(
    elem: ET.Element | None, attr: str, default: str, context: str
) -> tuple[float, float, float]:
    raw = default if elem is None else elem.get(attr, default)
    try:
        x, y, z = (float(v) for v in raw.split())
    except ValueError:
        raise MotionFormatError(f"URDF {context}: {attr}={raw!r} is not three numbers") from None
    if not all(math.isfinite(v) for v in (x, y, z)):
        raise MotionFormatError(f"URDF {context}: {attr}={raw!r} is not finite")
    return (x, y, z)


def _parse_urdf(urdf_text: str) -> tuple[dict[str, _UrdfJoint], dict[str, ET.Element]]:
    """Joints by name and links by name from URDF text (rotated joint origins are rejected)."""
    try:
        # pybullet's humanoid.urdf ends with a NUL byte after </robot>, which expat rejects.
        robot = ET.fromstring(urdf_text.rstrip("\x00 \t\r\n"))
    except ET.ParseError as exc:
        raise MotionFormatError(f"URDF text is not valid XML: {exc}") from None
    links = {str(link.get("name")): link for link in robot.iter("link")}
    joints: dict[str, _UrdfJoint] = {}
    for elem in robot.iter("joint"):
        name = str(elem.get("name"))
        parent, child, origin = elem.find("parent"), elem.find("child"), elem.find("origin")
        if parent is None or child is None:
            raise MotionFormatError(f"URDF joint {name!r} lacks <parent> or <child>")
        # Motion has no per-joint rest rotation, so a rotated joint frame cannot be represented.
        if any(v != 0.0 for v in _floats_attr(origin, "rpy", "0 0 0", f"joint {name!r}")):
            raise MotionFormatError(f"URDF joint {name!r} has a non-zero origin rpy, which is not supported")
        joints[name] = _UrdfJoint(
            name=name,
            kind=str(elem.get("type")),
            parent_link=str(parent.get("link")),
            child_link=str(child.get("link")),
            xyz=_floats_attr(origin, "xyz", "0 0 0", f"joint {name!r}"),
            axis=_floats_attr(elem.find("axis"), "xyz", "1 0 0", f"joint {name!r}"),
        )
    return joints, links


def _collision_geometry(link: ET.Element | None) -> tuple[FloatArray, ET.Element] | None:
    """(origin xyz, geometry element) of a link's first collision shape, if any."""
    col = None if link is None else link.find("collision")
    geom = None if col is None else col.find("geometry")
    if col is None or geom is None or len(geom) == 0:
        return None
    origin = np.array(_floats_attr(col.find("origin"), "xyz", "0 0 0", "collision origin"))
    return origin, geom[0]


def _deepmimic_end_sites(
    links: Mapping[str, ET.Element], joints: Mapping[str, _UrdfJoint]
) -> dict[str, FloatArray]:
    """End Sites from collision shapes: top of the head sphere, toe tip on the sole of each foot box.

    They give the clip a head-to-sole extent (DeepMimic has no head or toe joints); offsets in URDF units in
    the frame of the joint that moves the link.
    """
    ends: dict[str, FloatArray] = {}
    head = _collision_geometry(links.get(joints["neck"].child_link)) if "neck" in joints else None
    if head is not None and head[1].tag == "sphere":
        radius = float(head[1].get("radius", "0"))
        ends[CANONICAL_NAMES["neck"]] = head[0] + np.array([0.0, radius, 0.0])
    for side in ("right", "left"):
        ankle = f"{side}_ankle"
        foot = _collision_geometry(links.get(joints[ankle].child_link)) if ankle in joints else None
        if foot is not None and foot[1].tag == "box":
            size = np.array(_floats_attr(foot[1], "size", "0 0 0", f"{ankle} box"))
            # DeepMimic's humanoid faces +x with y up: the toe tip is the front (+x) edge of the sole (-y).
            ends[CANONICAL_NAMES[ankle]] = foot[0] + np.array([size[0] / 2, -size[1] / 2, 0.0])
    return ends


def parse_deepmimic(text: str, urdf_text: str) -> Motion:
    """Parse a DeepMimic humanoid clip (JSON text) with the skeleton from pybullet's ``humanoid.urdf`` text.

    Frame layout (verified against the URDF joint types and the clips): ``[0]`` dt (s) of the frame,
    ``[1:4]`` root position (Y-up, real metres), ``[4:8]`` root quaternion (w, x, y, z), then per
    ``DEEPMIMIC_LAYOUT``: chest, neck, right hip quaternions, right knee angle (rad, about the URDF joint
    axis), right ankle, right shoulder quaternions, right elbow angle, and the same for the left side.
    Quaternions are normalised (some clips store them slightly off unit length).

    Result:
        * Joints are renamed with ``CANONICAL_NAMES`` (``Hips``, ``Spine1``, ``Neck``, ``RightUpLeg`` ...);
          the fixed wrists become rotation-free ``RightHand``/``LeftHand`` joints.
        * File units are the URDF's (authored 4x life size): ``offsets`` are the URDF joint origins,
          ``root_positions`` are the clip's metres times ``DEEPMIMIC_URDF_SCALE``, and ``unit_m = 0.25``,
          so ``joint_positions_m`` is in real metres (~1.6 m head-top to sole).
        * End Sites (head top on ``Neck``, toe tips on the feet) come from the URDF collision shapes.
        * Axes: Y up, the character faces +x with its right side at +z (CMU faces +z, left at +x).
        * The rest pose (all identity) is standing with the arms hanging down, *not* a T-pose.
        * ``dt`` of the last frame is unused (DeepMimic writes 0 there).  A constant dt is snapped to
          ``1/n`` s if within 1e-4 relative (``0.016666`` -> 1/60).  If dt varies (``humanoid3d_roll``
          has one doubled frame), the clip is resampled onto a uniform grid at the most common dt.
        * The ``Loop`` flag is not kept; ``resample`` clamps at the clip end.

    Raises:
        MotionFormatError: invalid JSON or XML, missing ``Frames``, a frame of the wrong length,
            non-numeric/non-finite values, zero quaternions, non-positive dt, or a URDF whose joints do not
            match the layout (names, 4-DOF spherical vs 1-DOF revolute).
    """
    data = _deepmimic_frames(text)
    urdf_joints, links = _parse_urdf(urdf_text)
    order = _deepmimic_tree(urdf_joints)
    names = [CANONICAL_NAMES["root"]] + [CANONICAL_NAMES[uj.name] for uj, _ in order[1:] if uj is not None]
    parents = np.array([p for _, p in order], dtype=np.int64)
    offsets = np.array([(0.0, 0.0, 0.0)] + [uj.xyz for uj, _ in order[1:] if uj is not None])
    index_of = {uj.name: i for i, (uj, _) in enumerate(order) if uj is not None}
    motion = Motion(
        joint_names=tuple(names),
        parents=parents,
        offsets=offsets,
        end_sites=_deepmimic_end_sites(links, urdf_joints),
        root_positions=data[:, 1:4] * DEEPMIMIC_URDF_SCALE,
        local_rotations=_deepmimic_rotations(data, len(order), index_of, urdf_joints),
        frame_time_s=1.0,  # placeholder, set below
        unit_m=1.0 / DEEPMIMIC_URDF_SCALE,
        up_axis="y",
    )
    return _retime_deepmimic(motion, data[:, 0])


def _deepmimic_frames(text: str) -> FloatArray:
    """(F, _DEEPMIMIC_FRAME_LEN) the frames of a DeepMimic clip's JSON text, checked."""
    if not text.strip():
        raise MotionFormatError("DeepMimic text is empty")
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise MotionFormatError(f"line {exc.lineno}: DeepMimic text is not valid JSON: {exc.msg}") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("Frames"), list):
        raise MotionFormatError("DeepMimic JSON must be an object with a 'Frames' list")
    frames_raw: list[object] = doc["Frames"]
    if not frames_raw:
        raise MotionFormatError("DeepMimic 'Frames' list is empty")
    for i, frame in enumerate(frames_raw):
        if not isinstance(frame, list) or len(frame) != _DEEPMIMIC_FRAME_LEN:
            size = len(frame) if isinstance(frame, list) else type(frame).__name__
            raise MotionFormatError(
                f"frame {i}: expected a list of {_DEEPMIMIC_FRAME_LEN} numbers, got {size}"
            )
        if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in frame):
            raise MotionFormatError(f"frame {i}: all values must be numbers")
    data = np.array(frames_raw, dtype=np.float64)
    if not np.isfinite(data).all():
        raise MotionFormatError(f"frame {int(np.argmin(np.isfinite(data).all(axis=1)))}: non-finite value")
    return data


def _deepmimic_tree(urdf_joints: Mapping[str, _UrdfJoint]) -> list[tuple[_UrdfJoint | None, int]]:
    """The joint tree as (URDF joint, parent index), the root (None) first: depth-first from the root
    link over the layout joints and the fixed wrists, so parents precede children whatever order the
    URDF lists them in. Checks the URDF's joints against `DEEPMIMIC_LAYOUT`."""
    dof_of_kind = {"spherical": 4, "revolute": 1, "continuous": 1}
    for name, dof in DEEPMIMIC_LAYOUT:
        if name not in urdf_joints:
            raise MotionFormatError(f"URDF has no joint {name!r} required by the DeepMimic layout")
        kind = urdf_joints[name].kind
        if dof_of_kind.get(kind) != dof:
            raise MotionFormatError(
                f"URDF joint {name!r} is {kind!r} but the DeepMimic layout stores {dof} value(s) for it"
            )
    root_link = urdf_joints["chest"].parent_link
    wanted = {name for name, _ in DEEPMIMIC_LAYOUT} | {"right_wrist", "left_wrist"}
    children: dict[str, list[_UrdfJoint]] = {}
    for uj in urdf_joints.values():
        if uj.name in wanted:
            children.setdefault(uj.parent_link, []).append(uj)
    order: list[tuple[_UrdfJoint | None, int]] = [(None, -1)]  # (URDF joint, parent index); None = root
    pending: list[tuple[_UrdfJoint, int]] = [(uj, 0) for uj in reversed(children.get(root_link, []))]
    while pending:  # explicit-stack pre-order: each joint is appended after its parent
        uj, parent_index = pending.pop()
        order.append((uj, parent_index))
        pending.extend((c, len(order) - 1) for c in reversed(children.get(uj.child_link, [])))
    placed = {uj.name for uj, _ in order if uj is not None}
    missing = sorted(n for n, _ in DEEPMIMIC_LAYOUT if n not in placed)
    if missing:
        raise MotionFormatError(f"URDF joints {missing} are not connected to the root link {root_link!r}")
    return order


def _quat_matrices(cols: FloatArray, what: str) -> FloatArray:
    """(F, 3, 3) rotations of the (F, 4) quaternions (w, x, y, z), normalised; a zero one raises."""
    norms = np.linalg.norm(cols, axis=1)
    if np.any(norms < 1e-6):
        raise MotionFormatError(f"frame {int(np.argmin(norms))}: zero quaternion for {what}")
    return np.asarray(Rotation.from_quat(cols[:, [1, 2, 3, 0]]).as_matrix())  # (w,x,y,z) -> scipy xyzw


def _deepmimic_rotations(
    data: FloatArray, n_joints: int, index_of: Mapping[str, int], urdf_joints: Mapping[str, _UrdfJoint]
) -> FloatArray:
    """(F, J, 3, 3) local rotations from the frames: the root's quaternion, then `DEEPMIMIC_LAYOUT`'s
    quaternions and revolute angles (about the URDF joint axis); the wrists stay identity."""
    n_frames = data.shape[0]
    rotations = np.broadcast_to(np.eye(3), (n_frames, n_joints, 3, 3)).copy()
    rotations[:, 0] = _quat_matrices(data[:, 4:8], "root")
    col = 8
    for name, dof in DEEPMIMIC_LAYOUT:
        j = index_of[name]
        if dof == 4:
            rotations[:, j] = _quat_matrices(data[:, col : col + 4], name)
        else:
            axis = np.array(urdf_joints[name].axis)
            if np.linalg.norm(axis) < 1e-9:
                raise MotionFormatError(f"URDF joint {name!r} has a zero axis")
            axis = axis / np.linalg.norm(axis)
            rotations[:, j] = Rotation.from_rotvec(data[:, col, None] * axis).as_matrix()
        col += dof
    return rotations


def _retime_deepmimic(motion: Motion, dts: FloatArray) -> Motion:
    """Give the clip its frame time; resample onto a uniform grid if the per-frame dt varies."""
    if motion.frame_count == 1:
        if not dts[0] > 0:
            raise MotionFormatError("frame 0: a single-frame clip needs a positive dt")
        step = dts[:1]
    else:
        step = dts[:-1]  # the last frame's dt is the (unused) duration after the clip ends
        if np.any(step <= 0):
            raise MotionFormatError(f"frame {int(np.argmin(step > 0))}: dt must be positive")
    values, counts = np.unique(np.round(step, 9), return_counts=True)
    typical = float(values[np.argmax(counts)])
    frame_time = _snap_frame_time(typical, 1e-4 * typical)
    if np.all(np.abs(step - typical) <= 1e-4 * typical):
        return Motion(
            joint_names=motion.joint_names,
            parents=motion.parents,
            offsets=motion.offsets,
            end_sites=dict(motion.end_sites),
            root_positions=motion.root_positions,
            local_rotations=motion.local_rotations,
            frame_time_s=frame_time,
            unit_m=motion.unit_m,
            up_axis=motion.up_axis,
        )
    times = np.concatenate([[0.0], np.cumsum(step)])
    grid = np.arange(math.floor(times[-1] / frame_time + 1e-6) + 1) * frame_time
    # Fractional source index for each grid time: piecewise-linear in time between the stored frames.
    u = np.interp(grid, times, np.arange(motion.frame_count, dtype=np.float64))
    return motion._sample_at(u, frame_time)
