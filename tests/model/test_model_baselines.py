"""Baselines: zero_motion's error is the displacement, gripper_follow carries attached points, GBND is sane."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from tests.conftest import random_flow_clip

from pointworld.config import GBNDConfig, LossConfig
from pointworld.data.collate import collate_clips
from pointworld.model.baselines import GBND, GripperFollow, ZeroMotion, nearest_neighbours
from pointworld.train.loss import pointworld_loss


def test_zero_motion_error_is_displacement_norm(rng):
    batch = collate_clips([random_flow_clip(rng, num_points=30, horizon=4) for _ in range(2)])
    positions, log_var = ZeroMotion()(batch)
    assert positions.shape == batch.future_positions.shape and log_var.shape == positions.shape[:2]
    error = (positions - batch.future_positions).norm(dim=-1)
    displacement = (batch.future_positions - batch.scene_points[None]).norm(dim=-1)
    assert torch.equal(error, displacement)
    assert list(ZeroMotion().parameters()) == []


def test_gripper_follow_moves_attached_point_with_gripper(rng):
    clip = random_flow_clip(rng, num_points=3, num_robot=6, horizon=5)
    robot0 = clip.robot.positions[0]
    points = np.stack([robot0[2] + [0.01, 0, 0], robot0[4] + [0, 0.005, 0], [5.0, 5.0, 5.0]]).astype(np.float32)
    clip = dataclasses.replace(
        clip,
        scene=dataclasses.replace(clip.scene, points=points),
        future_positions=np.repeat(points[None], 5, axis=0),
    )
    batch = collate_clips([random_flow_clip(rng, num_points=7, horizon=5), clip])
    positions, _ = GripperFollow(radius=0.03)(batch)
    ours = positions[:, 7:]
    robot = torch.from_numpy(clip.robot.positions)
    # The attached point copies the displacement of its nearest robot point exactly.
    nearest0 = int(torch.cdist(torch.from_numpy(points[:1]), robot[0]).argmin())
    expected = torch.from_numpy(points[0]) + robot[1:, nearest0] - robot[0, nearest0]
    torch.testing.assert_close(ours[:, 0], expected)
    assert (ours[-1, 1] - torch.from_numpy(points[1])).norm() > 0.2  # swept 0.3 m along x
    torch.testing.assert_close(ours[:, 2], torch.from_numpy(points[2]).expand(5, 3))  # far point stays


def test_gbnd_packed_batch_equals_each_clip_alone(rng):
    torch.manual_seed(0)
    model = GBND(GBNDConfig(hidden=16, rounds=2, horizon=3)).eval()
    clips = [random_flow_clip(rng, num_points=n, num_robot=20, horizon=3) for n in (25, 40)]
    pos, s = model(collate_clips(clips))
    assert pos.shape == (3, 65, 3) and s.shape == (3, 65)
    pos0, s0 = model(collate_clips(clips[:1]))
    pos1, s1 = model(collate_clips(clips[1:]))
    torch.testing.assert_close(pos, torch.cat([pos0, pos1], 1), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(s, torch.cat([s0, s1], 1), atol=1e-5, rtol=1e-5)


def test_gbnd_every_parameter_gets_gradient_and_loss_falls(rng):
    torch.manual_seed(0)
    model = GBND(GBNDConfig(hidden=16, rounds=2, horizon=3))
    batch = collate_clips([random_flow_clip(rng, num_points=40, num_robot=20, horizon=3, domain="real")])
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for step in range(25):
        loss, _ = pointworld_loss(*model(batch), batch, LossConfig())
        opt.zero_grad()
        loss.backward()
        if step == 0:
            assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.parameters())
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.7 * losses[0]


def test_gbnd_rejects_wrong_horizon(rng):
    batch = collate_clips([random_flow_clip(rng, num_points=10, horizon=2)])
    with pytest.raises(ValueError, match="horizon"):
        GBND(GBNDConfig(horizon=3))(batch)


def _brute_force_sets(query, ref, k, exclude_self):
    d = np.linalg.norm(query[:, None].astype(np.float64) - ref[None].astype(np.float64), axis=-1)
    if exclude_self:
        np.fill_diagonal(d, np.inf)
    return np.sort(d, 1)[:, :k]  # the k nearest distances (the sets may differ only between equal distances)


@pytest.mark.parametrize("exclude_self", [False, True])
def test_nearest_neighbours_are_the_k_nearest_on_cpu_kdtree(rng, exclude_self):
    ref = rng.uniform(-0.2, 0.2, size=(300, 3)).astype(np.float32)
    ref[10:20] = ref[0]  # duplicates: the point itself may tie with ten others at distance 0
    query = ref if exclude_self else rng.uniform(-0.2, 0.2, size=(120, 3)).astype(np.float32)
    got = nearest_neighbours(torch.from_numpy(query), torch.from_numpy(ref), 8, exclude_self).numpy()
    assert got.shape == (len(query), 8) and got.dtype == np.int64
    assert all(len(set(row)) == 8 for row in got)
    if exclude_self:
        assert not (got == np.arange(len(query))[:, None]).any()
    dist = np.linalg.norm(query[:, None].astype(np.float64) - ref[got].astype(np.float64), axis=-1)
    np.testing.assert_allclose(np.sort(dist, 1), _brute_force_sets(query, ref, 8, exclude_self), atol=1e-12)
    # fewer usable reference points than k: all of them
    few = nearest_neighbours(torch.from_numpy(query[:5]), torch.from_numpy(ref[:4]), 8, exclude_self=False)
    assert few.shape == (5, 4) and (np.sort(few.numpy(), 1) == np.arange(4)).all()
    one = torch.from_numpy(ref[:1])
    assert nearest_neighbours(one, one, 8, exclude_self=True).shape == (1, 0)
