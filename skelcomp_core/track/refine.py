"""A skeleton estimated on several frames, carried back to the first by the tracked motion.

One frame's estimate (track/keypoints.py) misses each joint by a few centimetres, and a good part
of that is the frame's own noise: the 2-D keypoints of those images, that frame's depth. The
tracker, started from the first frame's estimate, knows how every link moved since. So the later
frames' estimates can be brought back to the first frame, link by link, and their median taken:

    p_0 = T_world_link(0) T_world_link(k)^-1 p_k

for each link's joint and distal end p_k as frame k's estimate puts them, with the link's tracked
pose at frame k and at the start. A joint sits at its link's origin, so an error in the link's
tracked rotation barely moves it; the ends of the leaf links (hands, feet, head) carry it over
their length. A frame whose carried-back joints disagree with the first frame's estimate by more
than a few centimetres (their median distance) was tracked astray on the way, and is left out: a
capture that starts with a calibration pose and then jumps (the CMU clips' first frame) loses the
tracker at once, 28-37 cm, where the frames tracked well disagree by 1-3.3 cm. One link can go
astray alone (a hand lost while the rest held): a frame is also left out of the median of a link
whose carried joint or end is more than 10 cm from the first frame's. Measured in
docs/init.md (tracking 300 frames from the result, against truth).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np
import numpy.typing as npt

from skelcomp_core.skeleton import Skeleton
from skelcomp_core.track.config import JointConfig, TrackerConfig
from skelcomp_core.track.init import InitResult

F64 = npt.NDArray[np.float64]


def carried_back(estimate: Skeleton, T_start: F64, T_now: F64) -> tuple[F64, F64]:
    """(L, 3) joints and (L, 3) ends of frame k's `estimate`, in the start frame: each link's moved
    by its tracked motion from T_now (L, 4, 4) back to T_start (L, 4, 4)."""
    M = T_start @ np.linalg.inv(T_now)  # (L, 4, 4): frame k's world to the start's, per link
    j = np.stack([lk.joint_m for lk in estimate.links])
    e = np.stack([lk.end_m for lk in estimate.links])
    rot, t = M[:, :3, :3], M[:, :3, 3]
    return np.einsum("lij,lj->li", rot, j) + t, np.einsum("lij,lj->li", rot, e) + t


MAX_DISAGREEMENT_M = 0.06
# A link whose carried joint or end is farther than this from the first frame's estimate of it was
# tracked astray on its own (a hand lost after the CMU clips' T-pose while the rest held): that
# frame is left out of that link's median.
MAX_LINK_DISAGREEMENT_M = 0.10
# The default estimate (`skelcomp init`, the offline `--init auto`, the live encoder): frames 0, 3,
# ..., 15 (docs/init.md, "Several frames").
FRAMES = 6
EVERY = 3
# The tracker that carries the estimates back: the first frame's hands are an estimate too, so their
# bend is limited from the forearms' axes, not about that estimate's direction (with the tracker's
# default cone about it, boxing-400's frame-0 hand tip came out 12.7 cm off, 5.7 without).
TRACKER = replace(TrackerConfig(), joints=JointConfig().hands_from_forearms())


def refine(
    start: Skeleton,
    estimates: Sequence[Skeleton],
    poses: Sequence[F64],
    max_disagreement_m: float = MAX_DISAGREEMENT_M,
    max_link_disagreement_m: float = MAX_LINK_DISAGREEMENT_M,
) -> tuple[Skeleton, int]:
    """`start` (the first frame's estimate, the one tracked) with each link's joint and axis the
    median of `estimates` (frames' own estimates, the first one included or not), each carried back
    from its frame's tracked T_world_link in `poses` (L, 4, 4): the axis towards the median of the
    carried ends. Its length and radius are the median of the estimates' own (they do not move with
    the pose, and the two medians' distance would not keep an estimate's length constraints). An
    estimate whose carried joints are a median distance of more than `max_disagreement_m` from
    `start`'s is left out (its frame was tracked astray), and so is, from one link's median, an
    estimate whose carried joint or end of that link is more than `max_link_disagreement_m` from
    `start`'s (that link was; where none agrees, the link stays `start`'s). The names, the tree and
    the link order stay `start`'s. Returns the skeleton and how many estimates it is the median of
    (0: none agreed, and it is `start`)."""
    if len(estimates) != len(poses) or not estimates:
        raise ValueError(f"refine: {len(estimates)} estimates for {len(poses)} poses (need >= 1 of each)")
    names = start.names
    for s in estimates:
        if s.names != names:
            raise ValueError("refine: the estimates' links differ from the start skeleton's")
    T0 = np.stack([lk.frame() for lk in start.links])
    J0 = np.stack([lk.joint_m for lk in start.links])
    back, kept = [], []
    for s, T in zip(estimates, poses, strict=True):
        j, e = carried_back(s, T0, np.asarray(T, np.float64))
        if float(np.median(np.linalg.norm(j - J0, axis=1))) <= max_disagreement_m:
            back.append((j, e))
            kept.append(s)
    if not kept:
        return start, 0
    E0 = np.stack([lk.end_m for lk in start.links])
    J, E = np.stack([b[0] for b in back]), np.stack([b[1] for b in back])  # (K, L, 3)
    near = np.maximum(np.linalg.norm(J - J0, axis=2), np.linalg.norm(E - E0, axis=2))
    agree = near <= max_link_disagreement_m  # (K, L)
    joints, ends = J0.copy(), E0.copy()
    for i in range(len(start.links)):
        if agree[:, i].any():
            joints[i] = np.median(J[agree[:, i], i], axis=0)
            ends[i] = np.median(E[agree[:, i], i], axis=0)
    lengths = np.median([[lk.length_m for lk in s.links] for s in kept], axis=0)
    radii = np.median([[lk.radius_m for lk in s.links] for s in kept], axis=0)
    links = []
    for i, lk in enumerate(start.links):
        span = ends[i] - joints[i]
        n = float(np.linalg.norm(span))
        if n < 1e-3:  # the median collapsed the link: keep the start's
            links.append(lk)
            continue
        links.append(
            replace(
                lk, joint_m=joints[i], axis=span / n, length_m=float(lengths[i]), radius_m=float(radii[i])
            )
        )
    return Skeleton(tuple(links)), len(kept)


def refined(first: InitResult, estimates: Sequence[InitResult], poses: Sequence[F64]) -> InitResult:
    """`first` (the first frame's estimate) as `refine` makes it from `estimates` (frames' own,
    the first one's included or not) at their tracked `poses`; an estimate by another method than
    `first`'s (the keypoints fell back to geometry there) is left out. Where no other frame agrees
    with the first, `first` itself (frames_used 1)."""
    same = [(e.skeleton, T) for e, T in zip(estimates, poses, strict=True) if e.method == first.method]
    if not same:
        return first
    skel, used = refine(first.skeleton, [s for s, _ in same], [T for _, T in same])
    return replace(first, skeleton=skel, frames_used=used) if used > 1 else first
