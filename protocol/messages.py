"""Message record types of protocol version 3 (one frozen dataclass per message kind).

Construction normalises inputs (lists -> tuples, array-likes -> canonical little-endian dtype,
numpy scalars -> Python scalars) and then runs :meth:`validate`, so an instance that exists is valid.
Quantized fields (model points and normals, frame poses; see :mod:`protocol.quant`) are then snapped
to their wire grid, so a message holds exactly what a receiver decodes: ``decode(encode(m)) == m``.
:func:`protocol.encode` calls :meth:`validate` again before serialising, and :func:`protocol.decode`
goes through the same constructors, so both directions enforce identical rules.

Array ownership: every array held by a message is C-contiguous and **read-only**.  Arrays passed in
that are writable (or of another dtype) are copied; arrays that are already read-only, contiguous and
canonical are kept as they are (that is how :func:`protocol.decode` stays zero-copy: decoded arrays are
read-only views over the packet's body bytes).

Equality is numpy-aware: two messages are equal when all scalar fields are equal and all arrays have
the same dtype, shape and values.  Messages are unhashable (they hold arrays).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from typing import Any, ClassVar, TypeAlias, cast

import numpy as np
from numpy.typing import NDArray

from .errors import InvalidField, LimitExceeded
from .limits import (
    ATLAS_LINK,
    AXIS_UNIT_TOL,
    CONTROL_COMMANDS,
    MAX_CLUSTER_NAME_LEN,
    MAX_CLUSTERS,
    MAX_CODEC_LEN,
    MAX_IMAGE_DIM,
    MAX_LINK_NAME_LEN,
    MAX_LINK_SIZE_M,
    MAX_LINKS,
    MAX_MAP_BYTES,
    MAX_MAP_CELLS,
    MAX_MAP_DIM,
    MAX_MAPS,
    MAX_POINTS,
    MAX_SITE_LEN,
    MAX_STATS_KEY_LEN,
    MAX_STATS_KEYS,
    NORMAL_UNIT_TOL,
    RESIDUAL_CHANNELS,
    RESIDUAL_DTYPES,
    ROTATION_TOL,
    U32_MAX,
    U64_MAX,
)
from .quant import (
    dequantize_normals,
    dequantize_points,
    dequantize_poses,
    quantize_normals,
    quantize_points,
    quantize_poses,
)

__all__ = [
    "CaptureFrame",
    "ControlMessage",
    "FrameFlags",
    "FramePacket",
    "LinkSpec",
    "Message",
    "MessageKind",
    "ModelPacket",
    "ResidualMap",
    "RigCamera",
    "RigInfo",
    "StatsMessage",
]

F32: np.dtype[np.float32] = np.dtype("<f4")
F64: np.dtype[np.float64] = np.dtype("<f8")
U8: np.dtype[np.uint8] = np.dtype("|u1")
U16: np.dtype[np.uint16] = np.dtype("<u2")


class MessageKind(IntEnum):
    """The kind byte of the packet header.  Values are wire-stable: never renumber, only append."""

    MODEL = 1
    FRAME = 2
    CONTROL = 3
    STATS = 4
    # 16+: live capture-side messages (issue 5), kept apart from the stream kinds above.
    CAPTURE_FRAME = 16
    RIG = 17


class FrameFlags(IntFlag):
    """Bits of :attr:`FramePacket.flags`.  Unassigned bits are carried through untouched."""

    NONE = 0
    #: The sender fell back to a cheaper encoding (e.g. tracking lost, bandwidth cap hit).
    DEGRADED = 1
    #: (Version 6.) The residual maps are changes to what the frame ``seq - 1`` of the same epoch and
    #: level left the decoder holding (``skelcomp_core.codec.temporal``): one ``"delta"`` map
    #: (``zdelta``: the seen cells, which keep their depth, the new depths with their offsets, the
    #: new colours). A decoder without that frame cannot use them until the next frame without
    #: this flag (a keyframe).
    DELTA = 2


# --------------------------------------------------------------------------------------------------
# Normalisation / validation helpers.  Each raises InvalidField / LimitExceeded naming ``field``.
# --------------------------------------------------------------------------------------------------


def _set(obj: object, name: str, value: object) -> None:
    # Frozen dataclasses forbid normal assignment; normalisation in __post_init__ is the one exception.
    object.__setattr__(obj, name, value)


def _is_int(value: object) -> bool:
    # bool is an int subclass but a True "seq" is always a bug, so it is rejected.
    return isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_)


def _norm_int(field: str, value: object) -> int:
    if not _is_int(value):
        raise InvalidField(f"{field}: expected int, got {type(value).__name__}")
    return int(cast(Any, value))


def _norm_float(field: str, value: object) -> float:
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | float | np.integer | np.floating):
        raise InvalidField(f"{field}: expected float, got {type(value).__name__}")
    try:
        return float(value)
    except OverflowError:  # a huge int cannot become a float
        raise InvalidField(f"{field}: value out of float range") from None


def _check_int(field: str, value: object, lo: int, hi: int, *, limit: bool = False) -> None:
    """Check ``lo <= value <= hi``; above ``hi`` is LimitExceeded when ``hi`` is a MAX_* limit."""
    if not isinstance(value, int) or isinstance(value, bool):
        raise InvalidField(f"{field}: expected int, got {type(value).__name__}")
    if value < lo:
        raise InvalidField(f"{field}: {value} is below the minimum {lo}")
    if value > hi:
        cls = LimitExceeded if limit else InvalidField
        raise cls(f"{field}: {value} exceeds the maximum {hi}")


def _check_float(field: str, value: object, lo: float = -math.inf, hi: float = math.inf) -> None:
    """Check ``value`` is a finite float in ``[lo, hi]``."""
    if not isinstance(value, float):
        raise InvalidField(f"{field}: expected float, got {type(value).__name__}")
    if not math.isfinite(value):
        raise InvalidField(f"{field}: must be finite, got {value}")
    if not lo <= value <= hi:
        raise InvalidField(f"{field}: {value} is outside [{lo}, {hi}]")


def _check_str(field: str, value: object, max_len: int, *, min_len: int = 0) -> None:
    if not isinstance(value, str):
        raise InvalidField(f"{field}: expected str, got {type(value).__name__}")
    if len(value) > max_len:
        raise LimitExceeded(f"{field}: length {len(value)} exceeds the maximum {max_len}")
    if len(value) < min_len:
        raise InvalidField(f"{field}: must have at least {min_len} character(s)")


def _norm_array(field: str, value: object, dtype: np.dtype[Any]) -> NDArray[Any]:
    """Return ``value`` as a read-only C-contiguous array of exactly ``dtype``.

    Lossless-kind conversions are accepted for convenience (any int/float -> float, in-range int -> int);
    strings, objects and bools are rejected.  Shape is checked later by :func:`_check_array`.
    """
    if isinstance(value, np.ndarray):
        arr: NDArray[Any] = value
    else:
        try:
            arr = np.asarray(value)
        except (ValueError, TypeError) as exc:  # ragged nested sequences, weird objects
            raise InvalidField(f"{field}: not convertible to an array ({exc})") from None
    if arr.dtype != dtype:
        src = arr.dtype.kind
        if dtype.kind == "f" and src in "fiu":
            # Overflow to inf is caught by the finiteness check, so silence numpy's cast warning.
            with np.errstate(over="ignore", invalid="ignore"):
                arr = arr.astype(dtype)
        elif dtype.kind in "iu" and src in "iu":
            info = np.iinfo(dtype)
            if arr.size and (int(arr.min()) < info.min or int(arr.max()) > info.max):
                raise InvalidField(f"{field}: values outside the {dtype.str} range [{info.min}, {info.max}]")
            arr = arr.astype(dtype)
        else:
            raise InvalidField(f"{field}: dtype {arr.dtype.str!r} is not accepted, expected {dtype.str!r}")
    if arr.flags.writeable or not arr.flags.c_contiguous:
        arr = np.array(arr, dtype=dtype, order="C", copy=True)
        arr.flags.writeable = False
    return arr


def _readonly(arr: NDArray[Any]) -> NDArray[Any]:
    arr.flags.writeable = False
    return arr


def _check_array(
    field: str, arr: object, dtype: np.dtype[Any], shape: tuple[int | None, ...], *, finite: bool = False
) -> NDArray[Any]:
    """Check dtype, shape (``None`` = any length) and optionally finiteness of a normalised array."""
    if not isinstance(arr, np.ndarray):
        raise InvalidField(f"{field}: expected numpy array, got {type(arr).__name__}")
    if arr.dtype != dtype:
        raise InvalidField(f"{field}: dtype {arr.dtype.str!r}, expected {dtype.str!r}")
    shape_ok = arr.ndim == len(shape) and all(
        want is None or got == want for got, want in zip(arr.shape, shape, strict=True)
    )
    if not shape_ok:
        want_s = "(" + ", ".join("*" if w is None else str(w) for w in shape) + ")"
        raise InvalidField(f"{field}: shape {arr.shape}, expected {want_s}")
    if finite and not bool(np.isfinite(arr).all()):
        raise InvalidField(f"{field}: contains NaN or inf")
    return arr


def _check_unit_rows(field: str, arr: NDArray[Any], tol: float) -> None:
    """Check every row of ``arr`` (N, 3) is a unit vector within ``tol``."""
    if arr.size == 0:
        return
    norms = np.linalg.norm(arr.astype(np.float64), axis=-1)
    bad = np.abs(norms - 1.0) > tol
    if bool(bad.any()):
        i = int(np.argmax(bad))
        raise InvalidField(f"{field}: row {i} has norm {float(np.atleast_1d(norms)[i]):.6g}, expected 1")


def _values_equal(a: object, b: object) -> bool:
    # numpy-aware structural equality: dtype and shape are part of an array's identity on the wire.
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (
            isinstance(a, np.ndarray)
            and isinstance(b, np.ndarray)
            and a.dtype == b.dtype
            and a.shape == b.shape
            and bool(np.array_equal(a, b))
        )
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(_values_equal(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_values_equal(a[k], b[k]) for k in a)
    # type check so that True != 1.0 (a ControlMessage value's type carries meaning)
    return type(a) is type(b) and bool(a == b)


class _NumpyEq:
    """Mixin: dataclass field-wise equality via :func:`_values_equal`."""

    __slots__ = ()

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(
            _values_equal(getattr(self, f.name), getattr(other, f.name))
            for f in dataclasses.fields(cast(Any, self))
        )

    __hash__: ClassVar[None]  # type: ignore[assignment]


_NumpyEq.__hash__ = None


# --------------------------------------------------------------------------------------------------
# Model
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class LinkSpec(_NumpyEq):
    """One rigid link of the articulated skeleton.

    Attributes:
        name: unique link name, 1..MAX_LINK_NAME_LEN characters.
        parent: index of the parent link in :attr:`ModelPacket.links`; -1 for the root.  Must be
            smaller than the link's own index (checked by :class:`ModelPacket`).
        joint_m: (3,) float64, joint position in metres (in the rest pose, world frame).
        axis: (3,) float64 unit vector, the link's long axis.
        length_m: link length in metres, in (0, MAX_LINK_SIZE_M].
        radius_m: link radius in metres, in (0, MAX_LINK_SIZE_M].
    """

    name: str
    parent: int
    joint_m: NDArray[np.float64]
    axis: NDArray[np.float64]
    length_m: float
    radius_m: float

    def __post_init__(self) -> None:
        _set(self, "parent", _norm_int("LinkSpec.parent", self.parent))
        _set(self, "joint_m", _norm_array("LinkSpec.joint_m", self.joint_m, F64))
        _set(self, "axis", _norm_array("LinkSpec.axis", self.axis, F64))
        _set(self, "length_m", _norm_float("LinkSpec.length_m", self.length_m))
        _set(self, "radius_m", _norm_float("LinkSpec.radius_m", self.radius_m))
        self.validate()

    def validate(self) -> None:
        """Raise :class:`InvalidField`/:class:`LimitExceeded` unless every field is valid."""
        _check_str("LinkSpec.name", self.name, MAX_LINK_NAME_LEN, min_len=1)
        _check_int("LinkSpec.parent", self.parent, -1, MAX_LINKS - 2)
        _check_array("LinkSpec.joint_m", self.joint_m, F64, (3,), finite=True)
        _check_array("LinkSpec.axis", self.axis, F64, (3,), finite=True)
        _check_unit_rows("LinkSpec.axis", self.axis, AXIS_UNIT_TOL)
        # At most the span of the model's points (int16 at 2^-12 m): a 1e308 m link (fuzzing found
        # it) would overflow the skeleton a viewer draws.
        _check_float("LinkSpec.length_m", self.length_m, 0.0, MAX_LINK_SIZE_M)
        _check_float("LinkSpec.radius_m", self.radius_m, 0.0, MAX_LINK_SIZE_M)
        if self.length_m <= 0.0 or self.radius_m <= 0.0:
            raise InvalidField(f"LinkSpec {self.name!r}: length_m and radius_m must be > 0")


@dataclass(frozen=True, eq=False)
class ModelPacket(_NumpyEq):
    """The per-epoch body model: skeleton plus the model point cloud in link coordinates.

    Sent once per epoch (and on ``request_model``); :class:`FramePacket` s of the same ``epoch`` refer
    to it.  ``M`` is the number of model points (0..MAX_POINTS).

    Attributes:
        epoch: model epoch, u32.
        site: capture site name, 0..MAX_SITE_LEN characters.
        fps: nominal capture rate in frames per second, finite and > 0.
        raw_bytes_per_frame: size of one uncompressed frame in bytes (for compression-ratio stats), >= 0.
        links: 1..MAX_LINKS links; ``links[0]`` is the only root (parent -1), parents precede children.
        point_link: (M,) uint8, owning link index of each point, < len(links).
        points_link: (M, 3) float32, point positions in metres in their link's frame, within +-8 m;
            snapped at construction to the wire grid of 2^-12 m (0.244 mm) steps.
        colors: (M, 3) uint8 RGB.
        normals_link: (M, 3) float32 unit normals in their link's frame; snapped at construction to
            their octahedral int8 wire code (error below 1 degree).
    """

    kind: ClassVar[MessageKind] = MessageKind.MODEL

    epoch: int
    site: str
    fps: float
    raw_bytes_per_frame: int
    links: tuple[LinkSpec, ...]
    point_link: NDArray[np.uint8]
    points_link: NDArray[np.float32]
    colors: NDArray[np.uint8]
    normals_link: NDArray[np.float32]

    def __post_init__(self) -> None:
        _set(self, "epoch", _norm_int("ModelPacket.epoch", self.epoch))
        _set(self, "fps", _norm_float("ModelPacket.fps", self.fps))
        _set(
            self,
            "raw_bytes_per_frame",
            _norm_int("ModelPacket.raw_bytes_per_frame", self.raw_bytes_per_frame),
        )
        if isinstance(self.links, list):
            _set(self, "links", tuple(self.links))
        _set(self, "point_link", _norm_array("ModelPacket.point_link", self.point_link, U8))
        _set(self, "points_link", _norm_array("ModelPacket.points_link", self.points_link, F32))
        _set(self, "colors", _norm_array("ModelPacket.colors", self.colors, U8))
        _set(self, "normals_link", _norm_array("ModelPacket.normals_link", self.normals_link, F32))
        self.validate()
        _set(
            self,
            "points_link",
            _readonly(dequantize_points(quantize_points("ModelPacket.points_link", self.points_link))),
        )
        _set(self, "normals_link", _readonly(dequantize_normals(quantize_normals(self.normals_link))))

    def validate(self) -> None:
        """Raise :class:`InvalidField`/:class:`LimitExceeded` unless every field is valid."""
        _check_int("ModelPacket.epoch", self.epoch, 0, U32_MAX)
        _check_str("ModelPacket.site", self.site, MAX_SITE_LEN)
        _check_float("ModelPacket.fps", self.fps, 0.0)
        if self.fps <= 0.0:
            raise InvalidField(f"ModelPacket.fps: must be > 0, got {self.fps}")
        _check_int("ModelPacket.raw_bytes_per_frame", self.raw_bytes_per_frame, 0, U64_MAX)
        if not isinstance(self.links, tuple):
            raise InvalidField(f"ModelPacket.links: expected tuple, got {type(self.links).__name__}")
        n = len(self.links)
        if n > MAX_LINKS:
            raise LimitExceeded(f"ModelPacket.links: {n} links exceed the maximum {MAX_LINKS}")
        if n == 0:
            raise InvalidField("ModelPacket.links: at least one link is required")
        names: set[str] = set()
        for i, link in enumerate(self.links):
            if not isinstance(link, LinkSpec):
                raise InvalidField(f"ModelPacket.links[{i}]: expected LinkSpec, got {type(link).__name__}")
            link.validate()
            # Parents precede children so a single forward pass computes world poses.
            if i == 0 and link.parent != -1:
                raise InvalidField("ModelPacket.links[0].parent: the first link must be the root (-1)")
            if i > 0 and not 0 <= link.parent < i:
                raise InvalidField(f"ModelPacket.links[{i}].parent: {link.parent} must be in [0, {i - 1}]")
            if link.name in names:
                raise InvalidField(f"ModelPacket.links[{i}].name: duplicate link name {link.name!r}")
            names.add(link.name)
        m = (
            self.point_link.shape[0]
            if isinstance(self.point_link, np.ndarray) and self.point_link.ndim
            else 0
        )
        if m > MAX_POINTS:
            raise LimitExceeded(f"ModelPacket.point_link: {m} points exceed the maximum {MAX_POINTS}")
        _check_array("ModelPacket.point_link", self.point_link, U8, (None,))
        _check_array("ModelPacket.points_link", self.points_link, F32, (m, 3), finite=True)
        _check_array("ModelPacket.colors", self.colors, U8, (m, 3))
        _check_array("ModelPacket.normals_link", self.normals_link, F32, (m, 3), finite=True)
        _check_unit_rows("ModelPacket.normals_link", self.normals_link, NORMAL_UNIT_TOL)
        quantize_points("ModelPacket.points_link", self.points_link)  # range check
        if m and int(self.point_link.max()) >= n:
            raise InvalidField(
                f"ModelPacket.point_link: index {int(self.point_link.max())} >= len(links) {n}"
            )


# --------------------------------------------------------------------------------------------------
# Frame
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ResidualMap(_NumpyEq):
    """One encoded residual grid (depth, colour or cell offsets) attached to one link.

    Attributes:
        link: index of the link (and of its pose in :attr:`FramePacket.poses`), 0..MAX_LINKS-1; or
            ATLAS_LINK: the grids of every link that has one in one map, laid out as both ends derive
            it from the shared model (``skelcomp_core.codec.residuals.GridTable``).
        channel: ``"depth"`` (exactly 1 channel), ``"color"`` or ``"offset"`` (1 channel of
            ``|u1``: where in its cell each cell's points lie, see ``skelcomp_core.codec.residuals``),
            or, in a delta frame (version 6), ``"delta"``: its depth, offset and colour maps in one
            (codec ``zdelta``, dtype ``<i2`` of the depth codes, scale the depth step).
        codec: codec name; ``"raw"``, ``"png"``, ``"jpeg"`` or any other printable-ASCII name of
            1..MAX_CODEC_LEN characters (unknown codecs are carried, not interpreted).
        height, width: grid shape in cells, each 1..MAX_MAP_DIM, ``height * width <= MAX_MAP_CELLS``.
        dtype: numpy dtype string of the *decoded* grid, one of :data:`RESIDUAL_DTYPES`.
        channels: 1 or 3 values per cell.
        scale: metres per unit for depth (finite, > 0); exactly 1.0 for colour and offsets.
        data: the encoded map, <= MAX_MAP_BYTES.  For ``codec == "raw"`` it must be exactly
            ``height * width * channels * itemsize`` bytes (row-major, little-endian).
    """

    link: int
    channel: str
    codec: str
    height: int
    width: int
    dtype: str
    channels: int
    scale: float
    data: bytes

    def __post_init__(self) -> None:
        _set(self, "link", _norm_int("ResidualMap.link", self.link))
        _set(self, "height", _norm_int("ResidualMap.height", self.height))
        _set(self, "width", _norm_int("ResidualMap.width", self.width))
        _set(self, "channels", _norm_int("ResidualMap.channels", self.channels))
        _set(self, "scale", _norm_float("ResidualMap.scale", self.scale))
        if isinstance(self.dtype, np.dtype):
            _set(self, "dtype", self.dtype.str)
        if isinstance(self.data, bytearray | memoryview):
            _set(self, "data", bytes(self.data))
        self.validate()

    def validate(self) -> None:
        """Raise :class:`InvalidField`/:class:`LimitExceeded` unless every field is valid."""
        if self.link != ATLAS_LINK:
            _check_int("ResidualMap.link", self.link, 0, MAX_LINKS - 1)
        if self.channel not in RESIDUAL_CHANNELS:
            raise InvalidField(f"ResidualMap.channel: {self.channel!r} not in {sorted(RESIDUAL_CHANNELS)}")
        _check_str("ResidualMap.codec", self.codec, MAX_CODEC_LEN, min_len=1)
        if not (self.codec.isascii() and self.codec.isprintable()):
            raise InvalidField(f"ResidualMap.codec: {self.codec!r} must be printable ASCII")
        _check_int("ResidualMap.height", self.height, 1, MAX_MAP_DIM, limit=True)
        _check_int("ResidualMap.width", self.width, 1, MAX_MAP_DIM, limit=True)
        cells = self.height * self.width
        if cells > MAX_MAP_CELLS:
            raise LimitExceeded(
                f"ResidualMap: {self.height}x{self.width} = {cells} cells exceed {MAX_MAP_CELLS}"
            )
        if not isinstance(self.dtype, str) or self.dtype not in RESIDUAL_DTYPES:
            raise InvalidField(f"ResidualMap.dtype: {self.dtype!r} not in {sorted(RESIDUAL_DTYPES)}")
        if self.channels not in (1, 3) or isinstance(self.channels, bool):
            raise InvalidField(f"ResidualMap.channels: {self.channels!r}, expected 1 or 3")
        if self.channel == "depth" and self.channels != 1:
            raise InvalidField(f"ResidualMap.channels: depth maps have 1 channel, got {self.channels}")
        _check_float("ResidualMap.scale", self.scale)
        if self.channel == "depth" and self.scale <= 0.0:
            raise InvalidField(f"ResidualMap.scale: depth scale must be > 0, got {self.scale}")
        if self.channel == "color" and self.scale != 1.0:
            raise InvalidField(f"ResidualMap.scale: colour scale must be 1.0, got {self.scale}")
        if self.channel == "delta" and (self.channels != 1 or self.dtype != "<i2" or self.scale <= 0.0):
            raise InvalidField(
                f"ResidualMap: delta maps are 1 channel of <i2 at the depth step (> 0), got "
                f"{self.channels} of {self.dtype} at {self.scale}"
            )
        if self.channel == "offset" and (self.channels != 1 or self.dtype != "|u1" or self.scale != 1.0):
            raise InvalidField(
                f"ResidualMap: offset maps are 1 channel of |u1 at scale 1.0, got {self.channels} of "
                f"{self.dtype} at {self.scale}"
            )
        if not isinstance(self.data, bytes):
            raise InvalidField(f"ResidualMap.data: expected bytes, got {type(self.data).__name__}")
        if len(self.data) > MAX_MAP_BYTES:
            raise LimitExceeded(
                f"ResidualMap.data: {len(self.data)} bytes exceed the maximum {MAX_MAP_BYTES}"
            )
        if self.codec == "raw":
            want = cells * self.channels * np.dtype(self.dtype).itemsize
            if len(self.data) != want:
                raise InvalidField(f"ResidualMap.data: raw map has {len(self.data)} bytes, expected {want}")


@dataclass(frozen=True, eq=False)
class FramePacket(_NumpyEq):
    """One captured frame: link poses plus optional residual maps.  ``L`` = number of links.

    ``L`` must equal ``len(links)`` of the :class:`ModelPacket` of the same ``epoch``; that cross-message
    check is the receiver's job (this packet is validated on its own).

    Attributes:
        epoch: model epoch the frame refers to, u32.
        seq: frame sequence number, u32.
        capture_time_s: capture timestamp in seconds (float64, finite; sender's clock).
        poses: (L, 4, 4) float32, ``T_world_link`` rigid transforms (rotation block orthonormal within
            1e-4, det +1, translation within +-256 m), last row exactly ``0 0 0 1``; 1 <= L <= MAX_LINKS.
            Snapped at construction to the wire code (quaternion int16 scaled to its largest component,
            translation int32 in 2^-16 m steps): < 0.1 mm change at 1 m from the link origin.
        residual_level: requested residual detail, finite, in [0, 100].
        flags: u32 bitfield of :class:`FrameFlags`.
        residuals: 0..MAX_MAPS residual maps, at most one per ``(link, channel)``, ``link < L``.
    """

    kind: ClassVar[MessageKind] = MessageKind.FRAME

    epoch: int
    seq: int
    capture_time_s: float
    poses: NDArray[np.float32]
    residual_level: float
    flags: int
    residuals: tuple[ResidualMap, ...]

    def __post_init__(self) -> None:
        _set(self, "epoch", _norm_int("FramePacket.epoch", self.epoch))
        _set(self, "seq", _norm_int("FramePacket.seq", self.seq))
        _set(self, "capture_time_s", _norm_float("FramePacket.capture_time_s", self.capture_time_s))
        _set(self, "poses", _norm_array("FramePacket.poses", self.poses, F32))
        _set(self, "residual_level", _norm_float("FramePacket.residual_level", self.residual_level))
        _set(self, "flags", _norm_int("FramePacket.flags", self.flags))
        if isinstance(self.residuals, list):
            _set(self, "residuals", tuple(self.residuals))
        self.validate()
        codes = self.pose_codes()
        _set(self, "poses", _readonly(dequantize_poses("FramePacket.poses", *codes)))
        _set(self, "_codes", (self.poses, codes))  # the snapped poses quantize to the same codes

    def pose_codes(self) -> tuple[NDArray[np.int16], NDArray[np.int32]]:
        """The poses' wire codes (quantize_poses), computed once for these poses: the message is
        frozen, so a validation or an encoding reuses them."""
        cached = self.__dict__.get("_codes")
        if cached is not None and cached[0] is self.poses:
            return cast(tuple[NDArray[np.int16], NDArray[np.int32]], cached[1])
        codes = quantize_poses("FramePacket.poses", self.poses)
        _set(self, "_codes", (self.poses, codes))
        return codes

    def validate(self) -> None:
        """Raise :class:`InvalidField`/:class:`LimitExceeded` unless every field is valid."""
        _check_int("FramePacket.epoch", self.epoch, 0, U32_MAX)
        _check_int("FramePacket.seq", self.seq, 0, U32_MAX)
        _check_float("FramePacket.capture_time_s", self.capture_time_s)
        if isinstance(self.poses, np.ndarray) and self.poses.ndim == 3 and self.poses.shape[0] > MAX_LINKS:
            raise LimitExceeded(
                f"FramePacket.poses: {self.poses.shape[0]} poses exceed the maximum {MAX_LINKS}"
            )
        poses = _check_array("FramePacket.poses", self.poses, F32, (None, 4, 4), finite=True)
        n = poses.shape[0]
        if n == 0:
            raise InvalidField("FramePacket.poses: at least one pose is required")
        if not bool((poses[:, 3, :] == np.array([0, 0, 0, 1], dtype=F32)).all()):
            raise InvalidField("FramePacket.poses: last row of every pose must be exactly [0, 0, 0, 1]")
        self.pose_codes()  # rigidity and range check
        _check_float("FramePacket.residual_level", self.residual_level, 0.0, 100.0)
        _check_int("FramePacket.flags", self.flags, 0, U32_MAX)
        if not isinstance(self.residuals, tuple):
            raise InvalidField(f"FramePacket.residuals: expected tuple, got {type(self.residuals).__name__}")
        if len(self.residuals) > MAX_MAPS:
            raise LimitExceeded(
                f"FramePacket.residuals: {len(self.residuals)} maps exceed the maximum {MAX_MAPS}"
            )
        seen: set[tuple[int, str]] = set()
        for i, rmap in enumerate(self.residuals):
            if not isinstance(rmap, ResidualMap):
                raise InvalidField(
                    f"FramePacket.residuals[{i}]: expected ResidualMap, got {type(rmap).__name__}"
                )
            rmap.validate()
            if rmap.link >= n and rmap.link != ATLAS_LINK:
                raise InvalidField(f"FramePacket.residuals[{i}].link: {rmap.link} >= number of poses {n}")
            key = (rmap.link, rmap.channel)
            if key in seen:
                raise InvalidField(f"FramePacket.residuals[{i}]: duplicate map for link {key[0]} {key[1]!r}")
            seen.add(key)


# --------------------------------------------------------------------------------------------------
# Control and stats
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ControlMessage(_NumpyEq):
    """A receiver -> sender command.

    Attributes:
        command: one of :data:`CONTROL_COMMANDS`.  The value type depends on it:
            ``"set_residual_level"`` -> float in [0, 100]; ``"set_live"`` -> bool;
            ``"request_model"`` and ``"request_keyframe"`` (version 6: make the next frame a
            keyframe) -> None.
        value: the command argument (see above).  An int for ``set_residual_level`` becomes a float.
        site: target site, 0..MAX_SITE_LEN characters.
    """

    kind: ClassVar[MessageKind] = MessageKind.CONTROL

    command: str
    value: float | bool | None
    site: str

    def __post_init__(self) -> None:
        if (self.command == "set_residual_level" and _is_int(self.value)) or isinstance(
            self.value, np.floating
        ):
            _set(self, "value", float(cast(Any, self.value)))
        elif isinstance(self.value, np.bool_):
            _set(self, "value", bool(self.value))
        self.validate()

    def validate(self) -> None:
        """Raise :class:`InvalidField`/:class:`LimitExceeded` unless every field is valid."""
        if self.command not in CONTROL_COMMANDS:
            raise InvalidField(f"ControlMessage.command: {self.command!r} not in {sorted(CONTROL_COMMANDS)}")
        if self.command == "set_residual_level":
            _check_float("ControlMessage.value", self.value, 0.0, 100.0)
        elif self.command == "set_live":
            if not isinstance(self.value, bool):
                raise InvalidField(
                    f"ControlMessage.value: set_live needs a bool, got {type(self.value).__name__}"
                )
        elif self.value is not None:
            raise InvalidField(f"ControlMessage.value: {self.command} takes no value, got {self.value!r}")
        _check_str("ControlMessage.site", self.site, MAX_SITE_LEN)


@dataclass(frozen=True, eq=False)
class StatsMessage(_NumpyEq):
    """Periodic named metrics from a site (e.g. ``{"ratio": 41.2, "encode_ms": 7.5}``).

    Attributes:
        site: reporting site, 0..MAX_SITE_LEN characters.
        seq: report sequence number, u64.
        values: 0..MAX_STATS_KEYS entries; keys 1..MAX_STATS_KEY_LEN characters, values finite floats.
            The dict is copied at construction (ints become floats); encoding sorts keys.
    """

    kind: ClassVar[MessageKind] = MessageKind.STATS

    site: str
    seq: int
    values: dict[str, float]

    def __post_init__(self) -> None:
        _set(self, "seq", _norm_int("StatsMessage.seq", self.seq))
        if not isinstance(self.values, dict):
            raise InvalidField(f"StatsMessage.values: expected dict, got {type(self.values).__name__}")
        if len(self.values) > MAX_STATS_KEYS:
            raise LimitExceeded(
                f"StatsMessage.values: {len(self.values)} keys exceed the maximum {MAX_STATS_KEYS}"
            )
        _set(
            self, "values", {k: _norm_float(f"StatsMessage.values[{k!r}]", v) for k, v in self.values.items()}
        )
        self.validate()

    def validate(self) -> None:
        """Raise :class:`InvalidField`/:class:`LimitExceeded` unless every field is valid."""
        _check_str("StatsMessage.site", self.site, MAX_SITE_LEN)
        _check_int("StatsMessage.seq", self.seq, 0, U64_MAX)
        if not isinstance(self.values, dict):
            raise InvalidField(f"StatsMessage.values: expected dict, got {type(self.values).__name__}")
        if len(self.values) > MAX_STATS_KEYS:
            raise LimitExceeded(
                f"StatsMessage.values: {len(self.values)} keys exceed the maximum {MAX_STATS_KEYS}"
            )
        for key, val in self.values.items():
            _check_str("StatsMessage.values key", key, MAX_STATS_KEY_LEN, min_len=1)
            _check_float(f"StatsMessage.values[{key!r}]", val)


# --------------------------------------------------------------------------------------------------
# Live capture side (issue 5): one camera cluster's frame, and the rig a replay or camera site serves
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class CaptureFrame(_NumpyEq):
    """One camera cluster's depth and colour images of one time step, as a live site publishes them.

    Attributes:
        cluster: cluster name, 1..MAX_CLUSTER_NAME_LEN characters.
        frame: index of the frame in its capture, u32 (restarts at 0 when a replay loops).
        step: the publisher's running time-step counter, u64: consecutive for consecutive published
            time steps, so a receiver counts the steps it missed from its gaps.
        capture_time_s: wall-clock time (``time.time()``, seconds) at which the time step was
            published; every cluster of one step carries the same value.
        depth_mm: (H, W) uint16 millimetres along the optical axis, 0 = no measurement;
            1 <= H, W <= MAX_IMAGE_DIM.
        color_rgb: (H, W, 3) uint8 RGB, the same H and W.
    """

    kind: ClassVar[MessageKind] = MessageKind.CAPTURE_FRAME

    cluster: str
    frame: int
    step: int
    capture_time_s: float
    depth_mm: NDArray[np.uint16]
    color_rgb: NDArray[np.uint8]

    def __post_init__(self) -> None:
        _set(self, "frame", _norm_int("CaptureFrame.frame", self.frame))
        _set(self, "step", _norm_int("CaptureFrame.step", self.step))
        _set(self, "capture_time_s", _norm_float("CaptureFrame.capture_time_s", self.capture_time_s))
        _set(self, "depth_mm", _norm_array("CaptureFrame.depth_mm", self.depth_mm, U16))
        _set(self, "color_rgb", _norm_array("CaptureFrame.color_rgb", self.color_rgb, U8))
        self.validate()

    def validate(self) -> None:
        """Raise :class:`InvalidField`/:class:`LimitExceeded` unless every field is valid."""
        _check_str("CaptureFrame.cluster", self.cluster, MAX_CLUSTER_NAME_LEN, min_len=1)
        _check_int("CaptureFrame.frame", self.frame, 0, U32_MAX)
        _check_int("CaptureFrame.step", self.step, 0, U64_MAX)
        _check_float("CaptureFrame.capture_time_s", self.capture_time_s)
        depth = _check_array("CaptureFrame.depth_mm", self.depth_mm, U16, (None, None))
        h, w = depth.shape
        for name, v in (("height", h), ("width", w)):
            _check_int(f"CaptureFrame.depth_mm {name}", v, 1, MAX_IMAGE_DIM, limit=True)
        _check_array("CaptureFrame.color_rgb", self.color_rgb, U8, (h, w, 3))


@dataclass(frozen=True, eq=False)
class RigCamera(_NumpyEq):
    """One calibrated camera cluster of a :class:`RigInfo`.

    Attributes:
        name: cluster name, 1..MAX_CLUSTER_NAME_LEN characters (the last key of its capture topic).
        fx, fy, cx, cy: pinhole intrinsics in pixels (focal lengths > 0, all finite).
        width, height: image size in pixels, 1..MAX_IMAGE_DIM.
        T_world_camera: (4, 4) float64 pose of the camera (OpenCV axes) in the world, metres: a proper
            rotation (orthonormal within ROTATION_TOL, det > 0), last row exactly ``0 0 0 1``.
    """

    name: str
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    T_world_camera: NDArray[np.float64]

    def __post_init__(self) -> None:
        for f in ("fx", "fy", "cx", "cy"):
            _set(self, f, _norm_float(f"RigCamera.{f}", getattr(self, f)))
        _set(self, "width", _norm_int("RigCamera.width", self.width))
        _set(self, "height", _norm_int("RigCamera.height", self.height))
        _set(self, "T_world_camera", _norm_array("RigCamera.T_world_camera", self.T_world_camera, F64))
        self.validate()

    def validate(self) -> None:
        """Raise :class:`InvalidField`/:class:`LimitExceeded` unless every field is valid."""
        _check_str("RigCamera.name", self.name, MAX_CLUSTER_NAME_LEN, min_len=1)
        for f in ("fx", "fy", "cx", "cy"):
            _check_float(f"RigCamera.{f}", getattr(self, f))
        if self.fx <= 0.0 or self.fy <= 0.0:
            raise InvalidField(f"RigCamera {self.name!r}: focal lengths must be > 0")
        _check_int("RigCamera.width", self.width, 1, MAX_IMAGE_DIM, limit=True)
        _check_int("RigCamera.height", self.height, 1, MAX_IMAGE_DIM, limit=True)
        T = _check_array("RigCamera.T_world_camera", self.T_world_camera, F64, (4, 4), finite=True)
        if not bool((T[3] == np.array([0.0, 0.0, 0.0, 1.0])).all()):
            raise InvalidField("RigCamera.T_world_camera: last row must be exactly [0, 0, 0, 1]")
        R = T[:3, :3]
        # A rotation's entries lie in [-1, 1]: checked first, so that R R^T of a hostile 1e300 cannot
        # overflow (a numpy warning on stderr, per packet).
        if (
            float(np.abs(R).max()) > 1.0 + ROTATION_TOL
            or float(np.abs(R @ R.T - np.eye(3)).max()) > ROTATION_TOL
        ):
            raise InvalidField(f"RigCamera {self.name!r}: T_world_camera rotation is not a proper rotation")
        if float(np.linalg.det(R)) <= 0.0:
            raise InvalidField(f"RigCamera {self.name!r}: T_world_camera rotation is not a proper rotation")


@dataclass(frozen=True, eq=False)
class RigInfo(_NumpyEq):
    """What an encoder needs to know about a live site's cameras before it can fuse their frames.

    Served by the site's capture side (``skelcomp replay``) on a queryable, so an encoder that starts
    or restarts at any time learns the rig at once.

    Attributes:
        site: site name, 0..MAX_SITE_LEN characters.
        fps: nominal capture rate, finite and > 0.
        frame_count: frames in the capture (u32, >= 1); a live camera sends its ring-buffer length.
        cameras: 1..MAX_CLUSTERS cameras with unique names.
        skeleton: the site's initial skeleton (``--skeleton``) in the pose of frame
            ``skeleton_frame``: 0..MAX_LINKS links (``skeleton[0]`` the only root, parents precede
            children, unique names). Empty when the site gives none (from version 5): the encoder
            then estimates one from the frames themselves.
        skeleton_frame: the capture frame index the initial skeleton describes, < frame_count.
    """

    kind: ClassVar[MessageKind] = MessageKind.RIG

    site: str
    fps: float
    frame_count: int
    cameras: tuple[RigCamera, ...]
    skeleton: tuple[LinkSpec, ...]
    skeleton_frame: int

    def __post_init__(self) -> None:
        _set(self, "fps", _norm_float("RigInfo.fps", self.fps))
        _set(self, "frame_count", _norm_int("RigInfo.frame_count", self.frame_count))
        _set(self, "skeleton_frame", _norm_int("RigInfo.skeleton_frame", self.skeleton_frame))
        if isinstance(self.cameras, list):
            _set(self, "cameras", tuple(self.cameras))
        if isinstance(self.skeleton, list):
            _set(self, "skeleton", tuple(self.skeleton))
        self.validate()

    def validate(self) -> None:
        """Raise :class:`InvalidField`/:class:`LimitExceeded` unless every field is valid."""
        _check_str("RigInfo.site", self.site, MAX_SITE_LEN)
        _check_float("RigInfo.fps", self.fps, 0.0)
        if self.fps <= 0.0:
            raise InvalidField("RigInfo.fps: must be > 0")
        _check_int("RigInfo.frame_count", self.frame_count, 1, U32_MAX)
        _check_int("RigInfo.skeleton_frame", self.skeleton_frame, 0, self.frame_count - 1)
        if not isinstance(self.cameras, tuple):
            raise InvalidField(f"RigInfo.cameras: expected tuple, got {type(self.cameras).__name__}")
        if len(self.cameras) > MAX_CLUSTERS:
            raise LimitExceeded(f"RigInfo.cameras: {len(self.cameras)} exceed the maximum {MAX_CLUSTERS}")
        if not self.cameras:
            raise InvalidField("RigInfo.cameras: at least one camera is required")
        names: set[str] = set()
        for i, cam in enumerate(self.cameras):
            if not isinstance(cam, RigCamera):
                raise InvalidField(f"RigInfo.cameras[{i}]: expected RigCamera, got {type(cam).__name__}")
            cam.validate()
            if cam.name in names:
                raise InvalidField(f"RigInfo.cameras[{i}].name: duplicate camera name {cam.name!r}")
            names.add(cam.name)
        if not isinstance(self.skeleton, tuple):
            raise InvalidField(f"RigInfo.skeleton: expected tuple, got {type(self.skeleton).__name__}")
        if len(self.skeleton) > MAX_LINKS:
            raise LimitExceeded(
                f"RigInfo.skeleton: {len(self.skeleton)} links exceed the maximum {MAX_LINKS}"
            )
        link_names: set[str] = set()
        for i, link in enumerate(self.skeleton):
            if not isinstance(link, LinkSpec):
                raise InvalidField(f"RigInfo.skeleton[{i}]: expected LinkSpec, got {type(link).__name__}")
            link.validate()
            if i == 0 and link.parent != -1:
                raise InvalidField("RigInfo.skeleton[0].parent: the first link must be the root (-1)")
            if i > 0 and not 0 <= link.parent < i:
                raise InvalidField(f"RigInfo.skeleton[{i}].parent: {link.parent} must be in [0, {i - 1}]")
            if link.name in link_names:
                raise InvalidField(f"RigInfo.skeleton[{i}].name: duplicate link name {link.name!r}")
            link_names.add(link.name)


Message: TypeAlias = ModelPacket | FramePacket | ControlMessage | StatsMessage | CaptureFrame | RigInfo
