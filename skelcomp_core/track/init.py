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
from skelcomp_core.track.geodesic import Extrema, geodesic_extrema, point_at_distance
from skelcomp_core.track.segment import LinkShapes, cylinder_distance, segment

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

# Start poses of each arm: (upper arm, forearm) directions as (outwards, forwards, up) in the body's
# frame; the hand continues the forearm.
ARM_POSES: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "down": ((0.26, 0.0, -0.97), (0.26, 0.0, -0.97)),
    "a": ((0.71, 0.0, -0.71), (0.71, 0.0, -0.71)),
    "t": ((1.0, 0.0, 0.0), (1.0, 0.0, 0.0)),
    "forward": ((0.2, 0.98, 0.0), (0.2, 0.98, 0.0)),
    "up": ((0.34, 0.0, 0.94), (0.34, 0.0, 0.94)),
    "guard": ((0.3, 0.3, -0.9), (0.1, 0.8, 0.6)),
}
LIMBS = (("l_upperarm", "l_forearm", "l_hand"), ("r_upperarm", "r_forearm", "r_hand"),
         ("l_thigh", "l_shin", "l_foot"), ("r_thigh", "r_shin", "r_foot"))  # fmt: skip
TORSO = ("pelvis", "chest", "head")

# Standard adult proportions, as fractions of the standing height (top of the head above the soles),
# in a canonical frame: x to the person's left, y backwards (the person faces -y), z up. The numbers
# are the MakeHuman base mesh's (an average adult of 1.67 m), rounded to three places.
# (name, parent, proximal joint, distal end, joint xyz / H, axis (down arm is set by the arm pose),
#  length / H, radius / H)
V3 = tuple[float, float, float]
TEMPLATE_ROWS: tuple[tuple[str, str, str, str, V3, V3, float, float], ...] = (
    ("pelvis", "", "Hips", "Spine", (0.0, -0.008, 0.524), (0.0, 0.1, 1.0), 0.133, 0.083),
    ("chest", "pelvis", "Spine", "Neck", (0.0, 0.005, 0.657), (0.0, -0.04, 1.0), 0.191, 0.086),
    ("head", "chest", "Neck", "head_top", (0.0, -0.003, 0.848), (0.0, -0.15, 0.99), 0.154, 0.065),
    ("l_upperarm", "chest", "LeftArm", "LeftForeArm", (0.102, -0.011, 0.792), (1, 0, -1), 0.145, 0.025),
    ("l_forearm", "l_upperarm", "LeftForeArm", "LeftHand", (0, 0, 0), (1, 0, -1), 0.143, 0.020),
    ("l_hand", "l_forearm", "LeftHand", "l_hand_tip", (0, 0, 0), (1, 0, -1), 0.077, 0.022),
    ("r_upperarm", "chest", "RightArm", "RightForeArm", (-0.102, -0.011, 0.792), (-1, 0, -1), 0.145, 0.025),
    ("r_forearm", "r_upperarm", "RightForeArm", "RightHand", (0, 0, 0), (-1, 0, -1), 0.143, 0.020),
    ("r_hand", "r_forearm", "RightHand", "r_hand_tip", (0, 0, 0), (-1, 0, -1), 0.077, 0.022),
    ("l_thigh", "pelvis", "LeftUpLeg", "LeftLeg", (0.061, -0.003, 0.519), (0.1, -0.08, -0.99), 0.236, 0.046),
    ("l_shin", "l_thigh", "LeftLeg", "LeftFoot", (0, 0, 0), (0.09, 0.04, -0.99), 0.245, 0.034),
    ("l_foot", "l_shin", "LeftFoot", "l_toe_tip", (0, 0, 0), (0.08, -0.96, -0.26), 0.105, 0.031),
    ("r_thigh", "pelvis", "RightUpLeg", "RightLeg", (-0.061, -0.003, 0.519), (-.1, -.08, -.99), 0.236, 0.046),
    ("r_shin", "r_thigh", "RightLeg", "RightFoot", (0, 0, 0), (-0.09, 0.04, -0.99), 0.245, 0.034),
    ("r_foot", "r_shin", "RightFoot", "r_toe_tip", (0, 0, 0), (-0.08, -0.96, -0.26), 0.105, 0.031),
)  # fmt: skip
LINK_NAMES = tuple(row[0] for row in TEMPLATE_ROWS)


class InitError(ValueError):
    """There is no person to initialize from (the message says why, in one line)."""


def _init_tracker() -> TrackerConfig:
    """ARTICP for fitting a template: plain k-d tree (the template has no colours), no motion
    prediction (the same cloud is fitted repeatedly), wide matching (the start may be far off), and
    the hands' bend limited from the forearms' axes (a template's straight hands are no start pose
    to keep them near: within 20 degrees of it, frame 0 of CMU 01_01 @1000 fitted with a joint 60 cm
    off). Nor denoising or the root's turn, which were measured on tracking, not on this fit: with
    them the mid-motion frame of tests/test_init.py was fitted 7.0 cm off (median), 4.8 without."""
    base = TrackerConfig()
    return replace(
        base,
        denoise=replace(base.denoise, enabled=False),
        hypotheses=replace(base.hypotheses, root_turn=False),
        prediction="hold",
        matching=replace(MatchingConfig(), clustered_kdtree=False),
        icp=replace(base.icp, max_corr_dist_m=0.15, max_iterations=25),
        model=replace(base.model, fraction=1.0, shell_m=np.inf),
        joints=base.joints.hands_from_forearms(),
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
    height_factors: tuple[float, ...] = (1.15, 1.3)  # heights tried besides the cloud's extent
    heading_arms: str = "a"  # the arm pose the headings are tried with
    arm_poses: tuple[str, ...] = tuple(ARM_POSES)  # tried at the best heading; each limb picks its best
    passes: int = 3  # ARTICP passes over the cloud per start
    final_passes: int = 3  # ARTICP passes of the composed skeleton
    max_points: int = 12_000  # the cloud is subsampled to at most this many points
    score_points: int = 4000  # ...and to this many for scoring the starts
    explained_m: float = 0.03  # a point within this of a fitted cylinder is explained by it
    surface_spacing_m: float = 0.02  # the template model's point spacing on its cylinders
    refine_radii: bool = True
    limb_search: bool = True  # then search each limb's link directions exhaustively (one link at a time)
    # Then the legs re-aimed at the feet the cloud's geodesic extrema show: "shin" (the ankle and
    # the toes), "toe" (the toes only) or "off".
    geodesic_feet: str = "shin"
    extrema: int = 5  # geodesic extrema found
    search_directions: int = 50  # directions on the sphere each link tries
    search_pairs: int = 12  # the proximal link's best directions (on its own) paired with the rest's
    seed: int = 0
    tracker: TrackerConfig = field(default_factory=_init_tracker)

    def __post_init__(self) -> None:
        if self.geodesic_feet not in ("shin", "toe", "off"):
            raise ValueError(f"geodesic_feet must be shin, toe or off, got {self.geodesic_feet!r}")
        if unknown := set(self.arm_poses) - set(ARM_POSES):
            raise ValueError(f"unknown arm poses {sorted(unknown)}: use {', '.join(ARM_POSES)}")
        if self.headings < 1 or self.passes < 1 or self.final_passes < 0 or not self.arm_poses:
            raise ValueError("headings and passes must be positive, arm_poses not empty")


@dataclass(frozen=True)
class InitResult:
    """The estimated skeleton and how well it explains the cloud."""

    skeleton: Skeleton
    confidence: float  # in [0, 1]: explained share of the cloud times covered share of the model
    height_m: float  # the height the template was scaled to
    heading_deg: float  # the winning start's heading (0: facing -y)
    scores: dict[str, float]  # every start's explained score, keyed "heading/arms/height"
    method: str = "geometry"  # or "keypoints" (skelcomp_core.track.keypoints)
    frames_used: int = 1  # the frames whose estimates it is the median of (track/refine.py)


def _rot_z(yaw: float) -> F64:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def template_skeleton(
    height_m: float, origin_m: F64, heading_rad: float = 0.0, arms: str = "down"
) -> Skeleton:
    """The template at standing height `height_m`, soles at origin_m's z, the pelvis above origin_m's
    xy, turned `heading_rad` about the vertical (0: facing -y), arms abducted as `arms` says."""
    upper, fore = ARM_POSES[arms]
    R = _rot_z(heading_rad)
    names = list(LINK_NAMES)
    links: list[Link] = []
    for name, parent, jname, ename, joint, axis, length, radius in TEMPLATE_ROWS:
        a = np.asarray(axis, dtype=np.float64)
        if "arm" in name or "hand" in name:
            d = upper if "upper" in name else fore
            a = np.array([np.sign(a[0]) * d[0], -d[1], d[2]])  # the body faces -y
        a = a / np.linalg.norm(a)
        if parent and not any(joint):  # attached at the parent's distal end
            p = links[names.index(parent)].end_m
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


def skeleton_at(template: Skeleton, T: F64, radii: F64 | None = None) -> Skeleton:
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


def prepare(cloud: FusedCloud, cfg: InitConfig, rng: np.random.Generator) -> tuple[FusedCloud, float, F64]:
    """The cloud subsampled to cfg.max_points, its vertical extent and the origin a template stands
    on (`person_extent`). InitError when it holds no person: too few points, or not a person's size."""
    n = len(cloud)
    if n < cfg.min_points:
        raise InitError(f"no person to initialize: {n} points in the cloud (need {cfg.min_points})")
    if cloud.normals_world is None:
        raise ValueError("the cloud needs normals (fuse it with normals=True)")
    keep = np.sort(rng.choice(n, cfg.max_points, replace=False)) if n > cfg.max_points else np.arange(n)
    sub = FusedCloud(
        cloud.points_world[keep], cloud.colors[keep], cloud.cluster[keep], cloud.normals_world[keep]
    )
    q = sub.points_world.astype(np.float64)
    extent, origin = person_extent(q)
    width = float(np.max(np.ptp(q[:, :2], axis=0)))
    if not cfg.min_height_m <= extent <= cfg.max_height_m or width > cfg.max_width_m:
        raise InitError(
            f"no person to initialize: the cloud is {extent:.2f} m tall and {width:.2f} m wide "
            f"(a person is {cfg.min_height_m:g}-{cfg.max_height_m:g} m tall, "
            f"under {cfg.max_width_m:g} m wide)"
        )
    return sub, extent, origin


def measured_radii(sub: FusedCloud, skeleton: Skeleton, cfg: InitConfig) -> F64:
    """Each link's radius measured on the (subsampled) cloud about `skeleton`'s links (`_refine_radii`)."""
    q = sub.points_world.astype(np.float64)
    nrm = sub.normals_world.astype(np.float64) if sub.normals_world is not None else None
    return _refine_radii(q, nrm, skeleton, cfg.tracker.segment_max_dist_m)


def initialize(cloud: FusedCloud, cfg: InitConfig | None = None) -> InitResult:
    """Estimate the 15-link skeleton from one fused cloud (world frame, Z up, floor at z=0, with
    normals). Raises InitError when the cloud holds no person to fit."""
    cfg = cfg if cfg is not None else InitConfig()
    rng = np.random.default_rng(cfg.seed)
    sub, extent, origin = prepare(cloud, cfg, rng)
    q = sub.points_world.astype(np.float64)
    height = extent
    tree = cKDTree(q)
    scored = q[rng.choice(len(q), cfg.score_points, replace=False)] if len(q) > cfg.score_points else q
    heading, cue_m = foot_heading(q, float(origin[2]))
    if cue_m >= cfg.min_foot_cue_m:
        yaws = [heading + np.radians(d) for d in cfg.heading_spread_deg]
    else:
        yaws = [2 * np.pi * h / cfg.headings for h in range(cfg.headings)]
    scores: dict[str, float] = {}

    def fit(yaw: float, arms: str, h: float) -> tuple[float, F64]:
        tmpl = template_skeleton(h, origin, yaw, arms)
        tracker = Tracker(tmpl, surface_cloud(tmpl, cfg.surface_spacing_m), cfg.tracker)
        for _ in range(cfg.passes):
            T = tracker.track(sub).T_world_link
        score = explained(scored, skeleton_at(tmpl, T), cfg.explained_m, tree)
        scores[f"{np.degrees(yaw) % 360.0:.0f}/{arms}/{h:.2f}m"] = score
        return score, T

    # The heading first (it decides the torso), then the height (a crouching person is shorter than
    # they stand), then every arm pose at the best heading and height.
    by_yaw = [(*fit(yaw, cfg.heading_arms, extent), yaw) for yaw in yaws]
    score0, T_base, yaw = max(by_yaw, key=lambda f: f[0])
    height = extent
    for f in cfg.height_factors:
        s, T = fit(yaw, cfg.heading_arms, extent * f)
        if s > score0:
            score0, T_base, height = s, T, extent * f
    candidates = [T_base] + [fit(yaw, arms, height)[1] for arms in cfg.arm_poses if arms != cfg.heading_arms]
    if height == extent:
        candidates += [T for _, T, _ in by_yaw]
    base = template_skeleton(height, origin, yaw, cfg.heading_arms)
    T = _compose(base, T_base, candidates, scored, tree, cfg.explained_m)
    if cfg.limb_search:
        T = _search_limbs(base, T, scored, tree, cfg.explained_m, cfg.search_directions, cfg.search_pairs)
    composed = skeleton_at(base, T)
    tracker = Tracker(composed, surface_cloud(composed, cfg.surface_spacing_m), cfg.tracker)
    for _ in range(cfg.final_passes):
        T = tracker.track(sub).T_world_link
    if cfg.geodesic_feet != "off":
        T = _snap_feet(base, T, geodesic_extrema(q, cfg.extrema), aim_shins=cfg.geodesic_feet == "shin")
    skel = skeleton_at(base, _attached(base, T))
    if cfg.refine_radii:
        skel = skeleton_at(skel, T, measured_radii(sub, skel, cfg))
    score = explained(q, skel, cfg.explained_m, tree)
    return InitResult(skel, float(score), height, float(np.degrees(yaw)) % 360.0, scores)


def _snap_feet(base: Skeleton, T: F64, ext: Extrema, aim_shins: bool, reach_m: float = 0.5) -> F64:
    """The legs re-aimed at the feet that the cloud's geodesic extrema show. The two lowest extrema
    are the toe tips, given to the legs in the pairing nearer their current toe tips. With
    `aim_shins`, each shin is turned about its knee onto the ankle: the point at the foot's length
    from the toe tip along the limb's centreline. Then each foot points at its toe tip. (Moving the
    knee as well, by two-link IK, was worse: a hip placed a few cm low bends a straight leg.) A toe
    tip farther than reach_m from the leg's current one is not trusted."""
    T = T.copy()
    names = list(base.names)
    feet = ext.extrema[np.argsort(ext.nodes_m[ext.extrema, 2])[:2]]
    if len(feet) < 2:
        return T
    legs = [[names.index(n) for n in limb] for limb in LIMBS[2:]]
    tips = [T[lg[2], :3, 3] + T[lg[2], :3, 2] * base.links[lg[2]].length_m for lg in legs]
    toes = ext.nodes_m[feet]
    straight = np.linalg.norm(toes[0] - tips[0]) + np.linalg.norm(toes[1] - tips[1])
    crossed = np.linalg.norm(toes[1] - tips[0]) + np.linalg.norm(toes[0] - tips[1])
    order = feet if straight <= crossed else feet[::-1]
    for leg, node, tip in zip(legs, order, tips, strict=True):
        toe = ext.nodes_m[int(node)]
        if np.linalg.norm(toe - tip) > reach_m:
            continue
        shin_m, foot_m = base.links[leg[1]].length_m, base.links[leg[2]].length_m
        if aim_shins:
            ankle = point_at_distance(ext.centreline(int(node), 0.08), toe, foot_m)
            _aim(T, leg, 1, T[leg[1], :3, 3].copy(), ankle - T[leg[1], :3, 3])
        ankle = T[leg[1], :3, 3] + T[leg[1], :3, 2] * shin_m
        _aim(T, leg, 2, ankle, toe - ankle)
    return T


def _attached(template: Skeleton, T: F64) -> F64:
    """T with every child's joint put back where the template attaches it to its parent (a slid
    shoulder, a limb carried over from another start): forward kinematics, root first."""
    T = T.copy()
    for i, lk in enumerate(template.links):
        if lk.parent < 0:
            continue
        Tp = template.links[lk.parent].frame()
        offset = Tp[:3, :3].T @ (lk.joint_m - Tp[:3, 3])  # the joint in the parent's frame
        T[i, :3, 3] = T[lk.parent, :3, :3] @ offset + T[lk.parent, :3, 3]
    return T


def _shapes(skeleton: Skeleton) -> LinkShapes:
    return LinkShapes(
        np.array([lk.length_m for lk in skeleton.links]), np.array([lk.radius_m for lk in skeleton.links])
    )


def limb_score(
    points_m: F64, tree: cKDTree, skeleton: Skeleton, T: F64, limb: I64, others: I64, tol_m: float
) -> float:
    """How well one limb at poses T explains the cloud: the points near its cylinders that no other
    link (`others`) explains, times the share of its surface near a point."""
    shapes = _shapes(skeleton)
    d, _ = cylinder_distance(points_m, T, shapes)
    own = d[:, limb].min(axis=1) < tol_m
    taken = d[:, others].min(axis=1) < tol_m
    claimed = float(np.count_nonzero(own & ~taken))
    moved = skeleton_at(skeleton, T)
    surf = surface_cloud(Skeleton(moved.links), 0.03)
    on_limb = np.isin(_surface_link(moved, 0.03), limb)
    dist, _ = tree.query(surf.points_world[on_limb].astype(np.float64), distance_upper_bound=tol_m)
    return claimed * float(np.mean(np.isfinite(dist)))


def _surface_link(skeleton: Skeleton, spacing_m: float) -> I64:
    """(N,) the link of each of `surface_cloud(skeleton, spacing_m)`'s points."""
    counts = [
        max(3, int(np.ceil(lk.length_m / spacing_m)))
        * max(8, int(np.ceil(2 * np.pi * lk.radius_m / spacing_m)))
        for lk in skeleton.links
    ]
    return np.repeat(np.arange(len(counts)), counts)


def _compose(
    base: Skeleton, T_base: F64, candidates: list[F64], points_m: F64, tree: cKDTree, tol_m: float
) -> F64:
    """T_base with each limb replaced by the candidate fit that explains the cloud best with it, the
    limb carried over relative to its parent (chest or pelvis) so the joints stay attached."""
    T = T_base.copy()
    names = list(base.names)
    torso = np.array([names.index(n) for n in TORSO])
    limbs = [np.array([names.index(n) for n in limb]) for limb in LIMBS]
    for k, limb in enumerate(limbs):
        parent = base.links[int(limb[0])].parent
        others = np.concatenate([torso] + [lb for j, lb in enumerate(limbs) if j != k])
        best, best_T = -1.0, T[limb]
        for C in candidates:
            trial = T.copy()
            move = T[parent] @ np.linalg.inv(C[parent])
            trial[limb] = move @ C[limb]
            s = limb_score(points_m, tree, base, trial, limb, others, tol_m)
            if s > best:
                best, best_T = s, trial[limb]
        T[limb] = best_T
    return T


def _sphere(n: int) -> F64:
    """(n, 3) unit vectors spread evenly over the sphere (a Fibonacci lattice)."""
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    phi = np.pi * (1 + 5**0.5) * k
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _segment_distance(points_m: F64, start: F64, dirs: F64, length: float, radius: float) -> F64:
    """(N, D) distance of each point to the cylinder mantles from `start` along each of `dirs`."""
    rel = points_m - start
    t = rel @ dirs.T  # (N, D)
    radial = np.sqrt(np.maximum((rel * rel).sum(axis=1)[:, None] - t * t, 0.0))
    over = np.maximum(0.0, np.maximum(-t, t - length))
    out: F64 = np.hypot(radial - radius, over)
    return out


def _mantle(start: F64, axis: F64, length: float, radius: float, spacing_m: float = 0.03) -> F64:
    lk = Link("x", -1, start, axis, length, radius)
    return surface_cloud(Skeleton((lk,)), spacing_m).points_world.astype(np.float64)


def _unit_mantle(spacing_m: float, length: float, radius: float) -> F64:
    """(M, 3) mantle samples of a cylinder along +z from the origin."""
    lk = Link("x", -1, np.zeros(3), np.array([0.0, 0.0, 1.0]), length, radius)
    return surface_cloud(Skeleton((lk,)), spacing_m).points_world.astype(np.float64)


def _mantles(starts: F64, dirs: F64, unit: F64) -> F64:
    """(S, D, M, 3) `unit` mantle samples turned onto each of `dirs` from each of `starts` (S, 3)."""
    R = np.stack([_rotation_between(np.array([0.0, 0.0, 1.0]), d) for d in dirs])  # (D, 3, 3)
    turned = np.einsum("dij,mj->dmi", R, unit)
    out: F64 = starts[:, None, None, :] + turned[None]
    return out


def _search_limbs(
    base: Skeleton, T: F64, points_m: F64, tree: cKDTree, tol_m: float, n_dirs: int, top_pairs: int = 12
) -> F64:
    """Each limb re-aimed by exhaustive search: every pair of directions (of `n_dirs` on the sphere)
    for its proximal link and for the rest of it (forearm and hand straight, or the shin; a foot is
    then aimed on its own). A pose scores the cloud points near it that no other link explains, times
    the share of its mantle near a cloud point (a limb through the torso or in the air scores low).
    The current pose competes too; the joints stay attached, the subtree follows."""
    T = T.copy()
    names = list(base.names)
    dirs = _sphere(n_dirs)
    shapes = _shapes(base)
    for limb in LIMBS:
        idx = [names.index(n) for n in limb]
        others = [i for i in range(len(names)) if i not in idx]
        d_other, _ = cylinder_distance(
            points_m, T[others], LinkShapes(shapes.lengths_m[others], shapes.radii_m[others])
        )
        # A point counts for the limb where it is near the limb and nearer it than to any other link.
        reach = float(sum(shapes.lengths_m[j] for j in idx)) + 0.1
        j0 = T[idx[0], :3, 3].copy()
        near = (np.linalg.norm(points_m - j0, axis=1) < reach) & (d_other.min(axis=1) > 0.003)
        pts, bound = points_m[near], np.minimum(d_other[near].min(axis=1), tol_m)[:, None]
        if len(pts) < 10:
            continue
        # Only the big links are solid enough to rule out a limb lying inside them.
        big = [i for i in others if names[i] in (*TORSO, "l_thigh", "r_thigh")]
        solids = (T[big], LinkShapes(shapes.lengths_m[big], shapes.radii_m[big]))
        is_arm = "arm" in limb[0]
        chain = idx if is_arm else idx[:2]
        L0, r0 = float(shapes.lengths_m[chain[0]]), float(shapes.radii_m[chain[0]])
        L1 = float(sum(shapes.lengths_m[j] for j in chain[1:]))
        r1 = float(shapes.radii_m[chain[1]])
        cur0, cur1 = T[chain[0], :3, 2], T[chain[1], :3, 2]
        d0 = np.vstack([dirs, cur0])  # (D0, 3): the current direction competes
        d1 = np.vstack([dirs, cur1])
        near0 = _segment_distance(pts, j0, d0, L0, r0) < bound  # (N, D0)
        cov0 = _covered(tree, _mantles(j0[None], d0, _unit_mantle(0.04, L0, r0))[0], tol_m, solids)  # (D0,)
        # Only the proximal link's best directions on its own are paired (and the current one).
        top = np.unique(np.append(np.argsort(-near0.sum(axis=0) * cov0)[:top_pairs], len(d0) - 1))
        d0, near0, cov0 = d0[top], near0[:, top], cov0[top]
        elbows = j0 + d0 * L0  # (D0, 3)
        # Points near the lower link for every (elbow, direction): (D0, N, D1).
        near1 = np.stack([_segment_distance(pts, e, d1, L1, r1) < bound for e in elbows])
        claimed = (near0.T[:, :, None] | near1).sum(axis=1)  # (D0, D1)
        cov1 = _covered(tree, _mantles(elbows, d1, _unit_mantle(0.04, L1, r1)), tol_m, solids)  # (D0, D1)
        w0, w1 = L0 * r0, L1 * r1  # mantle areas, up to 2 pi
        score = claimed * (w0 * cov0[:, None] + w1 * cov1) / (w0 + w1)
        a, b = np.unravel_index(int(np.argmax(score)), score.shape)
        _aim(T, idx, 0, j0, d0[a])
        _aim(T, idx, 1, elbows[a], d1[b])
        if not is_arm:
            _aim_foot(T, idx, base, pts, bound, tree, dirs, tol_m, solids)
    return T


def _covered(tree: cKDTree, samples: F64, tol_m: float, solids: tuple[F64, LinkShapes] | None = None) -> F64:
    """The share of each sample set (..., M, 3) within tol_m of the cloud in `tree`, not counting
    samples inside one of the `solids` (T_world_link and shapes of other links): (...)."""
    flat = samples.reshape(-1, 3)
    dist, _ = tree.query(flat, distance_upper_bound=tol_m)
    ok = np.isfinite(dist)
    if solids is not None:
        T, shapes = solids
        for k in range(len(T)):
            local = (flat - T[k, :3, 3]) @ T[k, :3, :3]
            inside = (np.hypot(local[:, 0], local[:, 1]) < shapes.radii_m[k]) & (local[:, 2] > 0)
            ok &= ~(inside & (local[:, 2] < shapes.lengths_m[k]))
    out: F64 = ok.reshape(samples.shape[:-1]).mean(axis=-1)
    return out


def _aim(T: F64, idx: list[int], k: int, start: F64, axis: F64) -> None:
    """Turn link idx[k] about `start` (its joint) onto `axis`; the links after it in idx follow."""
    R = _rotation_between(T[idx[k], :3, 2], axis / np.linalg.norm(axis))
    for j in idx[k:]:
        T[j, :3, :3] = R @ T[j, :3, :3]
        T[j, :3, 3] = start + R @ (T[j, :3, 3] - T[idx[k], :3, 3])
    T[idx[k], :3, 3] = start


def _aim_foot(
    T: F64,
    idx: list[int],
    base: Skeleton,
    pts: F64,
    bound: F64,
    tree: cKDTree,
    dirs: F64,
    tol_m: float,
    solids: tuple[F64, LinkShapes],
) -> None:
    i = idx[2]
    ankle = T[idx[1], :3, 3] + T[idx[1], :3, 2] * base.links[idx[1]].length_m
    L, r = base.links[i].length_m, base.links[i].radius_m
    # Toes point forwards: only directions within about 70 degrees of the template's forward count.
    fwd = base.links[i].axis * np.array([1.0, 1.0, 0.0])
    fwd /= np.linalg.norm(fwd)
    d = np.vstack([dirs[dirs @ fwd > 0.35], T[i, :3, 2]])
    claimed = (_segment_distance(pts, ankle, d, L, r) < bound).sum(axis=0)
    cover = _covered(tree, _mantles(ankle[None], d, _unit_mantle(0.03, L, r))[0], tol_m, solids)
    _aim(T, idx, 2, ankle, d[int(np.argmax(claimed * cover))])


def _rotation_between(a: F64, b: F64) -> F64:
    """The smallest rotation taking unit vector a to unit vector b."""
    v = np.cross(a, b)
    c = float(a @ b)
    if c < -1 + 1e-9:
        p = np.cross(a, [1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.cross(a, [0.0, 1.0, 0.0])
        p /= np.linalg.norm(p)
        return 2 * np.outer(p, p) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    out: F64 = np.eye(3) + vx + vx @ vx / (1 + c)
    return out
