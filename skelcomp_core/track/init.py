"""Skeleton initialization from geometry alone: the 15-link skeleton from a first fused cloud.

No ground truth and no learned model: a template skeleton of standard adult proportions, scaled to
the person's height (the cloud's vertical extent), is fitted to the cloud with ARTICP from several
start poses (headings about the vertical, arms down / A / T). The tracker's model P is the template's
own cylinder surfaces, sampled, so the fit moves the template onto the data. The start whose fit
explains the cloud best wins (`explained`: the share of cloud points near a fitted cylinder, times the
share of the fitted surface near a cloud point). Then each link's radius is re-measured from the
points segmented onto it.

`initialize(cloud)` is the one entry point. It refuses (`InitError`, one line) when there is no person
to fit: too few points, or a cloud whose extent is not a standing human's.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from skelcomp_core.camera import FusedCloud
from skelcomp_core.skeleton import Link, Skeleton
from skelcomp_core.track.articp import Tracker
from skelcomp_core.track.config import MatchingConfig, TrackerConfig
from skelcomp_core.track.segment import LinkShapes, cylinder_distance, segment

F64 = npt.NDArray[np.float64]

ARM_POSES_DEG = {"down": 15.0, "a": 45.0, "t": 88.0}  # arm abduction from the body's side

# Standard adult proportions, as fractions of the standing height (top of the head above the soles),
# in a canonical frame: x to the person's left, y backwards (the person faces -y), z up. The numbers
# are the MakeHuman base mesh's (an average adult of 1.67 m), rounded to three places.
# (name, parent, proximal joint, distal end, joint xyz / H, axis (down arm is set by the arm pose),
#  length / H, radius / H)
_TEMPLATE: tuple[tuple[str, str, str, str, tuple[float, float, float], tuple[float, float, float], float, float], ...] = (
    ("pelvis", "", "Hips", "Spine", (0.0, -0.008, 0.524), (0.0, 0.1, 1.0), 0.133, 0.083),
    ("chest", "pelvis", "Spine", "Neck", (0.0, 0.005, 0.657), (0.0, -0.04, 1.0), 0.191, 0.086),
    ("head", "chest", "Neck", "head_top", (0.0, -0.003, 0.848), (0.0, -0.15, 0.99), 0.154, 0.065),
    ("l_upperarm", "chest", "LeftArm", "LeftForeArm", (0.102, -0.011, 0.792), (1.0, 0.0, -1.0), 0.145, 0.025),
    ("l_forearm", "l_upperarm", "LeftForeArm", "LeftHand", (0.0, 0.0, 0.0), (1.0, 0.0, -1.0), 0.143, 0.020),
    ("l_hand", "l_forearm", "LeftHand", "l_hand_tip", (0.0, 0.0, 0.0), (1.0, 0.0, -1.0), 0.077, 0.022),
    ("r_upperarm", "chest", "RightArm", "RightForeArm", (-0.102, -0.011, 0.792), (-1.0, 0.0, -1.0), 0.145, 0.025),
    ("r_forearm", "r_upperarm", "RightForeArm", "RightHand", (0.0, 0.0, 0.0), (-1.0, 0.0, -1.0), 0.143, 0.020),
    ("r_hand", "r_forearm", "RightHand", "r_hand_tip", (0.0, 0.0, 0.0), (-1.0, 0.0, -1.0), 0.077, 0.022),
    ("l_thigh", "pelvis", "LeftUpLeg", "LeftLeg", (0.061, -0.003, 0.519), (0.1, -0.08, -0.99), 0.236, 0.046),
    ("l_shin", "l_thigh", "LeftLeg", "LeftFoot", (0.0, 0.0, 0.0), (0.09, 0.04, -0.99), 0.245, 0.034),
    ("l_foot", "l_shin", "LeftFoot", "l_toe_tip", (0.0, 0.0, 0.0), (0.08, -0.96, -0.26), 0.105, 0.031),
    ("r_thigh", "pelvis", "RightUpLeg", "RightLeg", (-0.061, -0.003, 0.519), (-0.1, -0.08, -0.99), 0.236, 0.046),
    ("r_shin", "r_thigh", "RightLeg", "RightFoot", (0.0, 0.0, 0.0), (-0.09, 0.04, -0.99), 0.245, 0.034),
    ("r_foot", "r_shin", "RightFoot", "r_toe_tip", (0.0, 0.0, 0.0), (-0.08, -0.96, -0.26), 0.105, 0.031),
)  # fmt: skip
LINK_NAMES = tuple(row[0] for row in _TEMPLATE)


class InitError(ValueError):
    """There is no person to initialize from (the message says why, in one line)."""


def _init_tracker() -> TrackerConfig:
    """ARTICP for fitting a template: plain k-d tree (the template has no colours), no motion
    prediction (the same cloud is fitted repeatedly), wide matching (the start may be far off)."""
    base = TrackerConfig()
    return replace(
        base,
        prediction="hold",
        matching=replace(MatchingConfig(), clustered_kdtree=False),
        icp=replace(base.icp, max_corr_dist_m=0.15, max_iterations=25),
        model=replace(base.model, fraction=1.0, shell_m=np.inf),
    )


@dataclass(frozen=True)
class InitConfig:
    """Settings of `initialize`. Distances in metres."""

    min_points: int = 1500  # fewer cloud points: no person
    min_height_m: float = 1.0  # a cloud's vertical extent outside these bounds is not a person
    max_height_m: float = 2.4
    max_width_m: float = 2.5  # horizontal extent
    headings: int = 8  # template headings tried, evenly spaced, when the feet give no heading
    heading_spread_deg: tuple[float, ...] = (-30.0, 0.0, 30.0)  # headings tried about the feet's
    min_foot_cue_m: float = 0.004  # a feet offset shorter than this gives no heading
    arm_poses: tuple[str, ...] = ("down", "a", "t")
    passes: int = 3  # ARTICP passes over the cloud per start
    finalists: int = 2  # best starts given `final_passes` more passes before the choice
    final_passes: int = 3
    max_points: int = 12_000  # the cloud is subsampled to at most this many points
    score_points: int = 4000  # ...and to this many for scoring the starts
    explained_m: float = 0.03  # a point within this of a fitted cylinder is explained by it
    surface_spacing_m: float = 0.02  # the template model's point spacing on its cylinders
    refine_radii: bool = True
    seed: int = 0
    tracker: TrackerConfig = field(default_factory=_init_tracker)

    def __post_init__(self) -> None:
        if unknown := set(self.arm_poses) - set(ARM_POSES_DEG):
            raise ValueError(f"unknown arm poses {sorted(unknown)}: use down, a, t")
        if self.headings < 1 or self.passes < 1 or self.finalists < 1 or not self.arm_poses:
            raise ValueError("headings, passes, finalists and arm_poses must be positive")


@dataclass(frozen=True)
class InitResult:
    """The estimated skeleton and how well it explains the cloud."""

    skeleton: Skeleton
    confidence: float  # in [0, 1]: explained share of the cloud times covered share of the model
    height_m: float  # the height the template was scaled to
    heading_deg: float  # the winning start's heading (0: facing -y)
    arm_pose: str  # the winning start's arm pose
    scores: dict[str, float]  # every start's score after its first passes, "heading/arms"


def _rot_z(yaw: float) -> F64:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def template_skeleton(height_m: float, origin_m: F64, heading_rad: float = 0.0, arms: str = "down") -> Skeleton:
    """The template at standing height `height_m`, soles at origin_m's z, the pelvis above origin_m's
    xy, turned `heading_rad` about the vertical (0: facing -y), arms abducted as `arms` says."""
    abd = np.radians(ARM_POSES_DEG[arms])
    R = _rot_z(heading_rad)
    names = list(LINK_NAMES)
    links: list[Link] = []
    for name, parent, jname, ename, joint, axis, length, radius in _TEMPLATE:
        a = np.asarray(axis, dtype=np.float64)
        if "arm" in name or "hand" in name:
            a = np.array([np.sign(a[0]) * np.sin(abd), 0.0, -np.cos(abd)])
        a = a / np.linalg.norm(a)
        p = parents_end = None
        if parent and not any(joint):
            parents_end = links[names.index(parent)].end_m
        if parents_end is not None:
            p = parents_end
        else:
            p = origin_m + R @ (np.asarray(joint) * height_m)
        links.append(
            Link(
                name=name,
                parent=names.index(parent) if parent else -1,
                joint_m=p,
                axis=R @ a,
                length_m=length * height_m,
                radius_m=radius * height_m,
                joint_name=jname,
                end_name=ename,
            )
        )
    return Skeleton(tuple(links))


def surface_cloud(skeleton: Skeleton, spacing_m: float = 0.02) -> FusedCloud:
    """Points on every link's cylinder mantle, about `spacing_m` apart, with outward normals: the
    model an ARTICP tracker fits to a real cloud. World frame, float32, grey."""
    pts: list[F64] = []
    nrm: list[F64] = []
    for lk in skeleton.links:
        T = lk.frame()
        n_ax = max(3, int(np.ceil(lk.length_m / spacing_m)))
        n_ar = max(8, int(np.ceil(2 * np.pi * lk.radius_m / spacing_m)))
        z = (np.arange(n_ax) + 0.5) / n_ax * lk.length_m
        th = np.arange(n_ar) / n_ar * 2 * np.pi
        zz, tt = np.meshgrid(z, th, indexing="ij")
        radial = np.stack([np.cos(tt.ravel()), np.sin(tt.ravel()), np.zeros(tt.size)], axis=1)
        local = radial * lk.radius_m + np.outer(zz.ravel(), [0.0, 0.0, 1.0])
        pts.append(local @ T[:3, :3].T + T[:3, 3])
        nrm.append(radial @ T[:3, :3].T)
    p = np.concatenate(pts).astype(np.float32)
    n = np.concatenate(nrm).astype(np.float32)
    return FusedCloud(p, np.full((len(p), 3), 128, np.uint8), np.zeros(len(p), np.uint8), n)


def person_extent(points_m: F64) -> tuple[float, F64]:
    """The standing height the cloud suggests (its robust vertical extent, metres) and the origin
    (median xy, lowest z) a template stands on."""
    lo, hi = np.percentile(points_m[:, 2], [0.2, 99.8])
    origin = np.array([*np.median(points_m[:, :2], axis=0), lo])
    return float(hi - lo), origin


def foot_heading(points_m: F64, floor_m: float) -> tuple[float, float]:
    """The heading the feet point in (radians, 0: facing -y, as `template_skeleton` takes it) and
    the cue's strength (metres). Toes reach forward of the ankles: the points of the lowest 4 cm sit,
    on average, ahead of the ankle points 8-20 cm up nearest to them."""
    low = points_m[points_m[:, 2] < floor_m + 0.04, :2]
    band = (points_m[:, 2] > floor_m + 0.08) & (points_m[:, 2] < floor_m + 0.2)
    high = points_m[band, :2]
    if len(low) < 20 or len(high) < 20:
        return 0.0, 0.0
    _, nn = cKDTree(high).query(low, k=20)
    f = (low - high[nn].mean(axis=1)).mean(axis=0)
    return float(np.arctan2(f[0], -f[1])), float(np.hypot(*f))


def _skeleton_at(template: Skeleton, T: F64, radii: F64 | None = None) -> Skeleton:
    """`template` with every link moved to T_world_link (L, 4, 4); radii replaced when given."""
    links = []
    for i, lk in enumerate(template.links):
        r = lk.radius_m if radii is None else float(radii[i])
        links.append(replace(lk, joint_m=T[i, :3, 3].copy(), axis=T[i, :3, 2].copy(), radius_m=r))
    return Skeleton(tuple(links))


def explained(points_m: F64, skeleton: Skeleton, tol_m: float, tree: cKDTree | None = None) -> float:
    """How well a skeleton's cylinders explain a cloud, in [0, 1]: the share of the cloud's points
    within tol_m of some cylinder, times the share of the cylinders' surface within tol_m of a point."""
    T = np.stack([lk.frame() for lk in skeleton.links])
    shapes = LinkShapes(
        np.array([lk.length_m for lk in skeleton.links]), np.array([lk.radius_m for lk in skeleton.links])
    )
    d, _ = cylinder_distance(points_m, T, shapes)
    near = float(np.mean(d.min(axis=1) < tol_m))
    surf = surface_cloud(skeleton, 0.03).points_world.astype(np.float64)
    tree = tree if tree is not None else cKDTree(points_m)
    dist, _ = tree.query(surf, distance_upper_bound=tol_m)
    covered = float(np.mean(np.isfinite(dist)))
    return near * covered


def _refine_radii(points_m: F64, normals: F64 | None, skeleton: Skeleton, max_dist_m: float) -> F64:
    """Each link's radius re-measured: the median distance from its axis of the points segmented onto
    it, over the middle 80% of its length (the template's where too few points are seen)."""
    T = np.stack([lk.frame() for lk in skeleton.links])
    radii = np.array([lk.radius_m for lk in skeleton.links])
    shapes = LinkShapes(np.array([lk.length_m for lk in skeleton.links]), radii)
    labels, _ = segment(points_m, T, shapes, normals, max_dist_m)
    out = radii.copy()
    for i, lk in enumerate(skeleton.links):
        q = (points_m[labels == i] - T[i, :3, 3]) @ T[i, :3, :3]
        mid = (q[:, 2] > 0.1 * lk.length_m) & (q[:, 2] < 0.9 * lk.length_m)
        if mid.sum() >= 30:
            r = float(np.median(np.hypot(q[mid, 0], q[mid, 1])))
            # Seen from one side, a noisy surface biases the median; keep within a factor of 1.5.
            out[i] = float(np.clip(r, radii[i] / 1.5, radii[i] * 1.5))
    return out


def initialize(cloud: FusedCloud, cfg: InitConfig | None = None) -> InitResult:
    """Estimate the 15-link skeleton from one fused cloud (world frame, Z up, floor at z=0, with
    normals). Raises InitError when the cloud holds no person to fit."""
    cfg = cfg if cfg is not None else InitConfig()
    n = len(cloud)
    if n < cfg.min_points:
        raise InitError(f"no person to initialize: {n} points in the cloud (need {cfg.min_points})")
    if cloud.normals_world is None:
        raise ValueError("the cloud needs normals (fuse it with normals=True)")
    rng = np.random.default_rng(cfg.seed)
    keep = np.sort(rng.choice(n, cfg.max_points, replace=False)) if n > cfg.max_points else np.arange(n)
    sub = FusedCloud(
        cloud.points_world[keep], cloud.colors[keep], cloud.cluster[keep], cloud.normals_world[keep]
    )
    q = sub.points_world.astype(np.float64)
    height, origin = person_extent(q)
    width = float(np.max(np.ptp(q[:, :2], axis=0)))
    if not cfg.min_height_m <= height <= cfg.max_height_m or width > cfg.max_width_m:
        raise InitError(
            f"no person to initialize: the cloud is {height:.2f} m tall and {width:.2f} m wide "
            f"(a person is {cfg.min_height_m:g}-{cfg.max_height_m:g} m tall, under {cfg.max_width_m:g} m wide)"
        )
    tree = cKDTree(q)
    scored = q[rng.choice(len(q), cfg.score_points, replace=False)] if len(q) > cfg.score_points else q
    heading, cue_m = foot_heading(q, float(origin[2]))
    if cue_m >= cfg.min_foot_cue_m:
        yaws = [heading + np.radians(d) for d in cfg.heading_spread_deg]
    else:
        yaws = [2 * np.pi * h / cfg.headings for h in range(cfg.headings)]
    fits: list[tuple[float, str, Tracker, Skeleton, float, str]] = []
    scores: dict[str, float] = {}
    for yaw in yaws:
        for arms in cfg.arm_poses:
            tmpl = template_skeleton(height, origin, yaw, arms)
            tracker = Tracker(tmpl, surface_cloud(tmpl, cfg.surface_spacing_m), cfg.tracker)
            for _ in range(cfg.passes):
                res = tracker.track(sub)
            fitted = _skeleton_at(tmpl, res.T_world_link)
            s = explained(scored, fitted, cfg.explained_m, tree)
            key = f"{np.degrees(yaw):.0f}/{arms}"
            scores[key] = s
            fits.append((s, key, tracker, tmpl, float(np.degrees(yaw)), arms))
    fits.sort(key=lambda f: -f[0])
    best: tuple[float, Skeleton, float, str] | None = None
    for _, _, tracker, tmpl, yaw_deg, arms in fits[: cfg.finalists]:
        for _ in range(cfg.final_passes):
            res = tracker.track(sub)
        fitted = _skeleton_at(tmpl, res.T_world_link)
        s = explained(q, fitted, cfg.explained_m, tree)
        if best is None or s > best[0]:
            best = (s, fitted, yaw_deg, arms)
    assert best is not None
    score, skel, yaw_deg, arms = best
    if cfg.refine_radii:
        nrm = sub.normals_world.astype(np.float64) if sub.normals_world is not None else None
        T = np.stack([lk.frame() for lk in skel.links])
        skel = _skeleton_at(skel, T, _refine_radii(q, nrm, skel, cfg.tracker.segment_max_dist_m))
        score = explained(q, skel, cfg.explained_m, tree)
    return InitResult(skel, float(score), height, yaw_deg % 360.0, arms, scores)
