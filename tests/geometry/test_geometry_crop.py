"""Multi-sphere cropping and the subsampling cap keep their budgets."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pointworld.geometry.crop import cap_indices, crop_spheres, distance_to_set


def _scene(rng, n=3000):
    pts = rng.uniform(-1.0, 1.0, size=(n, 3))
    robot = rng.normal(scale=0.03, size=(60, 3)) + np.array([0.0, 0.0, 0.2])
    return pts, robot


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31), budget=st.integers(100, 2900), random_mode=st.booleans())
def test_crop_rules_hold(seed, budget, random_mode):
    rng = np.random.default_rng(seed)
    pts, robot = _scene(rng)
    keep, centres, radii = crop_spheres(pts, robot, budget, rng=rng if random_mode else None)
    d = distance_to_set(pts, robot)
    assert keep[d < 0.25].all()  # nothing within the buffer of the robot is removed
    assert 1 <= len(radii) <= 3
    assert np.all((radii >= 0.10) & (radii <= 0.80))
    assert np.all(distance_to_set(centres, robot) >= 0.25)  # centres are far from the robot
    # removed points are exactly the unprotected points inside the spheres
    in_ball = (np.linalg.norm(pts[:, None] - centres[None], axis=2) <= radii).any(1)
    np.testing.assert_array_equal(~keep, in_ball & (d >= 0.25))
    # it stops as soon as the budget holds, and only misses it after using every sphere
    assert keep.sum() <= budget or len(radii) == 3


def test_deterministic_crop_removes_just_the_excess(rng):
    pts, robot = _scene(rng, n=4000)
    keep, centres, radii = crop_spheres(pts, robot, 3900)
    assert keep.sum() == 3900  # continuous coordinates: no distance ties
    assert len(radii) == 1
    d = distance_to_set(pts, robot)
    np.testing.assert_array_equal(centres[0], pts[np.argmax(d)])  # farthest point from the robot
    keep_r = crop_spheres(pts, robot, 3900, rng=np.random.default_rng(1))[0]
    assert keep_r.sum() <= 3900


def test_crop_is_deterministic_and_noop_under_budget(rng):
    pts, robot = _scene(rng)
    a = crop_spheres(pts, robot, 1000)[0]
    b = crop_spheres(pts, robot, 1000)[0]
    assert a.tobytes() == b.tobytes()
    assert crop_spheres(pts, robot, len(pts))[0].all()
    with pytest.raises(ValueError, match="radius_range"):
        crop_spheres(pts, robot, 10, radius_range=(0.5, 0.1))[0]


def test_cap_indices(rng):
    np.testing.assert_array_equal(cap_indices(5, 10), np.arange(5))
    det = cap_indices(1000, 300)
    assert len(det) == 300 and len(np.unique(det)) == 300 and det.max() < 1000
    np.testing.assert_array_equal(det, cap_indices(1000, 300))
    rnd = cap_indices(1000, 300, rng)
    assert len(np.unique(rnd)) == 300 and np.all(np.diff(rnd) > 0)
    with pytest.raises(ValueError, match="max_points"):
        cap_indices(3, 0)
