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
from pointworld.geometry.neighbors import nearest_robot_distance, nearest_robot_points

T = 4


def _points(rng, n=200, steps=T, r=30):
    scene = rng.uniform(-0.4, 0.4, (n, 3)).astype(np.float32)
    robot = (rng.normal(0, 0.03, (1, r, 3)) + np.linspace(0, 0.1, steps)[:, None, None]).astype(np.float32)
    return scene, robot


def test_a_miss_is_stored_and_a_hit_returns_the_same_values(tmp_path, rng):
    scene, robot = _points(rng)
    cache = DistanceCache(tmp_path / "c")
    first, nearest = cache.queries(scene, robot)
    assert first.dtype == np.float64 and first.shape == (T, 200)
    assert nearest.dtype == np.int64 and nearest.shape == (200,)
    distance, index = nearest_robot_points(scene, robot, dtype=np.float64)
    np.testing.assert_array_equal(first, distance)
    np.testing.assert_array_equal(nearest, index[0])
    assert len(list((tmp_path / "c").glob("*.npz"))) == 1
    again = DistanceCache(tmp_path / "c").queries(scene, robot)  # another process: reads the file
    np.testing.assert_array_equal(again[0], first)
    np.testing.assert_array_equal(again[1], nearest)
    assert (cache.hits, cache.misses) == (0, 1)
    # other content is another entry, never the stale one
    moved = robot.copy()
    moved[-1] += 0.01  # the last step's robot, 1 cm along every axis
    assert not np.array_equal(cache.queries(scene, moved)[0], first)
    assert len(list((tmp_path / "c").glob("*.npz"))) == 2
    assert cache.summary()["entries"] == 2 and DistanceCache(tmp_path / "none").summary()["entries"] == 0


@pytest.mark.parametrize(
    "damage", ["truncated", "wrong_shape", "not_finite", "garbage", "index_out_of_range", "no_index", "old_format"]
)
def test_a_damaged_entry_is_recomputed_and_replaced(tmp_path, rng, damage):
    scene, robot = _points(rng)
    cache = DistanceCache(tmp_path)
    good, nearest = cache.queries(scene, robot)
    (path,) = tmp_path.glob("*.npz")
    if damage == "truncated":
        path.write_bytes(path.read_bytes()[:100])
    elif damage == "wrong_shape":
        np.savez(path, distance=np.zeros((2, 2)), nearest=nearest)
    elif damage == "not_finite":
        np.savez(path, distance=np.full(good.shape, np.nan), nearest=nearest)
    elif damage == "index_out_of_range":
        np.savez(path, distance=good, nearest=np.full_like(nearest, robot.shape[1]))
    elif damage == "no_index":
        np.savez(path, distance=good)
    elif damage == "old_format":  # a v1 entry's bytes (distances alone, .npy) under the new name
        np.save(tmp_path / "old.npy", good)
        path.write_bytes((tmp_path / "old.npy").read_bytes())
    else:
        path.write_bytes(b"not a numpy file")
    fresh = DistanceCache(tmp_path)
    again = fresh.queries(scene, robot)
    np.testing.assert_array_equal(again[0], good)
    np.testing.assert_array_equal(again[1], nearest)
    assert fresh.misses == 1
    with np.load(path) as entry:  # replaced by a whole entry
        np.testing.assert_array_equal(entry["distance"], good)
        np.testing.assert_array_equal(entry["nearest"], nearest)


def test_past_the_budget_distances_are_computed_and_not_stored(tmp_path, rng):
    scene, robot = _points(rng)
    cache = DistanceCache(tmp_path / "c", max_bytes=0)
    for _ in range(2):
        np.testing.assert_array_equal(cache.queries(scene, robot)[0], nearest_robot_distance(scene, robot, np.float64))
    assert cache.misses == 2 and not list((tmp_path / "c").glob("*"))
    # room for one entry: the first is stored, the next is not
    DistanceCache(tmp_path / "size").queries(scene, robot)
    (entry,) = (tmp_path / "size").glob("*.npz")
    one = DistanceCache(tmp_path / "one", max_bytes=entry.stat().st_size + 10)
    one.queries(scene, robot)
    one.queries(scene, robot + 0.01)
    assert len(list((tmp_path / "one").glob("*.npz"))) == 1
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
        own, own_nearest = nearest_robot_points(cached.scene.points, cached.robot.positions)
        assert cached.robot_distance.dtype == np.float32
        np.testing.assert_allclose(cached.robot_distance, own, rtol=1e-6, atol=1e-7)
        np.testing.assert_array_equal(cached.robot_nearest, own_nearest[0])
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
    assert clip.robot_distance is None and clip.robot_nearest is None
    assert cache.misses == 0 and not list(tmp_path.glob("*"))
    worked = with_robot_distance(clip)
    own, own_nearest = nearest_robot_points(clip.scene.points, clip.robot.positions)
    np.testing.assert_array_equal(worked.robot_distance, own)
    np.testing.assert_array_equal(worked.robot_nearest, own_nearest[0])


def test_a_folder_that_cannot_be_written_costs_the_cache_not_the_caller(tmp_path, rng, capsys):
    scene, robot = _points(rng)
    blocker = tmp_path / "file"
    blocker.write_text("a file where the cache folder would go")
    cache = DistanceCache(blocker / "cache")
    for _ in range(2):
        np.testing.assert_array_equal(cache.queries(scene, robot)[0], nearest_robot_distance(scene, robot, np.float64))
    assert capsys.readouterr().err.count("cannot write") == 1
