"""Geodesic extrema of a point cloud (skelcomp_core.track.geodesic), as `skelcomp init` uses them."""

from __future__ import annotations

import numpy as np

from skelcomp_core.skeleton import Link, Skeleton
from skelcomp_core.track.geodesic import geodesic_extrema, point_at_distance, voxel_means
from skelcomp_core.track.init import surface_cloud

# A starfish of a body: a ball of radius 0.15 m with five limbs of radius 4 cm (lengths in metres).
LIMBS = {
    "up": ((0.0, 0.0, 1.0), 0.35),
    "left": ((1.0, 0.0, -0.2), 0.7),
    "right": ((-1.0, 0.0, -0.2), 0.7),
    "down-l": ((0.3, 0.0, -1.0), 0.9),
    "down-r": ((-0.3, 0.0, -1.0), 0.9),
}


def _starfish(rng: np.random.Generator) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    centre = np.array([0.0, 0.0, 1.0])
    ball = rng.normal(size=(3000, 3))
    parts = [centre + 0.15 * ball / np.linalg.norm(ball, axis=1)[:, None]]
    tips = {}
    for name, (d, length) in LIMBS.items():
        axis = np.asarray(d) / np.linalg.norm(d)
        start = centre + 0.1 * axis
        lk = Link(name, -1, start, axis, length, 0.04)
        parts.append(surface_cloud(Skeleton((lk,)), 0.01).points_world.astype(np.float64))
        tips[name] = start + axis * length
    return np.concatenate(parts), tips


def test_the_extrema_are_the_limbs_tips_whatever_order() -> None:
    pts, tips = _starfish(np.random.default_rng(0))
    ext = geodesic_extrema(pts, count=5)
    found = ext.nodes_m[ext.extrema]
    # Each tip has exactly one extremum within 5 cm (a limb's mantle ends at its tip ring).
    for name, tip in tips.items():
        near = np.linalg.norm(found - tip, axis=1) < 0.05
        assert near.sum() == 1, name
    assert ext.distance_m[ext.centre] == 0.0


def test_a_limbs_centreline_runs_along_its_axis() -> None:
    pts, tips = _starfish(np.random.default_rng(1))
    ext = geodesic_extrema(pts, count=5)
    leg = int(ext.extrema[np.argmin(np.linalg.norm(ext.nodes_m[ext.extrema] - tips["down-l"], axis=1))])
    line = ext.centreline(leg, 0.08)  # twice the limb's radius, as init uses it
    axis = np.array([0.3, 0.0, -1.0]) / np.linalg.norm([0.3, 0.0, -1.0])
    start = np.array([0.0, 0.0, 1.0]) + 0.1 * axis
    # Along the limb's middle (away from the tip and the ball), within 2 cm of its axis (measured
    # 1.4 cm); the surface path itself is 4 cm off it.
    rel = line - start
    along = rel @ axis
    mid = (along > 0.2) & (along < 0.7)
    assert mid.sum() > 5
    off_axis = np.linalg.norm(rel[mid] - np.outer(along[mid], axis), axis=1)
    assert np.max(off_axis) < 0.02
    raw = ext.nodes_m[ext.path(leg)] - start
    raw_along = raw @ axis
    keep = (raw_along > 0.2) & (raw_along < 0.7)
    assert np.min(np.linalg.norm(raw[keep] - np.outer(raw_along[keep], axis), axis=1)) > 0.035


def test_only_the_largest_connected_part_counts() -> None:
    pts, _ = _starfish(np.random.default_rng(2))
    stray = np.random.default_rng(3).normal([2.0, 2.0, 0.1], 0.01, (200, 3))  # a box on the floor
    ext = geodesic_extrema(np.concatenate([pts, stray]), count=5)
    assert np.all(np.linalg.norm(ext.nodes_m - [2.0, 2.0, 0.1], axis=1) > 0.5)


def test_voxel_means_average_each_voxel() -> None:
    pts = np.array([[0.01, 0.01, 0.01], [0.02, 0.02, 0.02], [0.11, 0.0, 0.0]])
    out = voxel_means(pts, 0.05)
    assert sorted(map(tuple, np.round(out, 6))) == [(0.015, 0.015, 0.015), (0.11, 0.0, 0.0)]


def test_point_at_distance_interpolates_along_a_polyline() -> None:
    line = np.array([[0.0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [0.2, 0.3, 0]])
    np.testing.assert_allclose(point_at_distance(line, line[0], 0.15), [0.15, 0, 0], atol=1e-12)
    # Straight-line distance from the origin, not arc length: on the bent part.
    p = point_at_distance(line, line[0], 0.25)
    np.testing.assert_allclose(p, [0.2, 0.15, 0.0], atol=1e-12)
    # Never that far: the last vertex.
    np.testing.assert_allclose(point_at_distance(line, line[0], 5.0), line[-1])
    np.testing.assert_allclose(point_at_distance(line, line[0], 0.0), line[0])
