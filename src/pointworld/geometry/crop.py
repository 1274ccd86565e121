"""Point budgets: multi-sphere cropping far from the robot, then a subsampling cap (Table 1).

Multi-sphere cropping removes up to `max_spheres` balls of scene points until the scene fits the
budget. It never removes a *protected* point, one within `buffer` of any robot point, so the region
the robot acts on stays intact; sphere centres are scene points at least `buffer` from every robot
point. Each sphere's radius is clipped so that it removes no more points than are still over budget
(at the smallest radius it may remove a few more).

Deterministic mode (rng None): the centre is the remaining candidate farthest from the robot and the
radius is the smallest one in [r_min, r_max] that reaches the budget (r_max if none does).
Random mode: the centre is a uniformly random candidate and the radius uniform in [r_min, r_max],
then clipped to the radius that reaches the budget (never below r_min).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def distance_to_set(points: np.ndarray, others: np.ndarray) -> np.ndarray:
    """(N, 3), (M, 3) -> (N,) float64 distance from each point to its nearest point of `others`."""
    if len(others) == 0:
        return np.full(len(points), np.inf)
    dist, _ = cKDTree(np.asarray(others, dtype=np.float64)).query(np.asarray(points, dtype=np.float64), k=1)
    return dist


def crop_spheres(
    points: np.ndarray,
    robot_points: np.ndarray,
    budget: int,
    max_spheres: int = 3,
    radius_range: tuple[float, float] = (0.10, 0.80),
    buffer: float = 0.25,
    rng: np.random.Generator | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Remove spheres of scene points far from the robot until at most `budget` remain.

    points: (N, 3) scene points; robot_points: (M, 3) robot points (pass every step's points so the
    robot's whole path is protected). Returns keep (N,) bool, and the removed spheres' centres (S, 3)
    and radii (S,), S <= max_spheres. The budget may still be exceeded after `max_spheres` spheres, or
    when no candidate centre exists; a cap handles the rest. A sphere removes the non-protected kept
    points within its radius.
    """
    r_min, r_max = radius_range
    if not 0 < r_min <= r_max:
        raise ValueError(f"radius_range: expected 0 < min <= max, got {radius_range}")
    if budget < 0 or max_spheres < 0 or buffer < 0:
        raise ValueError(
            f"budget/max_spheres/buffer: must be non-negative, got {budget}, {max_spheres}, {buffer}"
        )
    points = np.asarray(points, dtype=np.float64)
    keep = np.ones(len(points), dtype=bool)
    centres: list[np.ndarray] = []
    radii: list[float] = []
    if len(points) > budget and max_spheres > 0:
        robot_dist = distance_to_set(points, robot_points)
        removable = robot_dist >= buffer  # protected points stay; centres are drawn from the rest
        for _ in range(max_spheres):
            excess = int(keep.sum()) - budget
            candidates = np.flatnonzero(keep & removable)
            if excess <= 0 or len(candidates) == 0:
                break
            if rng is None:
                # farthest from the robot; ties -> lowest index (argmax returns the first)
                centre = candidates[np.argmax(robot_dist[candidates])]
                radius = r_max
            else:
                centre = candidates[rng.integers(len(candidates))]
                radius = float(rng.uniform(r_min, r_max))
            d = np.linalg.norm(points[candidates] - points[centre], axis=1)
            # The smallest radius removing `excess` candidates: just past the excess-th nearest distance.
            if excess <= len(d):
                needed = float(np.partition(d, excess - 1)[excess - 1])
                radius = max(r_min, min(radius, float(np.nextafter(needed, np.inf))))
            keep[candidates[d <= radius]] = False
            centres.append(points[centre])
            radii.append(radius)
    return keep, np.array(centres, dtype=np.float64).reshape(-1, 3), np.array(radii, dtype=np.float64)


def cap_indices(num_points: int, max_points: int, rng: np.random.Generator | None = None) -> np.ndarray:
    """Sorted int64 indices of at most `max_points` of `num_points` points.

    rng: uniformly random subset without replacement; rng None: evenly strided indices
    (deterministic, spread over the input order).
    """
    if max_points <= 0:
        raise ValueError(f"max_points: expected a positive cap, got {max_points}")
    if num_points <= max_points:
        return np.arange(num_points, dtype=np.int64)
    if rng is None:
        return np.floor(np.arange(max_points) * (num_points / max_points)).astype(np.int64)
    return np.sort(rng.choice(num_points, size=max_points, replace=False)).astype(np.int64)
