"""The robot-distance cache: content-addressed entries, damaged files, the budget, and the pipeline's use of it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from tests.conftest import random_raw_clip, sliding_robot_flows

from pointworld.config import PreprocessConfig
from pointworld.data.distance_cache import DistanceCache
from pointworld.data.features import with_robot_distance
from pointworld.data.pipeline import build_flow_clip
from pointworld.geometry.neighbors import nearest_robot_distance

T = 4


def _points(rng, n=200, steps=T, r=30):
    scene = rng.uniform(-0.4, 0.4, (n, 3)).astype(np.float32)
    robot = (rng.normal(0, 0.03, (1, r, 3)) + np.linspace(0, 0.1, steps)[:, None, None]).astype(np.float32)
    return scene, robot


def test_a_miss_is_stored_and_a_hit_returns_the_same_values(tmp_path, rng):
    scene, robot = _points(rng)
    cache = DistanceCache(tmp_path / "c")
    first = cache.distances(scene, robot)
    assert first.dtype == np.float64 and first.shape == (T, 200)
    np.testing.assert_array_equal(first, nearest_robot_distance(scene, robot, dtype=np.float64))
    assert len(list((tmp_path / "c").glob("*.npy"))) == 1
    again = DistanceCache(tmp_path / "c").distances(scene, robot)  # another process: reads the file
    np.testing.assert_array_equal(again, first)
    assert (cache.hits, cache.misses) == (0, 1)
    # other content is another entry, never the stale one
    moved = robot.copy()
    moved[-1] += 0.01  # the last step's robot, 1 cm along every axis
    assert not np.array_equal(cache.distances(scene, moved), first)
    assert len(list((tmp_path / "c").glob("*.npy"))) == 2
    assert cache.summary()["entries"] == 2 and DistanceCache(tmp_path / "none").summary()["entries"] == 0


@pytest.mark.parametrize("damage", ["truncated", "wrong_shape", "not_finite", "garbage"])
def test_a_damaged_entry_is_recomputed_and_replaced(tmp_path, rng, damage):
    scene, robot = _points(rng)
    cache = DistanceCache(tmp_path)
    good = cache.distances(scene, robot)
    (path,) = tmp_path.glob("*.npy")
    if damage == "truncated":
        path.write_bytes(path.read_bytes()[:100])
    elif damage == "wrong_shape":
        np.save(path, np.zeros((2, 2)))
    elif damage == "not_finite":
        np.save(path, np.full(good.shape, np.nan))
    else:
        path.write_bytes(b"not a numpy file")
    fresh = DistanceCache(tmp_path)
    np.testing.assert_array_equal(fresh.distances(scene, robot), good)
    assert fresh.misses == 1
    np.testing.assert_array_equal(np.load(path), good)  # replaced by a whole entry


def test_past_the_budget_distances_are_computed_and_not_stored(tmp_path, rng):
    scene, robot = _points(rng)
    cache = DistanceCache(tmp_path / "c", max_bytes=0)
    for _ in range(2):
        np.testing.assert_array_equal(cache.distances(scene, robot), nearest_robot_distance(scene, robot, np.float64))
    assert cache.misses == 2 and not list((tmp_path / "c").glob("*"))
    # room for one entry (an entry is its array plus a 128-byte header): the first is stored, the next is not
    one = DistanceCache(tmp_path / "one", max_bytes=T * 200 * 8 + 128 + 10)
    one.distances(scene, robot)
    one.distances(scene, robot + 0.01)
    assert len(list((tmp_path / "one").glob("*.npy"))) == 1
    with pytest.raises(ValueError, match="max_bytes"):
        DistanceCache(tmp_path, max_bytes=-1)


def _robot(rng, r=30):
    return sliding_robot_flows(rng, T, r)


def _arrays(clip):
    s, r = clip.scene, clip.robot
    return [s.points, s.colors, s.normals, s.source_points, r.positions, r.normals, clip.future_positions]


def _gen(seed):
    return None if seed is None else np.random.default_rng(seed)


def test_the_pipeline_reads_one_entry_for_every_augmentation_of_a_clip(tmp_path, rng):
    """Distances through the cache equal the clip's own (its scaled, rotated, reflected, cropped points) to float
    rounding, for every augmentation and without one; and the cache changes nothing else of the clip."""
    raw = random_raw_clip(rng, "c0", frames=T, points=300)
    robot = _robot(rng)
    cfg = PreprocessConfig(voxel_size=0.01, max_scene_points=250, max_robot_points=30, image_size=(9, 6))
    cache = DistanceCache(tmp_path)
    scales = set()
    for seed in [None, 0, 1, 2, 3]:
        cached = build_flow_clip(raw, cfg, _gen(seed), robot_flows=robot, distance_cache=cache)
        plain = build_flow_clip(raw, cfg, _gen(seed), robot_flows=robot)
        assert plain.robot_distance is None
        for a, b in zip(_arrays(cached), _arrays(plain)):
            assert a.tobytes() == b.tobytes()
        own = nearest_robot_distance(cached.scene.points, cached.robot.positions)
        assert cached.robot_distance.dtype == np.float32
        np.testing.assert_allclose(cached.robot_distance, own, rtol=1e-6, atol=1e-7)
        assert with_robot_distance(cached) is cached  # a worker does not compute them again
        if seed is not None:
            scales.add(cached.metadata["preprocess"]["augmentation"]["scale"])
    assert len(scales) == 4 and 1.0 not in scales  # the scale factor was exercised
    assert (cache.misses, cache.hits) == (1, 4)


def test_subsampled_robot_points_bypass_the_cache(tmp_path, rng):
    raw = random_raw_clip(rng, "c0", frames=T, points=100)
    cfg = dataclasses.replace(PreprocessConfig(image_size=(9, 6)), max_robot_points=10)
    cache = DistanceCache(tmp_path)
    clip = build_flow_clip(raw, cfg, np.random.default_rng(0), robot_flows=_robot(rng), distance_cache=cache)
    assert clip.robot_distance is None and cache.misses == 0 and not list(tmp_path.glob("*"))
    assert with_robot_distance(clip).robot_distance is not None


def test_a_folder_that_cannot_be_written_costs_the_cache_not_the_caller(tmp_path, rng, capsys):
    scene, robot = _points(rng)
    blocker = tmp_path / "file"
    blocker.write_text("a file where the cache folder would go")
    cache = DistanceCache(blocker / "cache")
    for _ in range(2):
        np.testing.assert_array_equal(cache.distances(scene, robot), nearest_robot_distance(scene, robot, np.float64))
    assert capsys.readouterr().err.count("cannot write") == 1
