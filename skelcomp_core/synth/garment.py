"""A loose skirt: cloth that follows no single bone.

The skirt hangs from the waist to below the knees. Near the waist it moves with the pelvis; towards
the hem each side blends in its thigh, and the hem also trails the body's velocity and flutters.
Rigid links cannot explain that motion, so captures with a skirt carry real non-rigid residuals.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from skelcomp_core.synth.body import BodyMesh, BodyMotion, Region

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Skirt:
    """Per-vertex data for the dynamic part of a skirt appended to a body mesh."""

    first_vertex: int  # skirt vertices are body.rest_vertices[first_vertex:]
    hem_weight: F64  # (S,) 0 at the waist, 1 at the hem
    angle: F64  # (S,) azimuth around the body axis, radians


def add_skirt(body: BodyMesh, rings: int = 14, around: int = 64) -> tuple[BodyMesh, Skirt]:
    """Append a skirt mesh to the body, skinned to the pelvis and both thighs."""
    j = body.joint
    pelvis = body.rest_joints[j("Hips")]
    knee_z = 0.5 * (body.rest_joints[j("LeftLeg"), 2] + body.rest_joints[j("RightLeg"), 2])
    top_z = pelvis[2] + 0.06
    hem_z = knee_z - 0.08
    v = body.rest_vertices
    # Measure the waist on the trousers only: in the rest A-pose the hands hang at hip height.
    near_top = (np.abs(v[:, 2] - top_z) < 0.02) & (body.region == Region.TROUSERS)
    centre = np.array([pelvis[0], np.median(v[near_top, 1]), 0.0])
    r_top = float(np.percentile(np.hypot(v[near_top, 0] - centre[0], v[near_top, 1] - centre[1]), 95)) + 0.012
    r_hem = r_top + 0.16
    s = np.linspace(0.0, 1.0, rings)
    ang = np.linspace(0.0, 2 * np.pi, around, endpoint=False)
    S, A = np.meshgrid(s, ang, indexing="ij")
    radius = r_top + (r_hem - r_top) * S**0.8
    # A gentle fold pattern, as real cloth never hangs as a perfect cone.
    radius = radius * (1.0 + 0.04 * S * np.sin(8 * A))
    sv = np.stack(
        [
            centre[0] + radius * np.cos(A),
            centre[1] + radius * np.sin(A),
            top_z + (hem_z - top_z) * S,
        ],
        axis=-1,
    ).reshape(-1, 3)
    idx = np.arange(rings * around).reshape(rings, around)
    a, b = idx[:-1], np.roll(idx[:-1], -1, axis=1)
    c, d = idx[1:], np.roll(idx[1:], -1, axis=1)
    sf = np.concatenate(
        [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([b, d, c], -1).reshape(-1, 3)]
    ).astype(np.int32)
    # Skin weights: pelvis at the waist, the near thigh towards the hem (left is +x).
    sflat, aflat = S.reshape(-1), A.reshape(-1)
    side_l = 0.5 + 0.5 * np.cos(aflat)
    leg = 0.65 * sflat
    K = body.skin_joints.shape[1]
    sj = np.zeros((len(sv), K), np.int64)
    sw = np.zeros((len(sv), K))
    sj[:, 0], sj[:, 1], sj[:, 2] = j("Hips"), j("LeftUpLeg"), j("RightUpLeg")
    sw[:, 0] = 1.0 - leg
    sw[:, 1] = leg * side_l
    sw[:, 2] = leg * (1.0 - side_l)
    n0 = len(v)
    out = BodyMesh(
        rest_vertices=np.concatenate([v, sv]),
        faces=np.concatenate([body.faces, sf + n0]),
        skin_joints=np.concatenate([body.skin_joints, sj]),
        skin_weights=np.concatenate([body.skin_weights, sw]),
        joint_names=body.joint_names,
        parents=body.parents,
        rest_joints=body.rest_joints,
        region=np.concatenate([body.region, np.full(len(sv), Region.GARMENT, np.uint8)]),
        rest_tips=body.rest_tips,
    )
    return out, Skirt(n0, sflat, aflat)


def skirt_offsets(skirt: Skirt, motion: BodyMotion, fps: float, frame: int) -> F64:
    """(S, 3) world displacement of the skirt vertices at one frame: trailing sway plus flutter."""
    pelvis = motion.joints[:, 0]
    dt = 1.0 / fps
    # Exponentially smoothed pelvis velocity up to this frame: the hem lags behind the hips.
    vel = np.zeros(3)
    alpha = 1.0 - np.exp(-dt / 0.25)
    for k in range(max(1, frame - 20), frame + 1):
        vel += alpha * ((pelvis[k] - pelvis[k - 1]) / dt - vel)
    w = skirt.hem_weight**2
    sway = -0.12 * np.clip(vel, -2.0, 2.0)
    sway[2] = 0.0
    t = frame * dt
    flutter = 0.018 * np.sin(2 * np.pi * 1.3 * t + 3.0 * skirt.angle) * w
    radial = np.stack([np.cos(skirt.angle), np.sin(skirt.angle), np.zeros_like(skirt.angle)], axis=1)
    offsets: F64 = w[:, None] * sway[None, :] + flutter[:, None] * radial
    return offsets
