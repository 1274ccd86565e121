"""Voxel sampling and the workspace-bounds filter."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pointworld.geometry.bounds import within_bounds_over_clip
from pointworld.geometry.voxel import voxel_ids, voxel_keys, voxel_sample_indices


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31), n=st.integers(1, 400), size=st.floats(0.01, 0.3), random_pick=st.booleans()
)
def test_one_point_per_voxel_and_every_voxel_covered(seed, n, size, random_pick):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-0.5, 0.5, size=(n, 3)).astype(np.float32)
    idx = voxel_sample_indices(pts, size, rng=rng if random_pick else None)
    assert idx.dtype == np.int64
    assert np.all(np.diff(idx) > 0)  # sorted, no repeats
    keys = voxel_keys(pts, size)
    picked = {tuple(k) for k in keys[idx]}
    assert len(picked) == len(idx)  # one point per voxel
    assert picked == {tuple(k) for k in keys}  # every occupied voxel covered


def test_deterministic_pick_is_nearest_voxel_centre():
    size = 0.1
    pts = np.array([[0.01, 0.01, 0.01], [0.05, 0.06, 0.05], [0.09, 0.09, 0.09], [0.15, 0.05, 0.05]])
    np.testing.assert_array_equal(voxel_sample_indices(pts, size), [1, 3])
    # same input, same output; negative coordinates use floor, not truncation
    np.testing.assert_array_equal(voxel_keys(np.array([[-0.01, 0.0, 0.19]]), size), [[-1, 0, 1]])
    # exact ties go to the lowest index
    np.testing.assert_array_equal(
        voxel_sample_indices(np.array([[0.375, 0.25, 0.25], [0.125, 0.25, 0.25]]), 0.5), [0]
    )


@pytest.mark.parametrize("case", ["nearest", "random", "nan_points"])
def test_picks_are_those_of_a_sort_by_voxel_priority_and_index(rng, case):
    """The pick of each voxel: the first of its points sorted by (priority, index), NaN priorities last."""
    pts = rng.integers(0, 6, size=(3000, 3)) * 0.01 + 0.0025  # exact duplicates: many equal priorities
    size = 0.02
    if case == "nan_points":
        pts[rng.choice(3000, 40, replace=False), 0] = np.nan
    gen = np.random.default_rng(3) if case == "random" else None
    with np.errstate(invalid="ignore"):  # NaN coordinates have no voxel: they share one of their own
        got = voxel_sample_indices(pts, size, rng=gen)
        keys = voxel_keys(pts, size)
    ids, _ = voxel_ids(keys)
    if case == "random":
        priority = np.random.default_rng(3).random(len(pts))
    else:
        priority = np.linalg.norm(pts - (keys + 0.5) * size, axis=1)
    order = np.lexsort((np.arange(len(ids)), priority, ids))  # the specification, as a sort
    first = np.r_[True, ids[order[1:]] != ids[order[:-1]]]
    np.testing.assert_array_equal(got, np.sort(order[first]))


def test_random_pick_varies_but_covers(rng):
    pts = rng.uniform(0, 0.1, size=(500, 3))  # all in one 0.2 voxel
    picks = {int(voxel_sample_indices(pts, 0.2, rng=rng)[0]) for _ in range(20)}
    assert len(picks) > 5


def test_voxel_rejects_bad_size():
    with pytest.raises(ValueError, match="voxel_size"):
        voxel_sample_indices(np.zeros((3, 3)), 0.0)


def test_bounds_filter_drops_points_that_ever_leave():
    flows = np.zeros((4, 5, 3), dtype=np.float32)
    flows[2, 1, 0] = 3.5  # leaves at one step only
    flows[:, 2, 2] = -3.0  # on the boundary: kept
    flows[3, 3, 1] = -3.01
    flows[1, 4, 2] = np.nan
    np.testing.assert_array_equal(within_bounds_over_clip(flows, 3.0), [True, False, True, False, False])
    assert within_bounds_over_clip(np.zeros((0, 2, 3)), 1.0).tolist() == [True, True]  # no frames: nothing leaves
    with pytest.raises(ValueError, match="flows"):
        within_bounds_over_clip(np.zeros((4, 3)), 3.0)


@pytest.mark.parametrize("spread", [5, 2**40])
def test_voxel_ids_follow_lexicographic_key_order(rng, spread):
    keys = rng.integers(-spread, spread, size=(300, 3))
    keys[100:200] = keys[:100]  # shared voxels
    ids, count = voxel_ids(keys)
    _, expected = np.unique(keys, axis=0, return_inverse=True)
    np.testing.assert_array_equal(ids, expected.reshape(-1))
    assert count == len(np.unique(keys, axis=0))
