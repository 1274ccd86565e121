"""Robot-token pooling (ModelConfig.robot_token_cell): the means it computes, and what it keeps of the model."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from tests.conftest import random_flow_clip
from tests.model.test_model_pointworld import fast_config, model

from pointworld.data.collate import collate_clips
from pointworld.model.robot_tokens import pool_robot_tokens


def test_pooling_averages_the_points_of_each_clip_step_and_cell():
    # positions (first 3 channels) and one more channel; cells of 0.1 m from each clip's corner at the origin
    features = torch.tensor([
        [0.01, 0.01, 0.01, 1.0],  # clip 0, step 0, cell (0, 0, 0)
        [0.09, 0.05, 0.02, 3.0],  # same clip, step and cell: pooled with the first
        [0.02, 0.02, 0.02, 5.0],  # same cell, step 1: its own token
        [0.15, 0.01, 0.01, 7.0],  # clip 0, step 0, cell (1, 0, 0)
        [0.01, 0.01, 0.01, 9.0],  # clip 1: its own token although it shares the position of the first
    ], dtype=torch.float64)  # fmt: skip
    clip = torch.tensor([0, 0, 0, 0, 1])
    step = torch.tensor([0, 0, 1, 0, 0])
    low = torch.zeros(2, 3, dtype=torch.float64)
    pooled, token_clip, token_step = pool_robot_tokens(features, clip, step, low, 0.1)
    # sorted by (clip, step, cell)
    expected = torch.tensor([
        [0.05, 0.03, 0.015, 2.0],
        [0.15, 0.01, 0.01, 7.0],
        [0.02, 0.02, 0.02, 5.0],
        [0.01, 0.01, 0.01, 9.0],
    ], dtype=torch.float64)  # fmt: skip
    torch.testing.assert_close(pooled, expected)
    assert token_clip.tolist() == [0, 0, 0, 1]
    assert token_step.tolist() == [0, 0, 1, 0]


def test_cells_move_with_the_clip():
    rng = np.random.default_rng(3)
    features = torch.from_numpy(rng.uniform(0, 0.2, (200, 5)))
    clip, step = torch.zeros(200, dtype=torch.long), torch.from_numpy(rng.integers(0, 3, 200))
    low = features[:, :3].amin(0, keepdim=True)
    shift = torch.tensor([1.234, -0.567, 0.891], dtype=torch.float64)
    moved = features.clone()
    moved[:, :3] += shift
    a = pool_robot_tokens(features, clip, step, low, 0.03)
    b = pool_robot_tokens(moved, clip, step, low + shift, 0.03)
    assert a[0].shape == b[0].shape and a[0].shape[0] < 200
    torch.testing.assert_close(b[0][:, :3] - shift, a[0][:, :3])
    torch.testing.assert_close(b[0][:, 3:], a[0][:, 3:])


def test_cells_too_many_for_one_int64_key_still_pool():
    # 5 km at 1 mm cells: ~1.25e20 cells in the box, beyond a linear int64 key, so the rows themselves are sorted
    features = torch.tensor([[0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0004, 3.0], [5000.0, 5000.0, 5000.0, 7.0]],
                            dtype=torch.float64)  # fmt: skip
    zeros = torch.zeros(3, dtype=torch.long)
    pooled, _, _ = pool_robot_tokens(features, zeros, zeros, torch.zeros(1, 3, dtype=torch.float64), 0.001)
    torch.testing.assert_close(pooled[:, 3], torch.tensor([2.0, 7.0], dtype=torch.float64))


def test_no_robot_points_pool_to_no_tokens():
    empty = torch.zeros(0, dtype=torch.long)
    pooled, token_clip, token_step = pool_robot_tokens(torch.zeros(0, 17), empty, empty, torch.zeros(1, 3), 0.03)
    assert pooled.shape == (0, 17) and token_clip.numel() == 0 and token_step.numel() == 0


def test_a_bad_cell_is_refused():
    with pytest.raises(ValueError, match="robot token cell"):
        pool_robot_tokens(torch.zeros(2, 4), torch.zeros(2, dtype=torch.long), torch.zeros(2, dtype=torch.long),
                          torch.zeros(1, 3), 0.0)  # fmt: skip


def _duplicated_robot(clip):
    """The same clip with every robot point listed twice."""
    r = clip.robot
    robot = dataclasses.replace(r, positions=np.concatenate([r.positions] * 2, 1),
                                normals=np.concatenate([r.normals] * 2, 1),
                                gripper_index=np.concatenate([r.gripper_index] * 2))  # fmt: skip
    return dataclasses.replace(clip, robot=robot)


def test_pooling_at_a_tiny_cell_keeps_the_model_and_drops_repeated_points(rng):
    """Points of distinct positions stay one token each, so the output is the unpooled model's; a repeated robot
    point is one token, so listing every robot point twice changes nothing (it does without pooling)."""
    clips = [random_flow_clip(rng, num_points=150, num_robot=25), random_flow_clip(rng, num_points=90, num_robot=12)]
    plain = model()
    pooled = model(fast_config(robot_token_cell=1e-5))
    pooled.load_state_dict(plain.state_dict())
    batch, doubled = collate_clips(clips), collate_clips([_duplicated_robot(c) for c in clips])
    with torch.no_grad():
        reference = plain(batch)[0]
        torch.testing.assert_close(pooled(batch)[0], reference, rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(pooled(doubled)[0], reference, rtol=1e-4, atol=1e-5)
        assert (plain(doubled)[0] - reference).abs().max() > 1e-4


def test_pooling_cuts_the_backbone_tokens(rng):
    clip = random_flow_clip(rng, num_points=100, num_robot=60)
    m = model(fast_config(robot_token_cell=0.05))
    batch = collate_clips([clip])
    from pointworld.data.features import robot_features

    tokens, token_clip, token_step = m.robot_tokens(batch, robot_features(batch))
    T, r = batch.robot_positions.shape[:2]
    assert tokens.shape[0] < T * r
    # every step keeps at least one token, and a token's position is a mean of that step's robot points
    assert sorted(set(token_step.tolist())) == list(range(T))
    for t in range(T):
        pts = batch.robot_positions[t]
        assert bool((tokens[token_step == t, :3] >= pts.amin(0) - 1e-6).all())
        assert bool((tokens[token_step == t, :3] <= pts.amax(0) + 1e-6).all())
    assert token_clip.unique().tolist() == [0]
