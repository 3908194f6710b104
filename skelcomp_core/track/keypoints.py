"""Skeleton initialization from 2-D body keypoints, triangulated across the calibrated clusters.

A 2-D pose model (BlazePose's 33 landmarks: `services/pose2d.py` runs it) marks each cluster's colour
image. `triangulate` lifts every landmark to 3-D from the views that see it: each pair of views
proposes a point by DLT, the proposal that most views reproject within `max_reproj_px` of wins
(RANSAC over pairs, so a view that mislabels a landmark is outvoted), and the point is re-solved
from those views; a view whose left and right labels are all swapped is turned back, and with the
depth images no point is put where a view sees background. `skeleton_from_landmarks` then builds
the 15 links:

- the rig's joints sit a measured offset from BlazePose's landmarks (`_BODY_OFFSETS`, `_ALONG`,
  `HEAD_TOP`: fractions of the height, which the legs give); the torso's three joints, which no
  landmark marks, are placed from the mid-hip point in the body's frame;
- lengths and radii are halfway between what the joints and the cloud measure and the template's
  at that height.

Pure numpy and scipy: the model's output comes in as arrays. Measured in docs/init.md.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from skelcomp_core.camera import Camera, FusedCloud
from skelcomp_core.skeleton import Link, Skeleton
from skelcomp_core.track.init import (
    LINK_NAMES,
    TEMPLATE_ROWS,
    V3,
    InitConfig,
    InitResult,
    explained,
    initialize,
    measured_radii,
    prepare,
    skeleton_at,
)

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

# BlazePose's landmark indices (MediaPipe Pose); "left" is the person's left.
LANDMARKS = {
    "nose": 0, "l_ear": 7, "r_ear": 8, "l_shoulder": 11, "r_shoulder": 12, "l_elbow": 13, "r_elbow": 14,
    "l_wrist": 15, "r_wrist": 16, "l_pinky": 17, "r_pinky": 18, "l_index": 19, "r_index": 20,
    "l_hip": 23, "r_hip": 24, "l_knee": 25, "r_knee": 26, "l_ankle": 27, "r_ankle": 28,
    "l_heel": 29, "r_heel": 30, "l_foot_index": 31, "r_foot_index": 32,
}  # fmt: skip
N_LANDMARKS = 33
# Each landmark's mirror image: BlazePose numbers left and right landmarks in pairs from 1 on
# (eyes 1-3 / 4-6, then ears, mouth corners, shoulders, ... feet 31 / 32); the nose (0) is its own.
SWAPPED = np.array([0, 4, 5, 6, 1, 2, 3, 8, 7, 10, 9] + [k + 1 - 2 * (k % 2 == 0) for k in range(11, 33)])
REQUIRED = ("l_shoulder", "r_shoulder", "l_hip", "r_hip")
_ROWS = {row[0]: row for row in TEMPLATE_ROWS}  # the template's links by name


class KeypointError(ValueError):
    """The landmarks do not make a skeleton (the message names what was not seen)."""


@dataclass(frozen=True)
class Landmarks:
    """Triangulated landmarks: (33, 3) world positions and how many views agreed on each (0: none)."""

    points_m: F64
    views: I64

    def seen(self, name: str, min_views: int = 2) -> bool:
        return bool(self.views[LANDMARKS[name]] >= min_views)

    def __getitem__(self, name: str) -> F64:
        p: F64 = self.points_m[LANDMARKS[name]]
        return p


def projection_matrices(cameras: list[Camera]) -> F64:
    """(V, 3, 4) P = K [R | t] of each camera, world to pixels."""
    return np.stack([c.intrinsics.K @ c.T_camera_world[:3] for c in cameras])


def _dlt(P: F64, uv: F64) -> F64:
    """The least-squares point (3,) whose projections by P (n, 3, 4) are uv (n, 2)."""
    A = np.concatenate([uv[:, :1] * P[:, 2] - P[:, 0], uv[:, 1:] * P[:, 2] - P[:, 1]])
    X: F64 = np.linalg.svd(A)[2][-1]
    out: F64 = X[:3] / X[3]
    return out


def reprojection_px(P: F64, X: F64, uv: F64) -> F64:
    """Pixel distance, per view, between the projection of X (3,) by P (n, 3, 4) and uv (n, 2);
    infinite where X is behind the camera."""
    x = P @ np.append(X, 1.0)
    err = np.hypot(*(x[:, :2] / x[:, 2:] - uv).T)
    return np.where(x[:, 2] > 0, err, np.inf)


@dataclass(frozen=True)
class Silhouettes:
    """Where each view sees the person: its depth image's valid pixels, coarsened to blocks of
    `block` pixels (a block is inside if any of its pixels or its neighbours' is), so holes and
    ragged edges do not count against a point. masks (V, H // block + 1, W // block + 1)."""

    masks: npt.NDArray[np.bool_]
    block: int

    @staticmethod
    def of(depths_mm: list[npt.NDArray[np.uint16] | None], block: int = 8) -> Silhouettes:
        shapes = {d.shape for d in depths_mm if d is not None}
        if len(shapes) != 1:
            raise ValueError("silhouettes need the views' depth images, all of one size")
        h, w = shapes.pop()
        hb, wb = -(-h // block), -(-w // block)
        out = np.ones((len(depths_mm), hb + 2, wb + 2), bool)  # a missing view rules nothing out
        for v, d in enumerate(depths_mm):
            if d is None:
                continue
            pad = np.zeros((hb * block, wb * block), bool)
            pad[:h, :w] = d != 0
            m = np.zeros((hb + 2, wb + 2), bool)
            m[1:-1, 1:-1] = pad.reshape(hb, block, wb, block).any(axis=(1, 3))
            out[v] = m
            out[v, 1:-1, 1:-1] = m[:-2, 1:-1] | m[2:, 1:-1] | m[1:-1, :-2] | m[1:-1, 2:] | m[1:-1, 1:-1]
        return Silhouettes(out, block)

    def outside(self, u: F64, v: F64) -> npt.NDArray[np.bool_]:
        """For pixel coordinates (..., V): True where a view sees the pixel and it is background."""
        hb, wb = self.masks.shape[1] - 2, self.masks.shape[2] - 2
        with np.errstate(invalid="ignore"):
            bu, bv = np.floor(u / self.block), np.floor(v / self.block)
        inside_image = np.isfinite(bu) & np.isfinite(bv) & (bu >= 0) & (bu < wb) & (bv >= 0) & (bv < hb)
        iu = np.where(inside_image, bu, -1).astype(np.int64) + 1
        iv = np.where(inside_image, bv, -1).astype(np.int64) + 1
        views = np.broadcast_to(np.arange(self.masks.shape[0]), u.shape)
        out: npt.NDArray[np.bool_] = inside_image & ~self.masks[views, iv, iu]
        return out


def _triangulate_one(
    P: F64, uv: F64, seen: npt.NDArray[np.intp], max_px: float, sil: Silhouettes | None = None
) -> tuple[F64, int, float]:
    """One landmark from the views `seen` (RANSAC over all their pairs, then DLT on the inliers):
    the point, its inlier count (0: fewer than two views agree) and its robust cost (the pixel
    errors, each capped at max_px). P (V, 3, 4), uv (V, 2). With silhouettes, a pair's point that
    some view sees against the background is no candidate: a joint lies inside the body, so every
    view sees it on the person (or on what hides it)."""
    if len(seen) < 2:
        return np.zeros(3), 0, np.inf
    ia, ib = np.triu_indices(len(seen), 1)
    a, b = seen[ia], seen[ib]
    rows = np.stack(
        [uv[a, :1] * P[a, 2] - P[a, 0], uv[a, 1:] * P[a, 2] - P[a, 1],
         uv[b, :1] * P[b, 2] - P[b, 0], uv[b, 1:] * P[b, 2] - P[b, 1]], axis=1,
    )  # fmt: skip
    H = np.linalg.svd(rows)[2][:, -1]  # (pairs, 4), homogeneous, of either sign
    with np.errstate(divide="ignore", invalid="ignore"):
        X = np.c_[H[:, :3] / H[:, 3:], np.ones(len(H))]  # a point at infinity: NaN, never an inlier
        x = np.einsum("vij,pj->pvi", P[seen], X)  # every pair's point in every seen view
        err = np.hypot(*np.moveaxis(x[..., :2] / x[..., 2:] - uv[seen], -1, 0))
    err = np.where(x[..., 2] > 0, err, np.inf)
    err = np.where(np.isnan(err), np.inf, err)
    inliers = err < max_px
    if sil is not None:
        xa = np.einsum("vij,pj->pvi", P, X)  # every pair's point in every view
        with np.errstate(divide="ignore", invalid="ignore"):
            off = sil.outside(xa[..., 0] / xa[..., 2], xa[..., 1] / xa[..., 2]) & (xa[..., 2] > 0)
        inliers &= ~off.any(axis=1, keepdims=True)
    cost = np.minimum(err, max_px).sum(axis=1)
    best = int(np.lexsort((cost, -inliers.sum(axis=1)))[0])
    inl = seen[inliers[best]]
    if len(inl) < 2:
        return np.zeros(3), 0, float(cost[best])
    return _dlt(P[inl], uv[inl]), len(inl), float(cost[best])


def _pair_points(P: F64, uv: F64, ia: npt.NDArray[np.intp], ib: npt.NDArray[np.intp]) -> F64:
    """(K, Q, 4): each landmark's point by DLT from each pair of views (ia[q], ib[q]), one batch of
    4x4 SVDs; homogeneous with w = 1, NaN where the solution is at infinity."""
    ru = uv[..., :1] * P[:, None, 2] - P[:, None, 0]  # (V, K, 4): each view's two DLT rows
    rv = uv[..., 1:] * P[:, None, 2] - P[:, None, 1]
    rows = np.stack([ru[ia], rv[ia], ru[ib], rv[ib]], axis=2).transpose(1, 0, 2, 3)  # (K, Q, 4, 4)
    H = np.linalg.svd(rows)[2][..., -1, :]  # (K, Q, 4), of either sign
    with np.errstate(divide="ignore", invalid="ignore"):
        X: F64 = np.concatenate([H[..., :3] / H[..., 3:], np.ones((*H.shape[:2], 1))], axis=-1)
    return X


def _triangulate_all(
    P: F64,
    uv: F64,
    visibility: F64,
    min_visibility: float,
    max_px: float,
    sil: Silhouettes | None,
    X: F64 | None = None,
) -> tuple[F64, I64, float]:
    """Every landmark: points (K, 3), inlier counts (K,) and a score (inliers less the capped errors
    in units of max_px: higher is a more consistent labelling). `_triangulate_one` for all K landmarks
    at once (its test's reference): every pair of views for every landmark in one batch of 4x4 SVDs
    (`_pair_points`, or X if given: the same for these uv), a pair not seen by both left out of the
    vote, and each landmark's inliers re-solved in one batch of DLTs, an outlier's rows zero. One
    landmark at a time, numpy's per-call cost was 0.1-0.2 s of a frame's triangulation (11 passes
    of 33 landmarks)."""
    V, K = visibility.shape
    seen = (visibility > min_visibility).T  # (K, V)
    ia, ib = np.triu_indices(V, 1)
    pair_seen = seen[:, ia] & seen[:, ib]  # (K, Q)
    if X is None:
        X = _pair_points(P, uv, ia, ib)
    ru = uv[..., :1] * P[:, None, 2] - P[:, None, 0]  # (V, K, 4): each view's two DLT rows
    rv = uv[..., 1:] * P[:, None, 2] - P[:, None, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = np.einsum("vij,kqj->kqvi", P, X)  # every pair's point in every view
        err = np.hypot(*np.moveaxis(x[..., :2] / x[..., 2:] - uv.transpose(1, 0, 2)[:, None], -1, 0))
        u, v = x[..., 0] / x[..., 2], x[..., 1] / x[..., 2]
    err = np.where((x[..., 2] > 0) & ~np.isnan(err), err, np.inf)
    inliers = (err < max_px) & seen[:, None]  # (K, Q, V)
    if sil is not None:  # a pair's point that some view sees against the background
        inliers &= ~(sil.outside(u, v) & (x[..., 2] > 0)).any(axis=-1, keepdims=True)
    cost = np.where(seen[:, None], np.minimum(err, max_px), 0.0).sum(axis=-1)  # (K, Q)
    votes = np.where(pair_seen, inliers.sum(axis=-1), -1)
    best = np.lexsort((cost, -votes), axis=-1)[:, 0]
    k = np.arange(K)
    inl = inliers[k, best] & pair_seen[k, best][:, None]  # (K, V)
    n_inl = inl.sum(axis=1)
    w = inl.T[..., None].astype(float)  # (V, K, 1)
    A = np.concatenate([ru * w, rv * w]).transpose(1, 0, 2)  # (K, 2V, 4)
    Xh = np.linalg.svd(A)[2][:, -1]
    solved = n_inl >= 2
    with np.errstate(divide="ignore", invalid="ignore"):
        pts = np.where(solved[:, None], Xh[:, :3] / Xh[:, 3:], 0.0)
    views = np.where(solved, n_inl, 0).astype(np.int64)
    n_seen = seen.sum(axis=1)
    best_cost = np.where(n_seen >= 2, cost[k, best], np.inf)
    capped = np.where(np.isfinite(best_cost), best_cost / max_px, 0.0) / np.maximum(n_seen, 1)
    score = 0.0
    for t in (views - capped).tolist():  # in order, as the reference sums it
        score += t
    return pts, views, score


def triangulate(
    P: F64,
    uv: F64,
    visibility: F64,
    min_visibility: float = 0.5,
    max_reproj_px: float = 12.0,
    silhouettes: Silhouettes | None = None,
) -> Landmarks:
    """Each landmark's 3-D position from the views that see it. P (V, 3, 4); uv (V, K, 2) pixels;
    visibility (V, K) in [0, 1], 0 where a view found no person. A landmark that fewer than two
    views agree on gets views = 0.

    A 2-D model may mistake a person's back for their front, and then it swaps every left and right
    landmark of that view. With ten views, RANSAC outvotes such a view; with four, it and a side
    view (where left and right project close together) can outvote the rest. So each view's labels
    are also tried swapped, one view at a time, and a swap is kept when it makes the landmarks more
    consistent (more views agree on them). With `silhouettes`, no landmark is put where some view
    sees background (`_triangulate_one`)."""
    uv, visibility = uv.copy(), visibility.copy()
    ia, ib = np.triu_indices(len(P), 1)
    X = _pair_points(P, uv, ia, ib)
    pts, views, score = _triangulate_all(P, uv, visibility, min_visibility, max_reproj_px, silhouettes, X)
    for v in range(len(P)):
        if not np.any(visibility[v] > min_visibility):
            continue
        uv_s, vis_s = uv.copy(), visibility.copy()
        uv_s[v], vis_s[v] = uv[v, SWAPPED], visibility[v, SWAPPED]
        # Only the pairs with view v see other labels: the rest keep their points (no SVD for them).
        touched = (ia == v) | (ib == v)
        X_s = X.copy()
        X_s[:, touched] = _pair_points(P, uv_s, ia[touched], ib[touched])
        p_s, views_s, score_s = _triangulate_all(
            P, uv_s, vis_s, min_visibility, max_reproj_px, silhouettes, X_s
        )
        if score_s > score + 0.5:
            uv, visibility, pts, views, score, X = uv_s, vis_s, p_s, views_s, score_s, X_s
    return Landmarks(pts, views)


def _unit(v: F64) -> F64:
    return np.asarray(v / np.linalg.norm(v))


# Where the rig's joints sit relative to BlazePose's landmarks, as fractions of the standing height H.
# BlazePose marks what its annotators saw (the shoulder's top, the wrist's crease); the rig's joints
# are the bones' centres of rotation. Measured on the six issue captures' frame 0 (docs/init.md;
# the six held-out captures then checked them), left and right averaged:
# - the torso's joints, in the body frame (x to the left, y backwards, z up along mid-hip to
#   mid-shoulder) from the mid-hip point; the shoulders' and hips' from their own landmarks;
_BODY_OFFSETS: dict[str, tuple[str, V3]] = {
    "pelvis": ("", (0.0, 0.009, 0.009)),
    "chest": ("", (0.0, 0.039, 0.140)),
    "head": ("", (0.0, 0.016, 0.336)),
    "l_upperarm": ("l_shoulder", (0.008, 0.014, 0.001)),
    "l_thigh": ("l_hip", (0.011, 0.013, 0.004)),
}
# - the limbs' further joints, along the segment that ends at their landmark, beyond it (the
#   wrist's measured again on the six held-out captures of synthesis version 3, whose wrists bend
#   as the clip's: 0.0285 on version 2, where every wrist was bent 59 degrees);
_ALONG = {"elbow": 0.0215, "wrist": 0.0152, "knee": -0.0035, "ankle": 0.006, "foot_index": 0.009}
# - the wrists also towards the little finger, square to the forearm (BlazePose's wrist sits on the
#   thumb's side of the rig's);
WRIST_TO_PINKY = 0.0214
# - the elbows and knees also across their limb, in the plane of its bend (towards the lower
#   segment's side), by this times (1 - cos bend): the landmark of a flexed joint moves off the
#   bones' centre of rotation, BlazePose's elbow outwards and its knee inwards. Fitted on the CMU
#   captures' frames alone (100 a joint, bends up to 150 degrees) and checked on Boxing's, whose
#   guard bends the elbows 100-150 degrees: there it takes the error across the arm from 2.9 / 3.3
#   to 2.3 / 2.3 cm rms, and across the leg from 1.0 / 1.5 to 0.7 / 1.0 (docs/init.md).
_BEND_SHIFT = {"elbow": 0.0050, "knee": -0.0140}
# - the head's top in the head's frame (x from the right ear to the left, y backwards from the nose,
#   z up), from the ears' midpoint.
HEAD_TOP: V3 = (0.0, 0.023, 0.073)
# - the feet in each foot's frame (x across the foot, outwards for the left foot and mirrored for the
#   right, y along the foot, z along the shin, down), the ankle from its joint, the tip from the
#   foot's end (BlazePose's ankle is the outer ankle bone's, and its foot index the shoe's top).
_FOOT_OFFSETS = {"ankle": (0.0186, 0.0124, 0.0017), "tip": (0.0041, 0.0079, -0.0176)}
# - the knees in each thigh's frame (x across, y forwards: the body's front, square to the thigh, z
#   down the thigh), after the feet.
_KNEE_OFFSET = (0.0016, 0.009, -0.0011)
# The height from the legs: thigh and shin over their template fractions (the arms' landmarks are
# noisier, and BlazePose's shoulders sit high, so the torso overstates it).
_HEIGHT_FROM = (("hip", "knee", 0.236), ("knee", "ankle", 0.2355))


def _height(lm: Landmarks, min_views: int) -> float:
    ratios = [
        float(np.linalg.norm(lm[f"{s}_{b}"] - lm[f"{s}_{a}"])) / f
        for s in "lr"
        for a, b, f in _HEIGHT_FROM
        if lm.seen(f"{s}_{a}", min_views) and lm.seen(f"{s}_{b}", min_views)
    ]
    if not ratios:
        raise KeypointError("the 2-D keypoints show neither leg (no height to scale by)")
    return float(np.median(ratios))


def _bend_shift(joints: dict[str, F64], top: str, mid: str, low: str, shift_m: float) -> None:
    """Move joint `mid` shift_m (1 - cos bend) across the limb top -> mid -> low, in the plane of
    its bend, towards the lower segment's side (away from it for shift_m < 0), where all three are there."""
    if not all(k in joints for k in (top, mid, low)):
        return
    u = _unit(joints[mid] - joints[top])
    d = _unit(joints[low] - joints[mid])
    across = d - u * (d @ u)
    if np.linalg.norm(across) > 1e-6:
        joints[mid] = joints[mid] + _unit(across) * shift_m * (1.0 - float(u @ d))


def _wrist_to_pinky(joints: dict[str, F64], lm: Landmarks, side: str, min_views: int, height: float) -> None:
    """Move `side`'s wrist joint WRIST_TO_PINKY of the height towards the little finger, square to
    the forearm, where the elbow, the wrist and both hand landmarks are there."""
    if not all(k in joints for k in (f"{side}_elbow", f"{side}_wrist")) or not all(
        lm.seen(f"{side}_{n}", min_views) for n in ("index", "pinky")
    ):
        return
    wrist = joints[f"{side}_wrist"]
    ax = _unit(wrist - joints[f"{side}_elbow"])
    across = lm[f"{side}_pinky"] - lm[f"{side}_index"]
    square = across - ax * (across @ ax)
    if np.linalg.norm(square) > 1e-3:
        joints[f"{side}_wrist"] = wrist + _unit(square) * WRIST_TO_PINKY * height


def _hand_tip(joints: dict[str, F64], lm: Landmarks, side: str, min_views: int, height: float) -> None:
    """`side`'s hand tip: the hand's template length from the wrist joint, towards the middle of the
    index and little fingers' landmarks (the index alone where the little finger is not seen): on
    the held-out captures of synthesis version 3, frame 0's hand tips 4.1 -> 3.4 cm median
    (docs/init.md). Nothing where the wrist or the index is missing."""
    if f"{side}_wrist" not in joints or not lm.seen(f"{side}_index", min_views):
        return
    index = lm[f"{side}_index"]
    if lm.seen(f"{side}_pinky", min_views):
        index = (index + lm[f"{side}_pinky"]) / 2
    u = _unit(index - lm[f"{side}_wrist"])
    joints[f"{side}_hand_tip"] = joints[f"{side}_wrist"] + u * _ROWS[f"{side}_hand"][6] * height


def skeleton_from_landmarks(lm: Landmarks, min_views: int = 2) -> tuple[Skeleton, float]:
    """The 15-link skeleton the landmarks mark, and the standing height it implies (metres). Radii
    are the template's at that height (measure them on the cloud afterwards). KeypointError when the
    shoulders, hips or legs are not seen; an arm or foot landmark not seen falls back to the
    template's direction from its parent."""
    missing = [n for n in REQUIRED if not lm.seen(n, min_views)]
    if missing:
        raise KeypointError(f"the 2-D keypoints do not show the {', '.join(missing)}")
    height = _height(lm, min_views)
    mid_hip = (lm["l_hip"] + lm["r_hip"]) / 2
    z = _unit((lm["l_shoulder"] + lm["r_shoulder"]) / 2 - mid_hip)
    x = lm["l_hip"] - lm["r_hip"]
    x = _unit(x - z * (x @ z))
    R = np.stack([x, np.cross(z, x), z], axis=1)  # body frame to world

    joints: dict[str, F64] = {}
    for name, (ref, off) in _BODY_OFFSETS.items():
        o = np.asarray(off) * height
        joints[name] = (lm[ref] if ref else mid_hip) + R @ o
        if name.startswith("l_"):
            joints["r" + name[1:]] = lm["r" + ref[1:]] + R @ (o * [-1.0, 1.0, 1.0])
    for side in "lr":
        for chain in (("shoulder", "elbow", "wrist"), ("hip", "knee", "ankle", "foot_index")):
            prev = joints[f"{side}_{'upperarm' if chain[0] == 'shoulder' else 'thigh'}"]
            prev_lm = lm[f"{side}_{chain[0]}"]
            for name in chain[1:]:
                key = f"{side}_{name}"
                if not lm.seen(key, min_views):
                    break
                u = _unit(lm[key] - prev_lm)
                prev, prev_lm = lm[key] + u * _ALONG[name] * height, lm[key]
                joints[key] = prev
        for top, mid, low in (("upperarm", "elbow", "wrist"), ("thigh", "knee", "ankle")):
            _bend_shift(joints, f"{side}_{top}", f"{side}_{mid}", f"{side}_{low}", _BEND_SHIFT[mid] * height)
        _wrist_to_pinky(joints, lm, side, min_views, height)
        _hand_tip(joints, lm, side, min_views, height)
    if all(lm.seen(n, min_views) for n in ("l_ear", "r_ear", "nose")):
        ear_mid = (lm["l_ear"] + lm["r_ear"]) / 2
        hx = _unit(lm["l_ear"] - lm["r_ear"])
        hy = ear_mid - lm["nose"]
        hy = _unit(hy - hx * (hy @ hx))
        head = np.stack([hx, hy, np.cross(hx, hy)], axis=1)  # head frame to world
        joints["head_top"] = ear_mid + head @ np.asarray(HEAD_TOP) * height
    # Each link runs from its joint to its child's (or its tip); names as the template's.
    spans = {"pelvis": ("pelvis", "chest"), "chest": ("chest", "head"), "head": ("head", "head_top")}
    for side in "lr":
        spans |= {
            f"{side}_upperarm": (f"{side}_upperarm", f"{side}_elbow"),
            f"{side}_forearm": (f"{side}_elbow", f"{side}_wrist"),
            f"{side}_hand": (f"{side}_wrist", f"{side}_hand_tip"),
            f"{side}_thigh": (f"{side}_thigh", f"{side}_knee"),
            f"{side}_shin": (f"{side}_knee", f"{side}_ankle"),
            f"{side}_foot": (f"{side}_ankle", f"{side}_foot_index"),
        }
    links: list[Link] = []
    for name in LINK_NAMES:
        _, parent, jname, ename, _, _, length, radius = _ROWS[name]
        p = LINK_NAMES.index(parent) if parent else -1
        a, b = spans.get(name, (name, ""))
        j = joints.get(a, links[p].end_m if p >= 0 else mid_hip)
        e = joints.get(b)
        if e is None or np.linalg.norm(e - j) < 1e-3:  # not seen: straight on from the parent
            e = j + (links[p].axis if p >= 0 else z) * length * height
        links.append(
            Link(
                name=name,
                parent=p,
                joint_m=j,
                axis=_unit(e - j),
                length_m=float(np.linalg.norm(e - j)),
                radius_m=radius * height,
                joint_name=jname,
                end_name=ename,
            )
        )
    links = _knees(_feet(_lengths(links, height), height), height, R[:, 1])
    return Skeleton(tuple(links)), height


def _lengths(links: list[Link], height: float) -> list[Link]:
    """Each link's length halfway between what its joints measure (left and right averaged: a person
    is symmetric) and the template's at `height`. The measured lengths scatter about +-10% with the
    keypoints' noise, the template's by a person's difference from the average; the mean halves
    both. Each link keeps its own joint and axis."""
    by = {lk.name: lk for lk in links}
    out = []
    for lk in links:
        twin = by.get({"l": "r", "r": "l"}.get(lk.name[0], "") + lk.name[1:], lk)
        measured = (lk.length_m + twin.length_m) / 2
        out.append(replace(lk, length_m=0.5 * measured + 0.5 * float(_ROWS[lk.name][6]) * height))
    return out


def _limb_frame(a: F64, d: F64, sign: float, min_norm: float) -> F64 | None:
    """(3, 3) rows x, y, z of a limb's frame: z its axis `a`, y the direction `d` made square to it,
    x across (mirrored by `sign` for the right side); None where d is within min_norm of a's line."""
    y = d - a * float(d @ a)
    if float(np.linalg.norm(y)) < min_norm:
        return None
    y = _unit(y)
    return np.stack([sign * np.cross(a, y), y, a])


def _feet(links: list[Link], height: float) -> list[Link]:
    """Each foot's joint moved by `_FOOT_OFFSETS` (fractions of the height) in its frame, and its axis
    turned towards its tip's offset place (its length kept: the lengths are `_lengths`' business)."""
    out = list(links)
    names = [lk.name for lk in links]
    for side, sign in (("l", 1.0), ("r", -1.0)):
        shin, k = links[names.index(f"{side}_shin")], names.index(f"{side}_foot")
        foot = links[k]
        B = _limb_frame(shin.axis, foot.axis, sign, 1e-3)  # foot frame to world: B.T
        if B is None:  # a foot along its shin
            continue
        j = foot.joint_m + B.T @ np.asarray(_FOOT_OFFSETS["ankle"]) * height
        e = foot.end_m + B.T @ np.asarray(_FOOT_OFFSETS["tip"]) * height
        out[k] = replace(foot, joint_m=j, axis=_unit(e - j))  # its length stays the halfway one
    return out


def _knees(links: list[Link], height: float, back: F64) -> list[Link]:
    """Each knee (the shin's joint) moved by `_KNEE_OFFSET` (fractions of the height) in its thigh's
    frame; the thigh turned to end there, the shin to run from there to the ankle (lengths kept)."""
    out = list(links)
    names = [lk.name for lk in links]
    for side, sign in (("l", 1.0), ("r", -1.0)):
        i, k, f = (names.index(f"{side}_{n}") for n in ("thigh", "shin", "foot"))
        thigh, shin = links[i], links[k]
        B = _limb_frame(thigh.axis, -back, sign, 0.2)
        if B is None:  # a thigh along the body's front-back
            continue
        knee = shin.joint_m + B.T @ np.asarray(_KNEE_OFFSET) * height
        out[i] = replace(thigh, axis=_unit(knee - thigh.joint_m))
        out[k] = replace(shin, joint_m=knee, axis=_unit(links[f].joint_m - knee))
    return out


def initialize_from_landmarks(cloud: FusedCloud, lm: Landmarks, cfg: InitConfig | None = None) -> InitResult:
    """The skeleton from triangulated landmarks, radii measured on the cloud. The cloud is checked as
    `initialize` checks it (InitError: no person); where the landmarks do not make a skeleton
    (KeypointError), the geometric `initialize` runs instead and its result says so (method)."""
    cfg = cfg if cfg is not None else InitConfig()
    sub, _, _ = prepare(cloud, cfg, np.random.default_rng(cfg.seed))
    try:
        skel, height = skeleton_from_landmarks(lm)
    except KeypointError:
        return initialize(cloud, cfg)
    if cfg.refine_radii:
        # Halfway between the cloud's and the template's, as the lengths (`_lengths`): an arm that
        # hangs against the torso takes some of its points, and a radius measured alone 20% too
        # wide made the tracker lose that arm (bench-01_03-300, docs/init.md).
        template = np.array([_ROWS[lk.name][7] * height for lk in skel.links])
        radii = 0.5 * measured_radii(sub, skel, cfg) + 0.5 * template
        skel = skeleton_at(skel, np.stack([lk.frame() for lk in skel.links]), radii)
    q = sub.points_world.astype(np.float64)
    fwd = np.cross(lm["l_hip"] - lm["r_hip"], skel.links[0].axis)  # left x up: forwards
    heading = float(np.degrees(np.arctan2(fwd[0], -fwd[1]))) % 360.0
    views = {n: float(lm.views[i]) for n, i in LANDMARKS.items()}  # how many views saw each
    return InitResult(skel, explained(q, skel, cfg.explained_m), height, heading, views, method="keypoints")
