"""The articulated skeleton: a tree of cylinder links rooted at the torso."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Link:
    """One cylinder link.

    `joint_m` is the proximal joint (where the link attaches to its parent), `axis` the unit direction
    from the joint along the link, both in the world frame at the skeleton's frame. The cylinder runs
    from the joint for `length_m` with radius `radius_m`.
    """

    name: str
    parent: int  # index into Skeleton.links, -1 for the root
    joint_m: F64 = field(repr=False)
    axis: F64 = field(repr=False)
    length_m: float
    radius_m: float
    joint_name: str = ""  # ground-truth name of the proximal joint
    end_name: str = ""  # ground-truth name of the distal end

    def __post_init__(self) -> None:
        j = np.asarray(self.joint_m, dtype=np.float64).reshape(3)
        a = np.asarray(self.axis, dtype=np.float64).reshape(3)
        n = float(np.linalg.norm(a))
        if not (np.all(np.isfinite(j)) and np.isfinite(n) and n > 1e-9):
            raise ValueError(f"link {self.name}: joint and axis must be finite and the axis non-zero")
        if not (self.length_m > 0 and self.radius_m > 0):
            raise ValueError(f"link {self.name}: length and radius must be positive")
        object.__setattr__(self, "joint_m", j)
        object.__setattr__(self, "axis", a / n)

    @property
    def end_m(self) -> F64:
        return self.joint_m + self.axis * self.length_m

    def frame(self) -> F64:
        """T_world_link: origin at the joint, z along the axis, x a fixed perpendicular."""
        z = self.axis
        ref = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        x = np.cross(ref, z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, self.joint_m
        return T

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "parent": self.parent,
            "joint_m": [float(v) for v in self.joint_m],
            "axis": [float(v) for v in self.axis],
            "length_m": float(self.length_m),
            "radius_m": float(self.radius_m),
            "joint_name": self.joint_name,
            "end_name": self.end_name,
        }

    @staticmethod
    def from_dict(d: dict[str, Any]) -> Link:
        return Link(
            name=str(d["name"]),
            parent=int(d["parent"]),
            joint_m=np.asarray(d["joint_m"], dtype=np.float64),
            axis=np.asarray(d["axis"], dtype=np.float64),
            length_m=float(d["length_m"]),
            radius_m=float(d["radius_m"]),
            joint_name=str(d.get("joint_name", "")),
            end_name=str(d.get("end_name", "")),
        )


@dataclass(frozen=True)
class Skeleton:
    """Links in an order where every parent comes before its children; link 0 is the root (torso)."""

    links: tuple[Link, ...]

    def __post_init__(self) -> None:
        if not self.links:
            raise ValueError("a skeleton needs at least one link")
        if self.links[0].parent != -1:
            raise ValueError("link 0 must be the root (parent -1)")
        for i, link in enumerate(self.links[1:], start=1):
            if not 0 <= link.parent < i:
                raise ValueError(f"link {link.name}: parent {link.parent} must be an earlier link")
        names = [lk.name for lk in self.links]
        if len(set(names)) != len(names):
            raise ValueError("link names must be unique")

    def __len__(self) -> int:
        return len(self.links)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(lk.name for lk in self.links)

    @property
    def parents(self) -> npt.NDArray[np.int64]:
        return np.array([lk.parent for lk in self.links], dtype=np.int64)

    def children(self, i: int) -> list[int]:
        return [j for j, lk in enumerate(self.links) if lk.parent == i]

    def depth(self) -> npt.NDArray[np.int64]:
        """(L,) tree depth of each link (root = 0)."""
        d = np.zeros(len(self.links), dtype=np.int64)
        for i, lk in enumerate(self.links[1:], start=1):
            d[i] = d[lk.parent] + 1
        return d

    def index(self, name: str) -> int:
        return self.names.index(name)

    def to_dict(self) -> dict[str, Any]:
        return {"links": [lk.to_dict() for lk in self.links]}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> Skeleton:
        return Skeleton(tuple(Link.from_dict(x) for x in d["links"]))
