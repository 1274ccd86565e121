"""Nearest-robot-point distances equal brute force, numpy and packed torch."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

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


def _ring_with_axis(rng):
    """Robot points on two rings (radius 5 cm) and scene points on their axis, where every ring point is equally
    near in exact arithmetic and float32 cannot tell them apart, plus scene points around them."""
    angle = rng.uniform(0, 2 * np.pi, 400)
    ring = np.stack([0.05 * np.cos(angle), 0.05 * np.sin(angle), np.zeros_like(angle)], 1) + [0.3, -0.2, 0.5]
    robot = np.stack([ring, ring + [0.01, 0, 0]])  # (2, 400, 3)
    axis = np.c_[np.full(300, 0.3), np.full(300, -0.2), rng.uniform(0, 1, 300)]
    return np.concatenate([axis, rng.uniform(-0.5, 0.5, (300, 3))]), robot


def _kdtree_search(scene, robot):
    found = [robot_kdtree(r).query(scene, k=1) for r in robot]
    return np.stack([d for d, _ in found]), np.stack([i for _, i in found])


def test_gemm_search_gives_the_kdtree_distances_bit_for_bit(rng):
    """On a gripper-like blob above a table, a uniform cloud and the tie-ridden rings, the certified GEMM search
    returns scipy's distances to the last bit, and each index names a robot point at exactly that distance (the
    kd-tree's own where no two are equally near); on the rings the float32 argmin alone (no certificate) would
    not."""
    from unittest import mock

    import pointworld.geometry.nearest_gemm as nearest_gemm

    table = np.c_[rng.uniform(-0.4, 0.4, (1500, 2)), rng.uniform(0, 0.02, 1500)]
    blob = rng.normal(0, 0.03, size=(6, 500, 3)) + np.linspace([0, 0, 0.2], [0.1, 0, 0.05], 6)[:, None]
    cases = [(table, blob), (rng.uniform(-0.3, 0.3, (800, 3)), rng.uniform(-0.3, 0.3, (3, 300, 3))),
             _ring_with_axis(rng)]  # fmt: skip
    for case, (scene, robot) in enumerate(cases):
        distance, index = nearest_gemm.nearest_points_gemm(scene, robot)
        want, want_index = _kdtree_search(scene, robot)
        assert distance.shape == index.shape == want.shape
        assert np.array_equal(distance, want)
        near = np.take_along_axis(robot, index[..., None], 1)  # (T, N, 3)
        assert np.array_equal(np.sqrt(((scene[None] - near) ** 2).sum(-1)), distance)
        if case < 2:  # no ties in continuous random clouds: the same points as the kd-tree's
            assert np.array_equal(index, want_index)
    with mock.patch.object(nearest_gemm, "UNIT_ROUNDOFF", -1.0):  # no row is ever unsure: float32's argmin
        uncertified, _ = nearest_gemm.nearest_points_gemm(*cases[2])
    assert not np.array_equal(uncertified, _kdtree_search(*cases[2])[0])


def test_nearest_robot_points_takes_gemms_for_small_robots_and_trees_beyond(rng):
    from unittest import mock

    import pointworld.geometry.neighbors as neighbors

    scene = rng.normal(size=(200, 3))
    for r in (1, 60, neighbors.GEMM_MAX_ROBOT_POINTS + 1):
        robot = rng.normal(size=(3, r, 3))
        with mock.patch.object(neighbors, "nearest_points_gemm", wraps=neighbors.nearest_points_gemm) as gemm:
            distance, index = neighbors.nearest_robot_points(scene, robot)
        assert gemm.called == (r <= neighbors.GEMM_MAX_ROBOT_POINTS)
        assert distance.dtype == np.float32 and index.shape == (3, 200)
        np.testing.assert_allclose(distance, _brute(scene, robot), rtol=1e-6)
    assert neighbors.nearest_robot_points(np.zeros((0, 3)), robot)[0].shape == (3, 0)
    assert neighbors.nearest_robot_points(scene, np.zeros((0, 5, 3)))[0].shape == (0, 200)
    far = np.array([[1e5, 0.0, 0.0]])  # beyond the float32 bound's extent: the trees answer
    with mock.patch.object(neighbors, "nearest_points_gemm") as gemm:
        np.testing.assert_allclose(neighbors.nearest_robot_points(far, robot[:, :5])[0], _brute(far, robot[:, :5]))
    assert not gemm.called


def test_gemm_search_keeps_to_float32_when_torch_matmuls_are_set_to_reduced_precision(rng):
    """Under torch.set_float32_matmul_precision("medium") torch may round float32 matmuls through bf16, which the
    certificate does not allow for: the search then multiplies with numpy, and the distances stay the kd-tree's;
    so they do inside a bf16 autocast region."""
    from unittest import mock

    import pointworld.geometry.nearest_gemm as nearest_gemm

    scene, robot = _ring_with_axis(rng)
    with mock.patch.object(torch, "mm", wraps=torch.mm) as mm:  # by default torch multiplies (its thread count)
        nearest_gemm.nearest_points_gemm(scene, robot)
    assert mm.called
    before = torch.get_float32_matmul_precision()
    try:
        torch.set_float32_matmul_precision("medium")
        assert not nearest_gemm.full_precision_torch_matmul()
        with mock.patch.object(torch, "mm", side_effect=AssertionError("torch.mm called")):
            distance, _ = nearest_gemm.nearest_points_gemm(scene, robot)
    finally:
        torch.set_float32_matmul_precision(before)
    assert nearest_gemm.full_precision_torch_matmul()
    assert np.array_equal(distance, _kdtree_search(scene, robot)[0])
    with torch.autocast("cpu", dtype=torch.bfloat16):  # where a bf16 forward computes its features
        assert torch.mm(torch.ones(2, 2), torch.ones(2, 2)).dtype == torch.bfloat16
        distance, _ = nearest_gemm.nearest_points_gemm(scene, robot)
    assert np.array_equal(distance, _kdtree_search(scene, robot)[0])


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    scale=st.sampled_from([1e-3, 0.05, 1.0, 30.0]),
    offset=st.floats(-500.0, 500.0),
    quantum=st.sampled_from([0.0, 0.01]),
)
def test_gemm_search_equals_the_kdtree_at_any_scale_and_offset(seed, scale, offset, quantum):
    """Clouds of millimetres to tens of metres, far from the origin, and snapped to a grid (exact ties): the
    certificate's margin scales with them, so the distances stay the kd-tree's to the last bit."""
    from pointworld.geometry.nearest_gemm import nearest_points_gemm

    rng = np.random.default_rng(seed)
    scene = rng.normal(0, scale, (150, 3)) + offset
    robot = rng.normal(0, scale / 4, (3, 40, 3)) + offset + scale / 2
    if quantum:
        step = quantum * scale
        scene, robot = np.round(scene / step) * step, np.round(robot / step) * step
    assert np.array_equal(nearest_points_gemm(scene, robot)[0], _kdtree_search(scene, robot)[0])


def test_matmul_distances_keep_float32_inside_a_bf16_autocast_region(rng):
    """The accelerator path's batched product would run in bf16 under autocast, where its argmin picks points
    centimetres off; it keeps to the inputs' float32 (checked on CPU autocast, which lowers baddbmm the same way)."""
    scene = torch.from_numpy(rng.uniform(-0.4, 0.4, (500, 3))).float()
    robot = torch.from_numpy(rng.normal(0, 0.03, (3, 200, 3)) + [0, 0, 0.2]).float()
    args = (scene, torch.tensor([0, 500]), robot, torch.tensor([0, 200]))
    want = nearest_robot_distance_torch(*args, method="matmul")
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = nearest_robot_distance_torch(*args, method="matmul")
    assert got.dtype == torch.float32
    assert torch.equal(got, want)
    exact = _brute(scene.double().numpy(), robot.double().numpy())
    np.testing.assert_allclose(want.numpy(), exact, rtol=1e-5, atol=1e-6)
