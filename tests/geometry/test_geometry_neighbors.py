"""Nearest-robot-point distances equal brute force, numpy and packed torch."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pointworld.geometry.neighbors import nearest_robot_distance, nearest_robot_distance_torch, robot_kdtree


def _brute(scene, robot):
    return np.linalg.norm(scene[None, :, None, :] - robot[:, None, :, :], axis=-1).min(-1)  # (T, N)


def test_numpy_matches_brute_force(rng):
    scene = rng.normal(size=(300, 3))
    robot = rng.normal(size=(5, 40, 3))
    d = nearest_robot_distance(scene, robot)
    assert d.shape == (5, 300)
    np.testing.assert_allclose(d, _brute(scene, robot), rtol=1e-6)


@pytest.mark.parametrize("method", ["kdtree", "matmul"])
def test_torch_packed_matches_brute_force_per_clip(rng, method):
    counts_n, counts_r, T = [120, 1, 77], [30, 7, 50], 4
    scenes = [rng.normal(size=(n, 3)) for n in counts_n]
    robots = [rng.normal(size=(T, r, 3)) + 5.0 * b for b, r in enumerate(counts_r)]  # far apart per clip
    got = nearest_robot_distance_torch(
        torch.from_numpy(np.concatenate(scenes)).float(),
        torch.tensor([0, *np.cumsum(counts_n)]),
        torch.from_numpy(np.concatenate(robots, axis=1)).float(),
        torch.tensor([0, *np.cumsum(counts_r)]),
        pair_budget=T * 50 * 8,  # force several chunks per clip
        method=method,
    )
    want = np.concatenate([_brute(s, r) for s, r in zip(scenes, robots)], axis=1)
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(
        got.numpy()[:, :120], nearest_robot_distance(scenes[0], robots[0]), rtol=1e-5, atol=1e-6
    )


def test_robot_kdtree_gives_scipys_default_tree_distances_bit_for_bit(rng):
    """The tree's build settings are for speed only: the same nearest distances, to the last bit, as scipy's default
    tree, on a clustered gripper-like cloud (where the two split rules build different trees) and a uniform one."""
    from scipy.spatial import cKDTree

    scene = rng.uniform(-0.3, 0.3, size=(2000, 3))
    for robot in (rng.normal(0, 0.03, size=(500, 3)) + [0.1, 0, 0.1], rng.uniform(-0.3, 0.3, size=(500, 3))):
        got, got_index = robot_kdtree(robot).query(scene, k=1)
        want, _ = cKDTree(robot).query(scene, k=1)
        assert np.array_equal(got, want)
        np.testing.assert_allclose(np.linalg.norm(scene - robot[got_index], axis=1), got, rtol=1e-12)
