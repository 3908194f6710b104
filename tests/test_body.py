from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from skelcomp_core.synth.body import (
    LINK_TABLE,
    TRACKED_POINT_NAMES,
    BodyMesh,
    Region,
    initial_skeleton,
    rest_motion,
    skin,
    tracked_points,
    vertex_normals,
)
from skelcomp_core.synth.garment import add_skirt


def _pose_with(body: BodyMesh, joint: str, rotvec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotations and joint positions with one joint (and its subtree) turned about that joint."""
    J = len(body.joint_names)
    rot = np.broadcast_to(np.eye(3), (J, 3, 3)).copy()
    pos = body.rest_joints.copy()
    j = body.joint(joint)
    R = Rotation.from_rotvec(rotvec).as_matrix()
    sub = [j]
    for k in range(J):
        if body.parents[k] in sub:
            sub.append(k)
    for k in sub:
        rot[k] = R
        pos[k] = body.rest_joints[j] + R @ (body.rest_joints[k] - body.rest_joints[j])
    return rot, pos


def test_identity_pose_leaves_mesh_unchanged(body: BodyMesh) -> None:
    rm = rest_motion(body)
    v = skin(body, rm.rotations[0], rm.joints[0])
    np.testing.assert_allclose(v, body.rest_vertices, atol=1e-12)


def test_rest_body_is_human_sized_on_the_floor(body: BodyMesh) -> None:
    v = body.rest_vertices
    assert v[:, 2].min() == 0.0
    assert 1.6 < v[:, 2].max() < 1.85
    assert np.allclose(body.skin_weights.sum(1), 1.0)
    # Every clothing region of a dressed person is present.
    assert {Region.SKIN, Region.SHIRT, Region.TROUSERS, Region.HAIR, Region.SHOES} <= set(
        body.region.tolist()
    )


def test_skinning_is_continuous_across_the_elbow(body: BodyMesh) -> None:
    """Bending the elbow 60 degrees tears nothing: no mesh edge (1-2 cm long) changes by 2.5 cm."""
    rot, pos = _pose_with(body, "LeftForeArm", np.array([0.0, 0.0, np.pi / 3]))
    v = skin(body, rot, pos)
    e = np.concatenate([body.faces[:, [0, 1]], body.faces[:, [1, 2]], body.faces[:, [2, 0]]])
    rest_len = np.linalg.norm(body.rest_vertices[e[:, 0]] - body.rest_vertices[e[:, 1]], axis=1)
    new_len = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
    assert np.max(np.abs(new_len - rest_len)) < 0.025
    # Flesh near the joint blends: some vertices move part-way (neither rigid with the upper arm nor
    # with the forearm), which rigid links cannot do.
    j = body.joint("LeftForeArm")
    near = np.linalg.norm(body.rest_vertices - body.rest_joints[j], axis=1) < 0.1
    R = Rotation.from_rotvec([0.0, 0.0, np.pi / 3]).as_matrix()
    rigid_fore = body.rest_joints[j] + (body.rest_vertices - body.rest_joints[j]) @ R.T
    d_up = np.linalg.norm(v - body.rest_vertices, axis=1)
    d_fore = np.linalg.norm(v - rigid_fore, axis=1)
    blended = near & (d_up > 2e-3) & (d_fore > 2e-3)
    assert blended.sum() > 20


def test_skinning_small_rotation_moves_vertices_little(body: BodyMesh) -> None:
    """Lipschitz continuity: a 1 degree knee turn moves no vertex more than 1 degree of its lever arm."""
    ang = np.deg2rad(1.0)
    rot, pos = _pose_with(body, "LeftLeg", np.array([ang, 0.0, 0.0]))
    v = skin(body, rot, pos)
    lever = np.linalg.norm(body.rest_vertices - body.rest_joints[body.joint("LeftLeg")], axis=1)
    moved = np.linalg.norm(v - body.rest_vertices, axis=1)
    assert np.all(moved <= ang * lever + 1e-9)
    assert moved.max() > 0.5 * ang * 0.4  # the foot, ~0.45 m away, really moves


def test_initial_skeleton_has_15_links_rooted_at_the_pelvis(body: BodyMesh) -> None:
    skel = initial_skeleton(body, rest_motion(body))
    assert len(skel) == 15 == len(LINK_TABLE)
    assert skel.links[0].name == "pelvis" and skel.links[0].parent == -1
    for lk in skel.links:
        assert 0.02 < lk.radius_m < 0.2, lk
        assert 0.05 < lk.length_m < 0.6, lk
    # A child link starts where its parent's chain says: forearm at the upper arm's end.
    ua, fa = skel.links[skel.index("l_upperarm")], skel.links[skel.index("l_forearm")]
    np.testing.assert_allclose(ua.end_m, fa.joint_m, atol=1e-9)
    pts = tracked_points(body, rest_motion(body), 0)
    assert set(pts) == set(TRACKED_POINT_NAMES)


def test_vertex_normals_point_outwards(body: BodyMesh) -> None:
    n = vertex_normals(body.rest_vertices, body.faces)
    torso = (body.region == Region.SHIRT) & (np.abs(body.rest_vertices[:, 0]) < 0.1)
    c = body.rest_vertices[torso].mean(0)
    out = body.rest_vertices[torso] - c
    out[:, 2] = 0
    assert np.mean(np.sum(n[torso] * out, axis=1) > 0) > 0.9


def test_skirt_follows_no_single_bone(body: BodyMesh) -> None:
    dressed, skirt = add_skirt(body)
    s = slice(skirt.first_vertex, None)
    assert np.all(dressed.region[s] == Region.GARMENT)
    hem = skirt.hem_weight > 0.9
    # At the hem, weights are split between the pelvis and the thighs.
    w = dressed.skin_weights[s][hem]
    assert np.all(np.sort(w, axis=1)[:, -2] > 0.1)


def test_skirt_motion_is_not_rigid(body: BodyMesh) -> None:
    """Between two frames of a walk, no rigid transform explains the hem; one does the shin."""
    from services.tools.synth import SynthConfig, build_scene
    from skelcomp_core.synth.scene import posed_vertices
    from tests.conftest import require_cmu

    cfg = SynthConfig(motion=str(require_cmu()), out=Path("unused"), frames=20, garment="skirt")
    scene, _ = build_scene(cfg)
    assert scene.skirt is not None
    v0, v1 = posed_vertices(scene, 0), posed_vertices(scene, 19)

    def rigid_residual(idx: np.ndarray) -> float:
        p, q = v0[idx], v1[idx]
        pc, qc = p - p.mean(0), q - q.mean(0)
        U, _, Vt = np.linalg.svd(pc.T @ qc)
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
        R = Vt.T @ D @ U.T
        return float(np.sqrt(np.mean(np.sum((pc @ R.T - qc) ** 2, axis=1))))

    hem = np.flatnonzero(scene.skirt.hem_weight > 0.8) + scene.skirt.first_vertex
    shin = np.flatnonzero(scene.body.dominant_joint == scene.body.joint("LeftLeg"))
    shin = shin[scene.body.skin_weights[shin].max(1) > 0.999]
    assert rigid_residual(shin) < 1e-6
    assert rigid_residual(hem) > 0.01
