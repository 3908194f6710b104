from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest

from skelcomp_core.track.segment import (
    LinkShapes,
    claim,
    cylinder_distance,
    link_moments,
    second_moments,
    segment,
    segment_compiled,
)

F64 = npt.NDArray[np.float64]


def _links(rng: np.random.Generator, n_links: int = 6) -> tuple[F64, LinkShapes]:
    """Random link poses (proper rotations) around the origin and cylinder sizes."""
    T = np.tile(np.eye(4), (n_links, 1, 1))
    for i in range(n_links):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        T[i, :3, :3] = q * np.sign(np.linalg.det(q))
        T[i, :3, 3] = rng.uniform(-0.3, 0.3, 3)
    return T, LinkShapes(rng.uniform(0.2, 0.5, n_links), rng.uniform(0.03, 0.1, n_links))


def _reference(points: F64, T: F64, shapes: LinkShapes, normals: F64 | None, max_d: float, allowed=None):  # type: ignore[no-untyped-def]
    """The definition, one point at a time: the lowest cost (distance, plus the normal tie-break)."""
    d, rdir = cylinder_distance(points, T, shapes)
    labels = np.full(len(points), -1)
    best = np.full(len(points), np.inf)
    for k in range(len(points)):
        cost = d[k].copy()
        if normals is not None:
            cost += 0.02 * (1.0 - rdir[k] @ normals[k])
        if allowed is not None:
            cost[~allowed] = np.inf
        i = int(np.argmin(cost))
        if np.isfinite(cost[i]) and d[k, i] <= max_d:
            labels[k], best[k] = i, d[k, i]
    return labels, best


@pytest.mark.parametrize("spread", [0.6, 1.5])  # 1.5: most points outside every link's ball
@pytest.mark.parametrize("with_normals", [False, True])
def test_segment_matches_the_point_by_point_definition(with_normals: bool, spread: float) -> None:
    rng = np.random.default_rng(4)
    T, shapes = _links(rng)
    points = rng.uniform(-spread, spread, size=(2000, 3))
    normals = rng.normal(size=points.shape) if with_normals else None
    if normals is not None:
        normals /= np.linalg.norm(normals, axis=1)[:, None]
    labels, best = segment(points, T, shapes, normals, max_dist_m=0.15)
    ref_labels, ref_best = _reference(points, T, shapes, normals, 0.15)
    np.testing.assert_array_equal(labels, ref_labels)
    np.testing.assert_allclose(best[labels >= 0], ref_best[labels >= 0], atol=1e-12)
    assert 0 < np.count_nonzero(labels >= 0) < len(points)  # some points fit, some are too far
    allowed = np.array([True, False, True, False, True, True])
    labels2, _ = segment(points, T, shapes, normals, 0.15, allowed=allowed)
    np.testing.assert_array_equal(labels2, _reference(points, T, shapes, normals, 0.15, allowed)[0])
    assert not np.isin(labels2, [1, 3]).any()


def test_points_on_a_cylinder_go_to_it_and_moments_are_about_the_joint() -> None:
    rng = np.random.default_rng(1)
    T, shapes = _links(rng, 2)
    T[1, :3, 3] += 2.0  # far apart: no competition
    th, z = rng.uniform(0, 2 * np.pi, 500), rng.uniform(0, shapes.lengths_m[1], 500)
    local = np.stack([shapes.radii_m[1] * np.cos(th), shapes.radii_m[1] * np.sin(th), z], axis=1)
    world = local @ T[1, :3, :3].T + T[1, :3, 3]
    labels, best = segment(world, T, shapes)
    assert np.all(labels == 1) and best.max() < 1e-9
    np.testing.assert_allclose(second_moments(local), local.T @ local / 500)
    assert segment(np.zeros((0, 3)), T, shapes)[0].shape == (0,)


@pytest.mark.parametrize("with_normals", [False, True])
def test_compiled_segmentation_claims_and_moments_equal_numpy(with_normals: bool) -> None:
    rng = np.random.default_rng(7)
    T, shapes = _links(rng)
    points = rng.uniform(-0.6, 0.6, size=(20000, 3))
    normals = rng.normal(size=points.shape) if with_normals else None
    if normals is not None:
        normals /= np.linalg.norm(normals, axis=1)[:, None]
    labels, best = segment(points, T, shapes, normals, max_dist_m=0.15)
    labels_c, best_c = segment_compiled(points, T, shapes, normals, max_dist_m=0.15)
    np.testing.assert_array_equal(labels_c, labels)
    np.testing.assert_allclose(best_c[labels >= 0], best[labels >= 0], atol=1e-12)
    # Moments of each link's points about its joint, in its frame.
    S, counts = link_moments(points, labels, T)
    for i in range(len(T)):
        pl = (points[labels == i] - T[i, :3, 3]) @ T[i, :3, :3]
        assert counts[i] == len(pl)
        np.testing.assert_allclose(S[i], second_moments(pl), atol=1e-12)
    # Claims: on any of the links' shells, away from the shared joint ends, among the available.
    links, parents = np.array([1, 3, 4]), np.array([-1, 0, 0, 1, 1, 2])
    has_children = np.array([True, True, False, False, False, False])
    available = rng.random(len(points)) > 0.3
    left = claim(points, available, T, shapes, links, parents, has_children, 0.02)
    on = np.zeros(len(points), bool)
    for i in links:
        pl = (points - T[i, :3, 3]) @ T[i, :3, :3]
        lo = 0.15 * shapes.lengths_m[i] if parents[i] >= 0 else -np.inf
        hi = 0.85 * shapes.lengths_m[i] if has_children[i] else shapes.lengths_m[i]
        on |= (
            (np.abs(np.hypot(pl[:, 0], pl[:, 1]) - shapes.radii_m[i]) < 0.02)
            & (pl[:, 2] > lo)
            & (pl[:, 2] < hi)
        )
    np.testing.assert_array_equal(left, available & ~on)
    assert (available & on).sum() > 5  # the test really claims some
