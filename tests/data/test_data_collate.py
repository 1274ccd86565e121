"""Packing clips: every array lands at its offset, unchanged."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tests.conftest import random_flow_clip

from pointworld.data.collate import collate_clips


def test_collate_packs_each_clip_at_its_offset(rng):
    clips = [random_flow_clip(rng, num_points=n, num_robot=r) for n, r in [(30, 5), (70, 9), (1, 3)]]
    batch = collate_clips(clips)
    assert batch.batch_size == 3 and batch.horizon == 10
    assert batch.scene_offsets.tolist() == [0, 30, 100, 101]
    assert batch.robot_offsets.tolist() == [0, 5, 14, 17]
    for b, clip in enumerate(clips):
        s = slice(int(batch.scene_offsets[b]), int(batch.scene_offsets[b + 1]))
        r = slice(int(batch.robot_offsets[b]), int(batch.robot_offsets[b + 1]))
        np.testing.assert_array_equal(batch.scene_points[s].numpy(), clip.scene.points)
        np.testing.assert_array_equal(batch.future_positions[:, s].numpy(), clip.future_positions)
        np.testing.assert_array_equal(batch.visibility[:, s].numpy(), clip.visibility)
        np.testing.assert_array_equal(batch.robot_positions[:, r].numpy(), clip.robot.positions)
        np.testing.assert_allclose(batch.gripper_openness[b].numpy(), clip.robot.gripper_openness[:, 0])
    assert batch.scene_batch_index().tolist() == [0] * 30 + [1] * 70 + [2]
    assert batch.is_sim.dtype == torch.bool and batch.is_sim.all()


def test_collate_per_point_openness_follows_gripper_index(rng):
    clip = random_flow_clip(rng, num_robot=4)
    T = clip.robot.num_frames
    clip.robot.gripper_openness = np.stack([np.zeros(T), np.ones(T)], axis=1).astype(np.float32)
    clip.robot.gripper_index = np.array([0, 1, 1, 0])
    batch = collate_clips([clip])
    assert batch.robot_openness[:, 1].eq(1).all() and batch.robot_openness[:, 0].eq(0).all()
    assert batch.gripper_openness[0].eq(0.5).all()


def test_collate_rejects_mixed_horizons(rng):
    with pytest.raises(ValueError, match="different frame counts"):
        collate_clips([random_flow_clip(rng, horizon=10), random_flow_clip(rng, horizon=5)])


def test_collate_without_ground_truth(rng):
    clip = random_flow_clip(rng)
    clip.future_positions = None
    clip.visibility = None
    batch = collate_clips([clip])
    assert batch.future_positions is None and batch.visibility is None
