"""Table 2 features: documented layout, checked channel by channel against hand computations."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from tests.conftest import random_flow_clip

from pointworld.data.collate import collate_clips
from pointworld.data.features import (
    DT,
    ROBOT_FEATURE_DIM,
    ROBOT_FEATURE_LAYOUT,
    SCENE_FEATURE_DIM,
    robot_features,
    robot_follow_displacements,
    robot_queries,
    scene_feature_layout,
    scene_features,
    with_robot_distance,
)
from pointworld.types import RobotFlows


def _batch(rng, horizon=5):
    clips = [
        random_flow_clip(rng, num_points=n, num_robot=r, horizon=horizon) for n, r in [(60, 20), (35, 9)]
    ]
    clips[1].robot.positions += np.float32(2.0)  # far from clip 0: cross-clip matches would show
    clips[1].robot.gripper_openness[:] = np.float32(0.25)
    return clips, collate_clips(clips)


def test_scene_feature_layout(rng):
    clips, batch = _batch(rng)
    T = batch.num_frames
    f = scene_features(batch)
    assert f.shape == (95, SCENE_FEATURE_DIM(T)) and SCENE_FEATURE_DIM(T) == 9 + 2 * T
    lay = scene_feature_layout(T)
    start = 0
    for clip in clips:
        n = clip.scene.num_points
        rows = f[start : start + n].numpy()
        np.testing.assert_allclose(rows[:, lay["position"]], clip.scene.points)
        np.testing.assert_allclose(rows[:, lay["color"]], clip.scene.colors)
        np.testing.assert_allclose(rows[:, lay["normal"]], clip.scene.normals)
        openness = clip.robot.gripper_openness.mean(1)  # (T,)
        np.testing.assert_allclose(rows[:, lay["gripper_openness"]], np.broadcast_to(openness, (n, T)))
        brute = np.linalg.norm(clip.scene.points[:, None, None] - clip.robot.positions[None], axis=-1).min(
            -1
        )  # (N, T)
        np.testing.assert_allclose(rows[:, lay["robot_distance"]], brute, rtol=1e-5, atol=1e-6)
        start += n


def test_distances_precomputed_per_clip_give_the_same_features(rng):
    """A data worker's with_robot_distance: the packed batch carries the distances and scene_features reads them,
    bit for bit what it computes itself; a batch where one clip lacks them computes them all."""
    clips, batch = _batch(rng)
    prepared = [with_robot_distance(c) for c in clips]
    assert prepared[0].robot_distance.shape == (batch.num_frames, 60)
    packed = collate_clips(prepared)
    assert packed.robot_distance.shape == (batch.num_frames, 95)
    assert torch.equal(scene_features(packed), scene_features(batch))
    assert packed.robot_nearest.shape == (95,) and packed.robot_nearest.dtype == torch.int64
    assert torch.equal(packed.robot_nearest[60:], torch.from_numpy(prepared[1].robot_nearest))  # each clip's own
    assert collate_clips([prepared[0], clips[1]]).robot_distance is None
    assert collate_clips([prepared[0], clips[1]]).robot_nearest is None
    lacking = dataclasses.replace(prepared[1], robot_nearest=None)  # distances without indices: the model queries
    assert collate_clips([prepared[0], lacking]).robot_nearest is None
    packed.robot_distance = packed.robot_distance + 1.0  # it is what the features read
    lay = scene_feature_layout(batch.num_frames)
    torch.testing.assert_close(scene_features(packed)[:, lay["robot_distance"]],
                               scene_features(batch)[:, lay["robot_distance"]] + 1.0)


def test_candidates_of_one_scene_share_their_step_0_queries(rng, monkeypatch):
    """A planner's batch: clips with one scene and one robot start, different robot motions after it. Each clip's
    scene features and robot-follow displacements are bit for bit those of the clip packed alone, and only the first
    clip of a run of such clips queries step 0; a clip with another scene, or another start, queries it again.
    robot_queries gives the follow indices from the distances' own queries: none is queried twice."""
    import pointworld.data.features as features
    import pointworld.geometry.neighbors as neighbors

    base = random_flow_clip(rng, num_points=70, num_robot=15, horizon=4)
    clips = [base]
    for shift in (0.01, 0.02):  # same start, robot moving another way after it
        moved = base.robot.positions.copy()
        moved[1:] += np.float32(shift) * np.arange(1, 5, dtype=np.float32)[:, None, None]
        clips.append(dataclasses.replace(base, robot=dataclasses.replace(base.robot, positions=moved)))
    other_scene = dataclasses.replace(base, scene=dataclasses.replace(base.scene, points=base.scene.points + 0.01))
    other_start = base.robot.positions.copy()
    other_start[0] += np.float32(0.003)
    clips += [other_scene, dataclasses.replace(base, robot=dataclasses.replace(base.robot, positions=other_start))]

    steps, follow_queries = [], []
    points, nearest_index = neighbors.nearest_robot_points, features.nearest_robot_index
    monkeypatch.setattr(neighbors, "nearest_robot_points", lambda s, r, *a: steps.append(len(r)) or points(s, r, *a))
    monkeypatch.setattr(features, "nearest_robot_index", lambda q, r: follow_queries.append(1) or nearest_index(q, r))
    batch = collate_clips(clips)
    queried, nearest = robot_queries(batch)  # the model's way: step 0's queries give the follow indices too
    got_features, got_follow = scene_features(queried), robot_follow_displacements(queried, nearest)
    assert steps == [5, 4, 4, 5, 5] and not follow_queries
    assert torch.equal(scene_features(batch), got_features)  # computed by scene_features itself: the same sharing
    assert steps == [5, 4, 4, 5, 5] * 2
    precomputed = collate_clips([with_robot_distance(c) for c in clips])  # a data worker's: nothing to query
    del steps[:]
    same, worker_nearest = robot_queries(precomputed)
    assert same is precomputed and torch.equal(worker_nearest, nearest) and not steps
    assert torch.equal(robot_follow_displacements(same, worker_nearest), got_follow) and not follow_queries

    for b, clip in enumerate(clips):
        alone = collate_clips([clip])
        rows = slice(70 * b, 70 * (b + 1))
        assert torch.equal(got_features[rows], scene_features(alone))
        assert torch.equal(got_follow[rows], robot_follow_displacements(alone))


def test_a_window_of_a_clip_drops_its_precomputed_distances(rng):
    from pointworld.model.rollout import window_batch

    clips, _ = _batch(rng)
    packed = collate_clips([with_robot_distance(c) for c in clips])
    window = window_batch(packed, 2, packed.scene_points + 0.01, 3)  # other points, other frames
    assert window.robot_distance is None and window.robot_nearest is None


def test_a_clip_refuses_distances_of_the_wrong_shape(rng):
    import dataclasses

    import pytest

    clip = random_flow_clip(rng, num_points=10, num_robot=4, horizon=3)
    with pytest.raises(ValueError, match="robot_distance"):
        dataclasses.replace(clip, robot_distance=np.zeros((3, 10), np.float32))  # T is 4
    distance = np.zeros((4, 10), np.float32)
    with pytest.raises(ValueError, match="robot_nearest: given without robot_distance"):
        dataclasses.replace(clip, robot_nearest=np.zeros(10, np.int64))
    with pytest.raises(ValueError, match="robot_nearest: expected shape"):
        dataclasses.replace(clip, robot_distance=distance, robot_nearest=np.zeros(9, np.int64))
    with pytest.raises(ValueError, match=r"robot_nearest: indices must lie in \[0, 4\)"):
        dataclasses.replace(clip, robot_distance=distance, robot_nearest=np.full(10, 4, np.int64))


def test_robot_feature_layout(rng):
    clips, batch = _batch(rng)
    f = robot_features(batch)
    T = batch.num_frames
    assert f.shape == (T, 29, ROBOT_FEATURE_DIM) and ROBOT_FEATURE_DIM == 17
    L = ROBOT_FEATURE_LAYOUT
    np.testing.assert_allclose(f[..., L["position"]], batch.robot_positions)
    np.testing.assert_array_equal(f[..., L["color"]], torch.tensor([1.0, 0.0, 1.0]).expand(T, 29, 3))
    np.testing.assert_allclose(f[..., L["normal"]], batch.robot_normals)
    np.testing.assert_allclose(f[:, 20:, 9].numpy(), 0.25)  # clip 1's gripper, every point and step
    np.testing.assert_allclose(
        f[:, :20, 9].numpy(), np.broadcast_to(clips[0].robot.gripper_openness, (T, 20))
    )
    np.testing.assert_allclose(f[:, 0, 16].numpy(), np.arange(T) / (T - 1))


def _robot_batch(positions: np.ndarray, rng):
    clip = random_flow_clip(rng, num_points=10, num_robot=positions.shape[1], horizon=positions.shape[0] - 1)
    clip.robot = RobotFlows(
        positions=positions.astype(np.float32),
        normals=clip.robot.normals,
        gripper_openness=clip.robot.gripper_openness,
        gripper_index=clip.robot.gripper_index,
    )
    return collate_clips([clip])


def test_static_robot_has_zero_velocity_and_acceleration(rng):
    pos = np.broadcast_to(rng.normal(size=(1, 7, 3)), (11, 7, 3))
    f = robot_features(_robot_batch(pos, rng))
    assert torch.all(f[..., 10:16] == 0)


def test_constant_velocity_robot(rng):
    T, v = 11, np.array([0.3, -0.1, 0.05])
    pos = rng.normal(size=(1, 5, 3)) + np.arange(T)[:, None, None] * DT * v
    f = robot_features(_robot_batch(pos, rng)).double()
    vel, acc = f[..., 10:13].numpy(), f[..., 13:16].numpy()
    np.testing.assert_allclose(vel[1:-1], np.broadcast_to(v, (T - 2, 5, 3)), atol=1e-4)
    assert np.all(vel[[0, -1]] == 0)  # at rest at the window edges
    # the boundary zeros make the acceleration jump next to the ends: a_1 = (v - 0) / (2 dt)
    np.testing.assert_allclose(acc[1], np.broadcast_to(v / (2 * DT), (5, 3)), atol=1e-3)
    np.testing.assert_allclose(acc[-2], np.broadcast_to(-v / (2 * DT), (5, 3)), atol=1e-3)
    np.testing.assert_allclose(acc[2:-2], 0, atol=1e-3)
    assert np.all(acc[[0, -1]] == 0)
