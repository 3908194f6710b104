"""ARTICP: articulated ICP with global fitting (Lien & Bajcsy, Sec. 3).

One `Tracker` per stream. It builds the model P from the first frame (segmented onto the initial
skeleton, every point stored in its link's frame), then `track(cloud)` fits the skeleton to each new
cloud Q:

1. predict: the last frame's poses, all moved by how far the cloud moved: the mean shift of the
   capture clusters' centroids, over the clusters both clouds have and weighted by the smaller
   point count (`centroid_shift`, from `FusedCloud.cluster_sums`; no shift for the first cloud after
   the model or a restart). `prediction` "hold" keeps the last poses, "velocity" extrapolates each
   link from the last two fits (constant velocity);
2. cluster Q by normal and colour into an (n, c)-clustered k-d tree (compiled: a voxel grid of
   the clustered cells);
3. hierarchical ICP, root first then breadth-first: each link's update is applied to its whole
   subtree before its children are fitted, and a child rotates about its joint (articulation). The
   links of one depth are fitted side by side in one batched ICP (point-to-plane steps blended with
   point-to-point ones), the forearms also from their straightened pose and from where they would
   be had they kept swinging (the better fit wins; a start clearly behind its rival stops early);
   limbs keep the spin of the smallest turn from their start pose relative to their parent;
4. global fitting: segment Q with the fitted skeleton, compare each link's second moments of P_l and
   Q_l (Eq. 4) and refit the links that fail (S-) against the points they should explain (Q-),
   from where ICP left them and from the restarts of `global_fit.restarts` side by side, keeping
   the refit if it lowers the global error;
5. stray points: a limb fitted to the wrong points can pass that test while its own points lie
   unexplained beside it; an upper arm with enough of them near its shoulder is turned to point at
   them and refitted, its subtree after it, kept if that explains them (`_recover_strays`).

The settings are `config.TrackerConfig`, one section per stage.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import partial

import numpy as np
import numpy.typing as npt

from skelcomp_core.camera import FusedCloud
from skelcomp_core.jit import require as require_kernels
from skelcomp_core.skeleton import Skeleton
from skelcomp_core.track.config import TrackerConfig
from skelcomp_core.track.denoise import project_to_planes, project_to_planes_numpy
from skelcomp_core.track.icp import ICPConfig, MultiICPResult, align, limit_twist, multi_icp
from skelcomp_core.track.levelicp import Rivals, Targets, fit_level, make_targets, place
from skelcomp_core.track.levelpose import apply_level
from skelcomp_core.track.nckdtree import (
    NCKDTree,
    NeighbourCache,
    PlainKDTree,
    cell_coordinates,
    cell_ids,
    colour_cells,
    compatibility_table,
)
from skelcomp_core.track.segment import (
    LinkShapes,
    claim,
    link_moments,
    second_moments,
    segment,
    segment_compiled,
)

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
U8 = npt.NDArray[np.uint8]
Clock = Callable[[], float]


@dataclass(frozen=True)
class TrackResult:
    """The fitted skeleton of one frame and how it was found."""

    T_world_link: F64  # (L, 4, 4)
    points_m: F64  # (P, 3) world positions of `Tracker.point_names`
    degraded: bool  # pose held (too few points), or fitted on fewer clusters than the rig has
    reason: str
    iterations: I64  # (L,) ICP updates per link, all passes
    link_error_m: F64  # (L,) final RMS correspondence distance per link (nan if not fitted)
    global_error: F64  # (L,) relative second-moment error after fitting (Eq. 4)
    refitted: tuple[str, ...]  # links refitted by global fitting
    input_points: int
    timings_ms: dict[str, float]
    labels: I64 | None = None  # (N,) link of each input point under the final poses, -1 for none

    @property
    def unexplained(self) -> float:
        """Share of the input points that no link explains (nan for a held pose): see track/loss.py."""
        if self.labels is None or len(self.labels) == 0:
            return float("nan")
        return float(np.mean(self.labels < 0))


@dataclass(frozen=True)
class Model:
    """The segmented model P: points, normals and colours in their link's frame."""

    link: I64  # (M,)
    points_link: F64  # (M, 3)
    normals_link: F64  # (M, 3)
    colors: U8  # (M, 3)
    moments: F64  # (L, 3, 3) second moments of P_l about the joint, link frame
    counts: I64  # (L,) |P_l|
    share: F64  # (L,) share of the first cloud's points each link explained


def build_model(
    cloud: FusedCloud,
    T0: F64,
    shapes: LinkShapes,
    fraction: float = 1.0,
    min_link_points: int | npt.NDArray[np.int64] = 60,
    max_link_points: int | npt.NDArray[np.int64] = 100_000,
    segment_max_dist_m: float = 0.12,
    seed: int = 0,
    shell_m: float = np.inf,
) -> Model:
    """Segment a first cloud onto links at poses T0 and keep `fraction` of each link's points (at
    least min_link_points, at most max_link_points; each one for all or (L,) per link), in link
    coordinates. The cloud needs normals."""
    if cloud.normals_world is None:
        raise ValueError("the first cloud needs normals (fuse it with normals=True)")
    rng = np.random.default_rng(seed)
    pts_all = cloud.points_world.astype(np.float64)
    nrm_all = cloud.normals_world.astype(np.float64)
    labels, dist = segment(pts_all, T0, shapes, nrm_all, segment_max_dist_m)
    L = len(T0)
    # A limb's points far off its cylinder surface are ambiguous (a forearm folded against the
    # chest, the chest behind an arm): a tracking model does better without them.
    thin = shapes.radii_m < 0.1
    labels = np.where((labels >= 0) & (dist > shell_m) & thin[np.maximum(labels, 0)], -1, labels)
    # Keep the same share of every link, but at least min_link_points: a uniform draw would leave a
    # hand with a dozen points.
    keep_parts = []
    least = np.broadcast_to(np.asarray(min_link_points, dtype=np.int64), (L,))
    most = np.broadcast_to(np.asarray(max_link_points, dtype=np.int64), (L,))
    for i in range(L):
        members = np.flatnonzero(labels == i)
        want = min(max(round(fraction * len(members)), int(least[i])), int(most[i]))
        keep_parts.append(rng.choice(members, min(want, len(members)), replace=False))
    keep = np.sort(np.concatenate(keep_parts))
    pts, nrm, lab, col = pts_all[keep], nrm_all[keep], labels[keep], cloud.colors[keep]
    R = T0[lab, :3, :3]
    t = T0[lab, :3, 3]
    p_link = np.einsum("nji,nj->ni", R, pts - t)
    n_link = np.einsum("nji,nj->ni", R, nrm)
    moments = np.stack([second_moments(p_link[lab == i]) for i in range(L)])
    counts = np.bincount(lab, minlength=L).astype(np.int64)
    share = np.bincount(labels[labels >= 0], minlength=L) / max(1, len(labels))
    return Model(lab.astype(np.int64), p_link, n_link, col, moments, counts, share.astype(np.float64))


def _slerp_dir(a: F64, b: F64, f: float) -> F64:
    """The unit vector a fraction f of the way from unit a to unit b along the great circle."""
    w = float(np.arccos(np.clip(a @ b, -1.0, 1.0)))
    if w < 1e-9:
        return a.copy()
    out: F64 = (np.sin((1 - f) * w) * a + np.sin(f * w) * b) / np.sin(w)
    return out / float(np.linalg.norm(out))


def _give_up(
    updates: I64, pairs: I64, err: F64, rival: I64, cap: I64, patience: int, gain: float
) -> npt.NDArray[np.bool_]:
    """multi_icp's give_up for one level: a group past its iteration cap, or an extra start
    (rival[k] >= 0: the group of the same link's first start) that after `patience` updates has
    fewer pairs than its rival by the factor `gain` (it would lose `Tracker._better`)."""
    behind = (rival >= 0) & (updates >= patience) & (pairs * gain < pairs[np.maximum(rival, 0)])
    out: npt.NDArray[np.bool_] = behind | (updates >= cap)
    return out


def _about(R: F64, c: F64) -> F64:
    """(4, 4) the world transform turning by the rotation R about the point c."""
    P = np.eye(4)
    P[:3, :3] = R
    P[:3, 3] = c - R @ c
    return P


def _invert(T: F64) -> F64:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


class Tracker:
    """Tracks one skeleton through a stream of fused clouds."""

    def __init__(
        self,
        skeleton: Skeleton,
        first_cloud: FusedCloud,
        cfg: TrackerConfig | None = None,
        clock: Clock | None = None,
    ) -> None:
        """`first_cloud` must carry normals (fuse with normals=True). `clock` (seconds) is only used to
        report per-stage timings; the core never reads a clock of its own."""
        self.cfg = cfg if cfg is not None else TrackerConfig()
        self.skeleton = skeleton
        self._clock = clock
        L = len(skeleton)
        self.shapes = LinkShapes(
            np.array([lk.length_m for lk in skeleton.links]), np.array([lk.radius_m for lk in skeleton.links])
        )
        self._init_topology()
        if self.cfg.compiled:
            require_kernels()
        T0 = np.stack([lk.frame() for lk in skeleton.links])
        self._init_rest_pose(T0)
        self._init_link_settings()
        self.model = self._build_model(self._denoised(first_cloud), T0)
        # The share of the first cloud's points no link explains at T0 (track/loss.py's baseline).
        qn0 = None if first_cloud.normals_world is None else first_cloud.normals_world.astype(np.float64)
        self.unexplained0 = float(
            np.mean(self._segment(first_cloud.points_world.astype(np.float64), T0, qn0) < 0)
        )
        self._rows = [np.flatnonzero(self.model.link == i) for i in range(L)]
        clusters = self.cfg.matching.clusters
        self._colour_cells = colour_cells(self.model.colors, clusters) if self.cfg.compiled else None
        self._T0 = T0
        self._poses = [T0, T0]  # the last two fitted poses, newest last
        self._swing: dict[int, F64] = {}  # this frame's swing starts (_swing_axis), by link
        self._turn: F64 | None = None  # this frame's root turn (_root_turn), a (3, 3) rotation
        self._cluster_sums: tuple[F64, I64] | None = None  # per-cluster point sums of the last cloud
        self._frame_tree: NCKDTree | PlainKDTree | Targets | None = None
        self._qn: F64 | None = None  # this frame's normals
        self._refit_wait = np.zeros(L, np.int64)  # frames until a failing link may be refitted again
        self._refit_backoff = np.ones(L, np.int64)
        self._aim_wait = np.zeros(L, np.int64)  # the same for aimed refits (`_recover_strays`)
        self._aim_backoff = np.ones(L, np.int64)
        self.frames = 0

    def restart(self) -> None:
        """Track on from the initial skeleton's pose, as after construction (the model stays): for
        a stream that went back to the frame the skeleton describes, such as a replay's loop."""
        L = len(self.skeleton)
        self._poses = [self._T0, self._T0]
        self._cluster_sums = None
        self._refit_wait = np.zeros(L, np.int64)
        self._refit_backoff = np.ones(L, np.int64)
        self._aim_wait = np.zeros(L, np.int64)
        self._aim_backoff = np.ones(L, np.int64)
        self.frames = 0

    # -- set-up ---------------------------------------------------------------------------------
    def _init_topology(self) -> None:
        """Parents, depths, the breadth-first order, subtrees and children of the skeleton's links."""
        skeleton = self.skeleton
        L = len(skeleton)
        self.parents = skeleton.parents
        self.depth = skeleton.depth()
        self.order = np.argsort(self.depth, kind="stable")  # breadth-first: parents before children
        self.subtree = [self._subtree(i) for i in range(L)]
        self._sub_ptr = np.cumsum([0] + [len(t) for t in self.subtree]).astype(np.int64)
        self._sub_idx = np.concatenate(self.subtree).astype(np.int64)
        self.children_of = [skeleton.children(i) for i in range(L)]
        self._has_children = np.array([bool(ch) for ch in self.children_of])
        self.levels = [np.flatnonzero(self.depth == d) for d in range(int(self.depth.max()) + 1)]

    def _init_rest_pose(self, T0: F64) -> None:
        """What the start poses T0 fix: joints in their parents' frames, the named points, each
        link's rotation relative to its parent and which links' spin is observable."""
        skeleton = self.skeleton
        L = len(skeleton)
        # Each child's joint, fixed in its parent's frame: where the articulation pins it.
        self.joint_in_parent = np.zeros((L, 3))
        for i, lk in enumerate(skeleton.links):
            if lk.parent >= 0:
                Tp = _invert(T0[lk.parent])
                self.joint_in_parent[i] = Tp[:3, :3] @ lk.joint_m + Tp[:3, 3]
        self.point_names, self._point_src = self._named_points()
        # Each link's rotation relative to its parent at the start (global fitting re-seeds from it).
        self.rel_rest = np.stack(
            [
                T0[lk.parent, :3, :3].T @ T0[i, :3, :3] if lk.parent >= 0 else np.eye(3)
                for i, lk in enumerate(skeleton.links)
            ]
        )
        # A link's spin about its own axis is observable only where children hang off the axis
        # (hips, shoulders); limbs and the head are near-cylinders whose spin is noise.
        self.twist_gain = np.zeros(L)
        for i, lk in enumerate(skeleton.links):
            for c in self.children_of[i]:
                off_axis = float(np.hypot(*self.joint_in_parent[c][:2]))
                if off_axis > 0.5 * lk.radius_m:
                    self.twist_gain[i] = self.cfg.joints.twist_gain
            if lk.parent < 0:
                self.twist_gain[i] = 1.0

    def _init_link_settings(self) -> None:
        """The per-link settings the configuration names links for, checked against the skeleton."""
        c, links = self.cfg, self.skeleton.links
        limits = dict(c.joints.bend_limits_deg)
        caps = dict(c.link_max_iterations)
        known = {lk.name for lk in links}
        named_links = {
            "carried": c.carried, "global_fit.no_refit": c.global_fit.no_refit,
            "global_fit.aim_links": c.global_fit.aim_links,
            "hypotheses.links": c.hypotheses.links, "joints.bend_limits_deg": tuple(limits),
            "joints.bend_from_start": c.joints.bend_from_start,
            "link_max_iterations": tuple(caps), "joints.slack_m": tuple(dict(c.joints.slack_m)),
            "model.link_min_points": tuple(dict(c.model.link_min_points)),
            "model.link_max_points": tuple(dict(c.model.link_max_points)),
        }  # fmt: skip
        for what, named in named_links.items():
            unknown = sorted(set(named) - known)
            if unknown:
                raise ValueError(f"TrackerConfig.{what} names links the skeleton lacks: {', '.join(unknown)}")
        self._bend_limit = np.array(
            [np.radians(limits.get(lk.name, 180.0)) if lk.parent >= 0 else np.pi for lk in links]
        )
        # What a link's bend is measured from, in its parent's frame: the parent's axis, or the
        # link's own start direction (joints.bend_from_start).
        self._bend_ref = np.tile([0.0, 0.0, 1.0], (len(links), 1))
        for i, lk in enumerate(links):
            if lk.name in c.joints.bend_from_start:
                self._bend_ref[i] = self.rel_rest[i][:, 2]
        # Links too small to fit reliably ride on their parent at their start relative pose.
        self._carried = {i for i, lk in enumerate(links) if lk.name in c.carried}
        self._hyp = {i for i, lk in enumerate(links) if lk.name in c.hypotheses.links}
        self._max_updates = np.array([caps.get(lk.name, c.icp.max_iterations) for lk in links])
        least, most = dict(c.model.link_min_points), dict(c.model.link_max_points)
        self._min_points = np.array([least.get(lk.name, c.model.min_link_points) for lk in links], np.int64)
        self._max_points = np.array([most.get(lk.name, c.model.max_link_points) for lk in links], np.int64)
        slack = dict(c.joints.slack_m)
        self._slack = np.array([slack.get(lk.name, 0.0) if lk.parent >= 0 else 0.0 for lk in links])
        self._fixed = self._carried | {i for i, lk in enumerate(links) if lk.name in c.global_fit.no_refit}
        self._aim = [i for i, lk in enumerate(links) if lk.name in c.global_fit.aim_links and lk.parent >= 0]
        # How far from its joint a link's stray points may lie: the link and its (longest) child.
        self._reach = np.array(
            [lk.length_m + max((links[j].length_m for j in self.children_of[i]), default=0.0)
             for i, lk in enumerate(links)]
        )  # fmt: skip

    def _subtree(self, i: int) -> I64:
        out = [i]
        for j in range(i + 1, len(self.skeleton)):
            if self.parents[j] in out:
                out.append(j)
        return np.array(out, dtype=np.int64)

    def _named_points(self) -> tuple[tuple[str, ...], list[tuple[int, float]]]:
        """Joint names (proximal joints, then leaf ends) and where to read them: (link, axial offset)."""
        names: list[str] = []
        src: list[tuple[int, float]] = []
        for i, lk in enumerate(self.skeleton.links):
            if lk.joint_name and lk.joint_name not in names:
                names.append(lk.joint_name)
                src.append((i, 0.0))
        for i, lk in enumerate(self.skeleton.links):
            if lk.end_name and lk.end_name not in names:
                names.append(lk.end_name)
                src.append((i, lk.length_m))
        return tuple(names), src

    def _denoised(self, cloud: FusedCloud) -> FusedCloud:
        """The cloud the tracker fits: `cloud`, or with `denoise` its points on their local planes
        (the same points in the same order, so labels of one are labels of the other)."""
        d = self.cfg.denoise
        if not d.enabled or cloud.normals_world is None:
            return cloud
        planes = project_to_planes if self.cfg.compiled else project_to_planes_numpy
        pts, nrm = planes(cloud.points_world, cloud.normals_world, d.neighbours, d.radius_m, d.min_neighbours)
        return replace(cloud, points_world=pts, normals_world=nrm)

    def _build_model(self, cloud: FusedCloud, T0: F64) -> Model:
        if len(cloud) < self.cfg.min_points:
            raise ValueError(f"the first cloud has {len(cloud)} points; a model needs {self.cfg.min_points}")
        c = self.cfg
        return build_model(
            cloud,
            T0,
            self.shapes,
            c.model.fraction,
            self._min_points,
            self._max_points,
            c.segment_max_dist_m,
            c.model.seed,
            c.model.shell_m,
        )

    # -- per frame ------------------------------------------------------------------------------
    def _now(self) -> float:
        return self._clock() if self._clock is not None else 0.0

    @property
    def poses(self) -> F64:
        """(L, 4, 4) the newest fitted T_world_link."""
        return self._poses[-1].copy()

    def predict(self, shift: F64 | None = None) -> F64:
        """The starting poses for this frame, from the previous frame(s).

        `prediction`: "hold" keeps the last poses; "centroid" (default) moves the whole skeleton by
        `shift`, how far the cloud moved since the last frame (`centroid_shift`), which follows jumps
        and steps without amplifying per-link noise; "velocity" extrapolates every link at constant
        velocity.
        """
        prev2, prev = self._poses
        mode = self.cfg.prediction
        if mode == "velocity":
            out: F64 = (prev @ np.linalg.inv(prev2)) @ prev
            return out
        T = prev.copy()
        if mode == "centroid" and shift is not None:
            T[:, :3, 3] += shift
        return T

    def centroid_shift(self, cloud: FusedCloud) -> F64 | None:
        """How far the cloud's centre moved since the last tracked cloud (None for the first one),
        measured cluster by cluster over the clusters both clouds have, weighted by the smaller
        point count: a cluster missing from one of them (a late camera) would otherwise shift the
        centroid of what is left by tens of centimetres, and the whole skeleton with it."""
        sums, counts = cloud.cluster_sums()
        prev, self._cluster_sums = self._cluster_sums, (sums, counts)
        if prev is None:
            return None
        psums, pcounts = prev
        both = (counts > 0) & (pcounts > 0)
        if not both.any():
            return None
        w = np.minimum(counts[both], pcounts[both]).astype(np.float64)
        moved = sums[both] / counts[both, None] - psums[both] / pcounts[both, None]
        out: F64 = w @ moved / w.sum()
        return out

    def points_of(self, T: F64) -> F64:
        """(P, 3) world positions of the named joints for link poses T."""
        out = np.zeros((len(self._point_src), 3))
        for k, (i, a) in enumerate(self._point_src):
            out[k] = T[i, :3, 2] * a + T[i, :3, 3]
        return out

    def _fit_links(
        self,
        T: F64,
        links: list[int],
        q: F64,
        qn: F64 | None,
        colors: U8,
        available: npt.NDArray[np.bool_],
        iterations: I64,
        errors: F64,
        restarts: tuple[str, ...] = (),
    ) -> None:
        """Hierarchical ICP over `links`, one tree depth at a time, updating T (and `available`).
        Each non-root link is also fitted from each of `restarts` (see `_start`), side by side.

        The links of one depth are independent given their parents, so they are fitted side by side:
        one correspondence query per iteration for all of them, batched Kabsch (`multi_icp`). Each
        level matches only the points of Q not yet claimed: once fitted, a link claims the points on
        its surface, so a child fitted after its parent is not pulled onto the parent (a forearm
        folded against the upper arm, a hand resting on the chest).
        """
        wanted = set(links) - self._carried
        for level in self.levels:
            lv = np.array([i for i in level if i in wanted and self._rows[i].size], dtype=np.int64)
            if lv.size == 0:
                continue
            if np.count_nonzero(available) < self.cfg.icp.min_pairs:
                continue
            tree = self._tree(q, qn, colors)
            self._fit_level(T, lv, tree, available, iterations, errors, restarts)
            if self.cfg.matching.claim:
                self._claim(q, available, T, lv)

    def _fit_level(
        self,
        T: F64,
        lv: I64,
        tree: NCKDTree | PlainKDTree | Targets,
        available: npt.NDArray[np.bool_],
        iterations: I64,
        errors: F64,
        restarts: tuple[str, ...],
    ) -> None:
        """Fit the links `lv` of one tree depth side by side, from every start, and apply each link's
        best fit to T (and its subtree); adds to `iterations`, sets `errors`."""
        c = self.cfg
        # One ICP problem per link from its predicted pose, plus, for the links that may have
        # swung past a local minimum (a forearm flung open), one from the straightened pose.
        gl, pre = self._hypotheses(T, lv, restarts)
        Ts = pre @ T[gl]
        sizes = [self._rows[i].size for i in gl]
        rows = np.concatenate([self._rows[i] for i in gl])
        grp = np.repeat(np.arange(gl.size), sizes)
        is_root = self.parents[gl] < 0
        articulated = ~is_root & c.articulation & (self._slack[gl] == 0.0)
        dT: F64 | None = None  # the roots' far first match, when there is one
        if is_root.any() and c.matching.coarse_corr_dist_m > c.icp.max_corr_dist_m:
            dT = self._far_match(tree, rows, grp, Ts, available, articulated, is_root)
            Ts = dT @ Ts
        # Each extra start races its link's first one: clearly behind after a few updates, it
        # stops (it would lose `_better` anyway) instead of holding up the whole level.
        rival = np.full(gl.size, -1, np.int64)
        first = {int(i): n for n, i in enumerate(lv)}
        for k in range(lv.size, gl.size):
            rival[k] = first[int(gl[k])]
        rivals = Rivals(True, rival, self._max_updates[gl], c.hypotheses.patience, c.hypotheses.gain)
        res = self._level_icp(tree, rows, grp, Ts, available, articulated, c.icp, rivals)
        fit = (res.pairs >= c.icp.min_pairs) & np.isfinite(res.T).all(axis=(1, 2))
        # Each problem's world update: its fit (after the far match) from its start.
        world = np.where(fit[:, None, None], res.T, np.eye(4))
        if dT is not None:
            world = world @ dT
        world = world @ pre
        ks = self._choose(res, gl, lv, fit)
        np.add.at(iterations, gl, res.iterations)
        errors[lv] = res.error_m[ks]
        self._apply(T, lv, world[ks])
        self._hold_joints(T, lv)

    def _hold_joints(self, T: F64, lv: I64) -> None:
        """Pull each free-fitted (slack) link of `lv`, with its subtree, back to within its slack of
        the joint its parent pins."""
        for i in lv:
            s = self._slack[i]
            if s == 0.0:
                continue
            p = self.parents[i]
            pinned = T[p, :3, :3] @ self.joint_in_parent[i] + T[p, :3, 3]
            d = T[i, :3, 3] - pinned
            n = float(np.linalg.norm(d))
            if n > s:
                T[self.subtree[i], :3, 3] -= d * (1.0 - s / n)

    def _far_match(
        self,
        tree: NCKDTree | PlainKDTree | Targets,
        rows: I64,
        grp: I64,
        Ts: F64,
        available: npt.NDArray[np.bool_],
        articulated: npt.NDArray[np.bool_],
        is_root: npt.NDArray[np.bool_],
    ) -> F64:
        """(G, 4, 4) the roots' first match at `matching.coarse_corr_dist_m` (whole-body jumps; the
        identity for other problems and for a root with too few pairs); the level refines from it."""
        c = self.cfg
        coarse = replace(c.icp, max_corr_dist_m=c.matching.coarse_corr_dist_m, max_iterations=5)
        r0 = self._level_icp(tree, rows, grp, Ts, available, articulated, coarse)
        ok0 = is_root & (r0.pairs >= c.icp.min_pairs)
        dT = np.tile(np.eye(4), (len(Ts), 1, 1))
        dT[ok0] = r0.T[ok0]
        return dT

    def _choose(self, res: MultiICPResult, gl: I64, lv: I64, fit: npt.NDArray[np.bool_]) -> I64:
        """(len(lv),) the ICP problem whose fit each link of `lv` keeps: its first start's, unless an
        extra start (problems len(lv).., link gl[k]) fitted and was `_better`, in order."""
        chosen = {int(i): n for n, i in enumerate(lv)}
        for k in range(lv.size, gl.size):
            i = int(gl[k])
            b = chosen[i]
            if fit[k] and (not fit[b] or self._better(res, k, b)):
                chosen[i] = k
        return np.array([chosen[int(i)] for i in lv], dtype=np.int64)

    def _claim(self, q: F64, available: npt.NDArray[np.bool_], T: F64, lv: I64) -> None:
        """The fitted links `lv` claim the available points of Q on their surface, in place."""
        c = self.cfg
        if c.compiled:
            available[:] = claim(
                q, available, T, self.shapes, lv, self.parents, self._has_children, c.matching.claim_m
            )
            return
        avail = np.flatnonzero(available)
        claimed = np.zeros(len(avail), bool)
        for i in lv:
            claimed |= self._on_surface(q[avail], T, int(i))
        available[avail[claimed]] = False

    def _apply(self, T: F64, lv: I64, steps: F64) -> None:
        """Apply the world updates `steps` (n, 4, 4) of a level's links to T, in place: each link's
        twist limited, its subtree moved, its bend limit and its canonical spin kept (compiled:
        `levelpose.apply_level`; the numpy reference below, the same poses)."""
        c = self.cfg
        if c.compiled:
            apply_level(
                T, lv, steps, self.twist_gain, self._bend_limit, self._bend_ref, c.joints.canonical_twist,
                self.parents, self.rel_rest, self._sub_ptr, self._sub_idx,
            )  # fmt: skip
            return
        for i, step in zip(lv, steps, strict=True):
            if self.twist_gain[i] < 1.0:
                R = limit_twist(step[:3, :3], T[i, :3, 2], self.twist_gain[i])
                piv = T[i, :3, 3]
                moved_piv = step[:3, :3] @ piv + step[:3, 3]
                step = np.eye(4)
                step[:3, :3] = R
                step[:3, 3] = moved_piv - R @ piv
            # Apply the link's update to its whole subtree before the children are fitted.
            T[self.subtree[i]] = step @ T[self.subtree[i]]
            if self._bend_limit[i] < np.pi:
                self._limit_bend(T, int(i))
            if self.twist_gain[i] == 0.0 and c.joints.canonical_twist:
                self._untwist(T, int(i))

    def _level_icp(
        self,
        tree: NCKDTree | PlainKDTree | Targets,
        rows: I64,
        grp: I64,
        T_start: F64,
        available: npt.NDArray[np.bool_],
        articulated: npt.NDArray[np.bool_],
        icp: ICPConfig,
        rivals: Rivals | None = None,
    ) -> MultiICPResult:
        """One tree depth's batched ICP of the model points `rows`, problem `grp` of each starting at
        T_start[grp] (K, 4, 4), against this frame's Q: the compiled kernel (`levelicp`), or
        `multi_icp` with a `NeighbourCache` (the reference; same fits). Each point's normal and
        colour are bound at the start pose, so it searches the same cells in every iteration, which
        keeps ICP monotone (Theorem 3.1); each problem turns about its joint (T_start's origin)."""
        c, m = self.cfg.matching, self.model
        pivots = T_start[:, :3, 3]
        if isinstance(tree, Targets):
            assert self._colour_cells is not None
            src, cells = place(
                m.points_link, m.normals_link, self._colour_cells, rows, grp, T_start,
                c.clusters if tree.use_cells else None,
            )  # fmt: skip
            res, _ = fit_level(
                src, grp, cells, tree, available, icp, pivots, articulated, rivals,
                c.candidates, c.cache_margin_m, c.cache_refresh_m, c.coarse_stride, c.coarse_convergence_m,
            )  # fmt: skip
            return res
        R0, t0 = T_start[:, :3, :3], T_start[:, :3, 3]
        src = np.einsum("nij,nj->ni", R0[grp], m.points_link[rows]) + t0[grp]
        cc = None
        if isinstance(tree, NCKDTree):
            nrm = np.einsum("nij,nj->ni", R0[grp], m.normals_link[rows])
            cc = cell_coordinates(nrm, m.colors[rows], c.clusters)
        cache = NeighbourCache(tree, c.candidates, icp.max_corr_dist_m, c.cache_margin_m, c.cache_refresh_m)
        cache.bind(src, cc, available)
        give_up = None
        if rivals is not None:
            give_up = partial(
                _give_up, rival=rivals.rival, cap=rivals.cap, patience=rivals.patience, gain=rivals.gain
            )
        return multi_icp(src, grp, tree.points, cache.query, icp, pivots, articulated, self._qn, give_up)

    def _hypotheses(self, T: F64, lv: I64, restarts: tuple[str, ...] = ()) -> tuple[I64, F64]:
        """The ICP problems of one level: (link of each problem, (G, 4, 4) world transform taking the
        link from T to that problem's start). First one per link at T; then, for each link named in
        `hypotheses.links` bent more than `hypotheses.min_deg` off its parent's axis, one straightened;
        then one per non-root link and start in `restarts`; a root that turned since the last frame
        also starts turned on by as much (`_root_turn`)."""
        links = [int(i) for i in lv]
        pre = [np.eye(4) for _ in links]
        for i in lv:
            p = self.parents[i]
            if p < 0:
                if self._turn is not None:
                    links.append(int(i))
                    pre.append(_about(self._turn, T[i, :3, 3]))
                continue
            modes = list(restarts)
            a, b = T[i, :3, 2], T[p, :3, 2]
            if i in self._hyp and float(a @ b) < np.cos(np.radians(self.cfg.hypotheses.min_deg)):
                modes.append("extended")
            if int(i) in self._swing:
                modes.append("swing")
            for mode in dict.fromkeys(modes):
                links.append(int(i))
                pre.append(self._start(T, int(i), mode))
        return np.array(links, dtype=np.int64), np.stack(pre)

    def _start(self, T: F64, i: int, mode: str) -> F64:
        """(4, 4) world transform restarting non-root link i about its joint, by the smallest
        rotation: "rest" turns its axis back to where it was at the start relative to its parent,
        "extended" onto its parent's axis (a straight elbow or knee), "previous" back to its axis
        relative to its parent in the last frame's fit, "swing" on along its last swing."""
        p = self.parents[i]
        if mode == "rest":
            # The axis it had at the start relative to its parent; its spin stays (no ICP fixes a
            # limb's spin, and a carried hand swings with it).
            R = align(T[i, :3, 2], T[p, :3, :3] @ self.rel_rest[i][:, 2])
        elif mode == "extended":
            R = align(T[i, :3, 2], T[p, :3, 2])
        elif mode == "previous":
            # Its axis relative to its parent in the last frame's fit (a start that lost this frame).
            prev = self._poses[-1]
            R = align(T[i, :3, 2], T[p, :3, :3] @ (prev[p, :3, :3].T @ prev[i, :3, 2]))
        elif mode == "swing":
            # Its axis relative to its parent keeps turning as it did between the last two frames.
            R = align(T[i, :3, 2], T[p, :3, :3] @ self._swing[i])
        else:
            raise ValueError(f"unknown restart {mode!r}")
        return _about(R, T[i, :3, 3])

    def _swing_axis(self, i: int) -> F64 | None:
        """Link i's axis in its parent's frame one frame ahead, if it kept swinging as between the
        last two fits; None when it swung less than hypotheses.swing_min_deg."""
        p = self.parents[i]
        prev2, prev = self._poses
        a1 = prev2[p, :3, :3].T @ prev2[i, :3, 2]
        a2 = prev[p, :3, :3].T @ prev[i, :3, 2]
        if float(a1 @ a2) > np.cos(np.radians(self.cfg.hypotheses.swing_min_deg)):
            return None
        out: F64 = align(a1, a2) @ a2
        return out

    def _better(self, res: MultiICPResult, k: int, b: int) -> bool:
        """Does ICP problem k explain its link's points better than problem b (both fit the same
        model points)? By a truncated least-squares cost (`hypotheses.tau_m` > 0): each paired point
        costs its squared distance, each unpaired one tau squared, so more pairs win only if they
        are not much worse fits. With tau 0, the older rule: clearly more pairs (x hypotheses.gain)
        at an RMS error at most hypotheses.max_error_ratio times the rival's, or as many at a lower
        error."""
        pk, pb = float(res.pairs[k]), float(res.pairs[b])
        ek, eb = float(res.error_m[k]), float(res.error_m[b])
        tau = self.cfg.hypotheses.tau_m
        if tau > 0:
            return (pb - pk) * tau**2 + pk * ek**2 < pb * eb**2
        more = pk > self.cfg.hypotheses.gain * pb and ek <= self.cfg.hypotheses.max_error_ratio * eb
        return more or (pk >= pb and ek < eb)

    def _untwist(self, T: F64, i: int) -> None:
        """Give link i the spin about its axis that the smallest turn from its start pose relative
        to its parent gives (its subtree turns with it). The points of a limb do not show its spin,
        so it is never fitted (twist gain 0); without this, swing-only updates that go round a loop
        leave a net spin behind, and a carried hand swings away a little more every time."""
        p = self.parents[i]
        Rp = T[p, :3, :3]
        rel_axis = Rp.T @ T[i, :3, 2]
        R_new = Rp @ align(self.rel_rest[i][:, 2], rel_axis) @ self.rel_rest[i]
        self._turn_subtree(T, i, R_new @ T[i, :3, :3].T)

    def _turn_subtree(self, T: F64, i: int, R: F64) -> None:
        """Rotate link i and everything below it by R about link i's joint, in place."""
        sub = self.subtree[i]
        c = T[i, :3, 3].copy()
        T[sub, :3, 3] = c + (T[sub, :3, 3] - c) @ R.T
        T[sub, :3, :3] = R @ T[sub, :3, :3]

    def _limit_bend(self, T: F64, i: int) -> None:
        """Keep link i's axis within its bend limit of its parent's axis (an elbow or a knee cannot
        fold flat), or of its start direction relative to its parent (joints.bend_from_start: a
        hand): past it, turn the subtree about the joint back onto the limit."""
        a, b = T[i, :3, 2], T[self.parents[i], :3, :3] @ self._bend_ref[i]
        bend = float(np.arccos(np.clip(a @ b, -1.0, 1.0)))
        if bend <= self._bend_limit[i]:
            return
        frac = (bend - self._bend_limit[i]) / bend
        target = _slerp_dir(a, b, frac)
        R = align(a, target)
        self._turn_subtree(T, i, R)

    def _on_surface(self, pts: F64, T: F64, i: int) -> npt.NDArray[np.bool_]:
        """Which points link i explains: on its cylinder shell, away from the joint ends it shares."""
        pl = (pts - T[i, :3, 3]) @ T[i, :3, :3]
        L, r = self.shapes.lengths_m[i], self.shapes.radii_m[i]
        lo = 0.15 * L if self.parents[i] >= 0 else -np.inf
        hi = 0.85 * L if self.children_of[i] else L
        out: npt.NDArray[np.bool_] = (
            (np.abs(np.hypot(pl[:, 0], pl[:, 1]) - r) < self.cfg.matching.claim_m)
            & (pl[:, 2] > lo)
            & (pl[:, 2] < hi)
        )
        return out

    def _tree(self, q: F64, qn: F64 | None, colors: U8) -> NCKDTree | PlainKDTree | Targets:
        """This frame's search structure over Q, built once: (n, c)-clustered, or plain for the
        ablation; for the compiled kernels a voxel grid with the cells, else k-d trees."""
        if self._frame_tree is None:
            clustered = self.cfg.matching.clustered_kdtree and qn is not None
            if self.cfg.compiled:
                cells = (
                    cell_ids(qn, colors, self.cfg.matching.clusters) if clustered and qn is not None else None
                )
                table = compatibility_table(self.cfg.matching.clusters) if clustered else None
                self._frame_tree = make_targets(q, qn, cells, table)
            elif clustered and qn is not None:
                self._frame_tree = NCKDTree(q, qn, colors, self.cfg.matching.clusters)
            else:
                self._frame_tree = PlainKDTree(q)
        return self._frame_tree

    def _segment(self, q: F64, T: F64, qn: F64 | None) -> I64:
        """Q segmented onto the links at poses T (global segmentation, Sec. 3.4)."""
        fn = segment_compiled if self.cfg.compiled else segment
        labels, _ = fn(q, T, self.shapes, qn, self.cfg.segment_max_dist_m)
        return labels

    def _global_errors(self, T: F64, q: F64, labels: I64) -> F64:
        """(L,) relative second-moment difference |mu(P_l) - mu(Q_l)| / |mu(P_l)| (Eq. 4)."""
        L = len(self.skeleton)
        m = self.model
        if self.cfg.compiled:
            moments, counts = link_moments(q, labels, T)
            err: F64 = np.linalg.norm((moments - m.moments).reshape(L, 9), axis=1) / np.maximum(
                np.linalg.norm(m.moments.reshape(L, 9), axis=1), 1e-12
            )
            err[counts < self.cfg.global_fit.min_cover * m.share * len(q)] = np.inf
            err[m.counts == 0] = 0.0
            return err
        err = np.zeros(L)
        for i in range(L):
            if m.counts[i] == 0:
                continue
            qi = q[labels == i]
            if len(qi) < self.cfg.global_fit.min_cover * m.share[i] * len(q):
                err[i] = np.inf  # the link lost its points: someone else explains them, or nobody
                continue
            Ti = _invert(T[i])
            mq = second_moments(qi @ Ti[:3, :3].T + Ti[:3, 3])
            mp = m.moments[i]
            err[i] = float(np.linalg.norm(mq - mp)) / max(float(np.linalg.norm(mp)), 1e-12)
        return err

    def track(self, cloud: FusedCloud, missing_clusters: tuple[str, ...] = ()) -> TrackResult:
        """Fit the skeleton to one fused cloud (with normals for the clustered tree).

        A cloud with fewer than `min_points` points holds the last pose and is flagged degraded. A
        cloud fused without some clusters (`missing_clusters`) is still fitted, and flagged degraded
        with the clusters named, so a consumer knows the fit saw less of the body.
        """
        t0 = self._now()
        timings: dict[str, float] = {}
        L = len(self.skeleton)
        T = self.predict(self.centroid_shift(cloud) if len(cloud) >= self.cfg.min_points else None)
        self._swing = self._swing_starts()
        self._turn = self._root_turn()
        iterations = np.zeros(L, np.int64)
        errors = np.full(L, np.nan)
        if len(cloud) < self.cfg.min_points:
            reason = f"{len(cloud)} input points (< {self.cfg.min_points})"
            return self._hold(reason, iterations, errors, np.full(L, np.nan), len(cloud), timings)
        cloud = self._denoised(cloud)
        q = cloud.points_world.astype(np.float64)
        qn = None if cloud.normals_world is None else cloud.normals_world.astype(np.float64)
        self._frame_tree = None  # Q's tree, built on first use
        self._qn = qn
        t1 = self._now()
        timings["prepare_ms"] = 1e3 * (t1 - t0)
        self._fit_links(T, list(range(L)), q, qn, cloud.colors, np.ones(len(q), bool), iterations, errors)
        t2 = self._now()
        timings["icp_ms"] = 1e3 * (t2 - t1)
        labels = self._segment(q, T, qn)
        gerr = self._global_errors(T, q, labels)
        self._refit_wait -= 1
        refitted: list[str] = []
        if self.cfg.global_fit.enabled:
            T, labels, gerr, errors = self._global_fit(
                T, q, qn, cloud.colors, labels, gerr, errors, iterations, refitted
            )
            self._aim_wait -= 1
            if self._aim:
                T, labels, gerr, errors = self._recover_strays(
                    T, q, qn, cloud.colors, labels, gerr, errors, iterations, refitted
                )
        t3 = self._now()
        timings["global_ms"] = 1e3 * (t3 - t2)
        timings["total_ms"] = 1e3 * (t3 - t0)
        if not np.all(np.isfinite(T)):
            # A numerical failure must not poison the stream: hold the last pose, say so.
            return self._hold("fit diverged; pose held", iterations, errors, gerr, len(cloud), timings)
        # Re-project rotations onto SO(3): thousands of composed updates drift off orthonormality.
        U, _, Vt = np.linalg.svd(T[:, :3, :3])
        T[:, :3, :3] = U @ Vt
        self._poses = [self._poses[-1], T]
        self.frames += 1
        missing = f"clusters missing: {', '.join(missing_clusters)}" if missing_clusters else ""
        return TrackResult(
            T, self.points_of(T), bool(missing_clusters), missing, iterations, errors, gerr,
            tuple(dict.fromkeys(refitted)), len(cloud), timings, labels,
        )  # fmt: skip

    def _swing_starts(self) -> dict[int, F64]:
        """The forearms' swing starts (`_swing_axis`) by link: they depend only on the last two fits,
        so they are found once per frame."""
        swing: dict[int, F64] = {}
        if self.cfg.hypotheses.swing:
            for i in self._hyp:
                axis = self._swing_axis(i)
                if axis is not None:
                    swing[i] = axis
        return swing

    def _root_turn(self) -> F64 | None:
        """(3, 3) the world rotation the root made between the last two fits, as a start for this
        frame (`hypotheses.root_turn`); None when it turned less than hypotheses.swing_min_deg.

        The centroid prediction moves the skeleton but does not turn it, and a body that spins
        (a pirouette, a spin kick: 10-20 degrees a frame at 15 fps) turns its torso more between
        two frames than its nearly round cross-section pulls ICP back: under depth noise twice the
        `ti` model's, the pelvis followed a third of a 12-degree turn and the body was lost within
        six frames. Kept only where its fit is `_better` than the plain start's, it cannot overshoot
        a turn that stops."""
        h = self.cfg.hypotheses
        roots = np.flatnonzero(self.parents < 0)
        if not h.root_turn or roots.size != 1:
            return None
        r = int(roots[0])
        prev2, prev = self._poses
        R: F64 = prev[r, :3, :3] @ prev2[r, :3, :3].T
        if (np.trace(R) - 1.0) / 2.0 > np.cos(np.radians(h.swing_min_deg)):
            return None
        return R

    def _hold(
        self, reason: str, iterations: I64, errors: F64, gerr: F64, n: int, timings: dict[str, float]
    ) -> TrackResult:
        """Hold the last pose, flagged degraded for `reason`: no velocity is carried across the gap."""
        T = self._poses[-1].copy()
        self._poses = [T, T]
        self.frames += 1
        return TrackResult(T, self.points_of(T), True, reason, iterations, errors, gerr, (), n, timings)

    def _global_fit(
        self,
        T: F64,
        q: F64,
        qn: F64 | None,
        colors: U8,
        labels: I64,
        gerr: F64,
        errors: F64,
        iterations: I64,
        refitted: list[str],
    ) -> tuple[F64, I64, F64, F64]:
        """Global fitting (Sec. 3.4): refit the links that fail the moment test and keep the refit if
        it lowers the global error. Returns (T, labels, gerr, errors) after it; adds the refits'
        updates to `iterations` and the refitted links' names to `refitted`."""
        c = self.cfg.global_fit
        L = len(self.skeleton)
        for _ in range(c.rounds):
            # A link whose refits keep failing is retried after 1, 2, 4, ... frames, not every
            # frame: a hopeless refit costs as much as a useful one.
            failing = np.flatnonzero(gerr > c.threshold)
            bad = [int(i) for i in failing if i not in self._fixed and self._refit_wait[i] <= 0]
            if not bad:
                break
            # Q-: the points that the passing links do not explain.
            qmask = ~np.isin(labels, [i for i in range(L) if i not in bad])
            if qmask.sum() < self.cfg.icp.min_pairs:
                break
            # S- refitted from where ICP left it and, side by side, from the restarts (a limb that
            # flipped onto a wrong local minimum): the best fit of each link wins (`_better`).
            T_try = T.copy()
            it2 = np.zeros(L, np.int64)
            err2 = errors.copy()
            self._fit_links(T_try, bad, q, qn, colors, qmask, it2, err2, c.restarts)
            labels2 = self._segment(q, T_try, qn)
            gerr2 = self._global_errors(T_try, q, labels2)
            if float(np.sum(np.minimum(gerr2, 10.0))) >= float(np.sum(np.minimum(gerr, 10.0))):
                self._refit_wait[bad] = self._refit_backoff[bad]
                self._refit_backoff[bad] = np.minimum(2 * self._refit_backoff[bad], c.max_refit_backoff)
                break  # no improvement: keep the first fit
            self._refit_backoff[bad] = 1
            T, labels, gerr, errors = T_try, labels2, gerr2, err2
            iterations += it2
            refitted.extend(self.skeleton.links[i].name for i in bad)
        return T, labels, gerr, errors

    def _strays(self, q: F64, T: F64, labels: I64) -> dict[int, F64]:
        """{aim link: its stray points}, for the aim links not waiting out a failed try that have at
        least `global_fit.aim_share` of their expected point count (their share of the model times
        this frame's points) explained by no link, within `_reach` of their joint and nearer it than
        any other aim link's."""
        free = q[labels < 0]
        if len(free) == 0:
            return {}
        joints = T[self._aim, :3, 3]
        d = np.linalg.norm(free[:, None, :] - joints[None], axis=2)
        nearest = np.argmin(d, axis=1)
        out: dict[int, F64] = {}
        least = self.cfg.global_fit.aim_share * len(q)
        for k, i in enumerate(self._aim):
            mine = (nearest == k) & (d[:, k] < self._reach[i])
            # At least one point: a link with no model points (share 0) has no strays to aim at.
            if self._aim_wait[i] <= 0 and np.count_nonzero(mine) >= max(1.0, least * self.model.share[i]):
                out[i] = free[mine]
        return out

    def _recover_strays(
        self,
        T: F64,
        q: F64,
        qn: F64 | None,
        colors: U8,
        labels: I64,
        gerr: F64,
        errors: F64,
        iterations: I64,
        refitted: list[str],
    ) -> tuple[F64, I64, F64, F64]:
        """A limb fitted to the wrong points can pass the moment test while its own points lie
        unexplained beside it (Boxing's upper arm, turned 65 degrees in one frame, stays 60-120
        degrees off on other points). Each aim link with strays (`_strays`) is turned about its
        joint to point at their centroid and refitted from there, then its subtree from where that
        leaves it and from the restarts, against the points the other links do not explain. The
        refit is kept if it explains at least half of the strays and does not raise the global
        error of the links global fitting may refit; else that link waits 1, 2, 4, ... frames
        before it is tried again. Returns (T, labels, gerr, errors)."""
        strays = self._strays(q, T, labels)
        if not strays:
            return T, labels, gerr, errors
        L = len(self.skeleton)
        c = self.cfg.global_fit
        T_try = T.copy()
        for i, pts in strays.items():
            aim = pts.mean(axis=0) - T_try[i, :3, 3]
            self._turn_subtree(T_try, i, align(T_try[i, :3, 2], aim / max(float(np.linalg.norm(aim)), 1e-9)))
        moved = sorted({int(j) for i in strays for j in self.subtree[i]})
        qmask = np.isin(labels, [-1, *moved])
        it2 = np.zeros(L, np.int64)
        err2 = errors.copy()
        self._fit_links(T_try, list(strays), q, qn, colors, qmask.copy(), it2, err2)
        below = [j for j in moved if j not in strays]
        self._fit_links(T_try, below, q, qn, colors, qmask, it2, err2, c.restarts)
        labels2 = self._segment(q, T_try, qn)
        gerr2 = self._global_errors(T_try, q, labels2)
        explained = np.count_nonzero(labels < 0) - np.count_nonzero(labels2 < 0)
        # The global error is compared without the links global fitting never refits (the hands:
        # a fist's few points fail the moment test wherever it is).
        judged = np.array([i not in self._fixed for i in range(L)])
        keep = explained >= 0.5 * sum(len(p) for p in strays.values()) and float(
            np.sum(np.minimum(gerr2[judged], 10.0))
        ) <= float(np.sum(np.minimum(gerr[judged], 10.0)))
        aimed = list(strays)
        if not keep:
            self._aim_wait[aimed] = self._aim_backoff[aimed]
            self._aim_backoff[aimed] = np.minimum(2 * self._aim_backoff[aimed], c.max_refit_backoff)
            return T, labels, gerr, errors
        self._aim_backoff[aimed] = 1
        iterations += it2
        refitted.extend(self.skeleton.links[i].name for i in moved)
        return T_try, labels2, gerr2, err2
