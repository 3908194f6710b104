"""Accuracy measures of tracking."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]


def bounding_ball(points: npt.ArrayLike, iterations: int = 200) -> tuple[F64, float]:
    """Centre and radius of the minimum bounding ball of (N, 3) points, within about 1%.

    Badoiu-Clarkson iterations: step towards the farthest point by 1/(i+1); the result encloses every
    point (the radius is the exact farthest distance from the final centre).
    """
    p = np.asarray(points, dtype=np.float64)
    if len(p) == 0:
        raise ValueError("bounding_ball of no points")
    c = p.mean(axis=0)
    for i in range(1, iterations + 1):
        far = p[np.argmax(np.sum((p - c) ** 2, axis=1))]
        c = c + (far - c) / (i + 1)
    r = float(np.sqrt(np.max(np.sum((p - c) ** 2, axis=1))))
    return c, r


def normalized_joint_error(est: F64, truth: F64, radius_m: float) -> float:
    """The paper's e_t: mean joint distance between (J, 3) estimate and truth over the ball radius."""
    if est.shape != truth.shape:
        raise ValueError(f"joint arrays differ: {est.shape} vs {truth.shape}")
    return float(np.mean(np.linalg.norm(est - truth, axis=1)) / radius_m)
