"""Warm start from a checkpoint whose scene inputs are narrower; the robot-follow input feature."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from pointworld.data.collate import collate_clips
from pointworld.data.features import robot_follow_displacements
from pointworld.model.baselines import GripperFollow
from pointworld.model.pointworld import PointWorldModel
from pointworld.model.registry import model_spec
from pointworld.train.checkpoint import save_checkpoint
from pointworld.train.warm_start import warm_start
from tests.conftest import random_flow_clip
from tests.model.test_model_pointworld import fast_config


def test_robot_follow_displacements_are_the_nearest_robot_points_motion(rng):
    clips = [random_flow_clip(rng, num_points=30, num_robot=12, horizon=3) for _ in range(2)]
    for c in clips:  # every robot point moves on its own path, so a wrong nearest index shows
        c.robot.positions[1:] += rng.normal(scale=0.05, size=c.robot.positions[1:].shape).astype(np.float32)
    batch = collate_clips(clips)
    feat = robot_follow_displacements(batch).view(-1, 3, 3)  # (sum N, H, 3)
    # GripperFollow with a radius covering everything moves each point exactly with its nearest robot point.
    follow, _ = GripperFollow(radius=10.0)(batch)
    torch.testing.assert_close(feat.permute(1, 0, 2), follow - batch.scene_points[None])
    for b, c in enumerate(clips):  # and directly, for one point per clip
        s0 = int(batch.scene_offsets[b])
        j = np.linalg.norm(c.robot.positions[0] - c.scene.points[5], axis=1).argmin()
        np.testing.assert_allclose(feat[s0 + 5].numpy(), c.robot.positions[1:, j] - c.robot.positions[0, j],
                                   atol=1e-6)


def test_robot_follow_displacements_are_bit_for_bit_each_steps_difference(rng):
    clips = [random_flow_clip(rng, num_points=40, num_robot=r, horizon=4) for r in (9, 17, 5)]
    for c in clips:
        c.robot.positions[1:] += rng.normal(scale=0.05, size=c.robot.positions[1:].shape).astype(np.float32)
    batch = collate_clips(clips)
    nearest = torch.cat([torch.randint(0, len(c.robot.positions[0]), (len(c.scene.points),)) for c in clips])
    feat = robot_follow_displacements(batch, nearest)  # (sum N, 3H)
    r_off = batch.robot_offsets
    index = nearest + r_off[:-1][batch.scene_batch_index()]  # into all robot points
    robot = batch.robot_positions.to(batch.scene_points.dtype)  # (T, sum R, 3)
    expected = torch.cat([robot[t, index] - robot[0, index] for t in range(1, robot.shape[0])], dim=1)
    assert feat.shape == (len(index), 3 * (robot.shape[0] - 1))
    assert torch.equal(feat, expected)


def test_warm_start_widens_the_scene_inputs_and_keeps_the_function(rng, tmp_path):
    cfg = fast_config(horizon=3)
    torch.manual_seed(0)
    old = PointWorldModel(cfg).eval()
    with torch.no_grad():  # non-trivial statistics, so a lost copy would change the output
        old.scene_mean.normal_()
        old.scene_std.uniform_(0.5, 2.0)
        old.displacement_scale.fill_(0.02)
    path = tmp_path / "old.safetensors"
    save_checkpoint(path, old.state_dict(), None, {"step": 7, "model": model_spec("pointworld", cfg)})
    torch.manual_seed(1)
    new = PointWorldModel(dataclasses.replace(cfg, robot_follow_features=True)).eval()
    assert new.scene_embed.weight.shape[1] == old.scene_embed.weight.shape[1] + 9
    report = warm_start(new, path)
    assert sorted(report["widened"]) == ["scene_embed.weight", "scene_mean", "scene_std"]
    batch = collate_clips([random_flow_clip(rng, num_points=60, horizon=3)])
    with torch.no_grad():
        a, b = old(batch), new(batch)
    torch.testing.assert_close(a[0], b[0])
    torch.testing.assert_close(a[1], b[1])
    # a model that differs elsewhere is refused, naming the parameter
    with pytest.raises(ValueError, match="init_from"):
        warm_start(PointWorldModel(fast_config(horizon=3, enc_channels=(16, 48))), path)


def test_follow_gate_adds_the_gated_robot_motion_and_warm_starts_nearly_closed(rng, tmp_path):
    cfg = fast_config(horizon=3, robot_follow_features=True)
    torch.manual_seed(0)
    old = PointWorldModel(cfg).eval()
    path = tmp_path / "old.safetensors"
    save_checkpoint(path, old.state_dict(), None, {"step": 1, "model": model_spec("pointworld", cfg)})
    gated = PointWorldModel(dataclasses.replace(cfg, robot_follow_gate=True)).eval()
    assert warm_start(gated, path)["added"] == ["gate_head.bias", "gate_head.weight"]
    clip = random_flow_clip(rng, num_points=60, horizon=3)
    batch = collate_clips([clip])
    follow = robot_follow_displacements(batch).view(-1, 3, 3).permute(1, 0, 2)  # (H, N, 3)
    with torch.no_grad():
        base, _ = old(batch)
        start, _ = gated(batch)
        torch.testing.assert_close(start - base, torch.sigmoid(torch.tensor(-6.0)) * follow)
        gated.gate_head.bias.fill_(50.0)  # fully open: every point moves with its nearest robot point on top
        opened, _ = gated(batch)
    torch.testing.assert_close(opened - base, follow, atol=1e-6, rtol=0)


def test_gate_inputs_warm_start_keeps_the_gate_and_the_mlp_reads_raw_features(rng, tmp_path):
    cfg = fast_config(horizon=3, robot_follow_features=True, robot_follow_gate=True)
    torch.manual_seed(0)
    old = PointWorldModel(cfg).eval()
    with torch.no_grad():
        old.gate_head.bias.fill_(0.1)  # a partly open gate, as a trained one
    path = tmp_path / "old.safetensors"
    save_checkpoint(path, old.state_dict(), None, {"step": 1, "model": model_spec("pointworld", cfg)})
    new = PointWorldModel(dataclasses.replace(cfg, robot_follow_gate_inputs=True)).eval()
    assert warm_start(new, path)["added"] == sorted(f"gate_mlp.{i}.{p}" for i in (0, 2) for p in ("bias", "weight"))
    batch = collate_clips([random_flow_clip(rng, num_points=60, horizon=3)])
    with torch.no_grad():
        torch.testing.assert_close(old(batch)[0], new(batch)[0])  # zero output layer: the same function
        new.gate_mlp[2].bias.fill_(10.0)  # the MLP alone can open the gate
        opened, _ = new(batch)
        follow = robot_follow_displacements(batch).view(-1, 3, 3).permute(1, 0, 2)
        base_open = old(batch)[0] + (1 - torch.sigmoid(torch.tensor(10.0 * 0.1))) * follow
    torch.testing.assert_close(opened, base_open, atol=1e-5, rtol=0)
    new.train()
    new(batch)
    logit, follow_aux = new.gate_aux["follow_logit"], new.gate_aux["follow"]  # what the training loss reads
    assert logit.shape == (3, 60) and follow_aux.shape == (3, 60, 3)
    with pytest.raises(ValueError, match="robot_follow_gate"):
        PointWorldModel(dataclasses.replace(cfg, robot_follow_gate=False, robot_follow_gate_inputs=True))


def test_motion_gate_warm_starts_open_and_closed_zeroes_the_head(rng, tmp_path):
    cfg = fast_config(horizon=3, robot_follow_features=True, robot_follow_gate=True)
    torch.manual_seed(0)
    old = PointWorldModel(cfg).eval()
    path = tmp_path / "old.safetensors"
    save_checkpoint(path, old.state_dict(), None, {"step": 1, "model": model_spec("pointworld", cfg)})
    new = PointWorldModel(dataclasses.replace(cfg, motion_gate=True)).eval()
    added = warm_start(new, path)["added"]
    modules = ("motion_head", "motion_mlp.0", "motion_mlp.2")
    assert added == sorted(f"{m}.{p}" for m in modules for p in ("bias", "weight"))
    batch = collate_clips([random_flow_clip(rng, num_points=60, horizon=3)])
    follow = robot_follow_displacements(batch).view(-1, 3, 3).permute(1, 0, 2)
    with torch.no_grad():
        base, start = old(batch)[0], new(batch)[0]
        gated_follow = torch.sigmoid(torch.tensor(-6.0)) * follow
        head = base - batch.scene_points[None] - gated_follow  # the head's own displacement
        open_share = torch.sigmoid(torch.tensor(6.0))
        torch.testing.assert_close(start - batch.scene_points[None] - gated_follow, open_share * head)
        new.motion_head.bias.fill_(-50.0)  # closed: only the (gated) follow motion remains
        closed = new(batch)[0]
    torch.testing.assert_close(closed - batch.scene_points[None], gated_follow, atol=1e-6, rtol=0)


def test_follow_mixture_blends_head_and_robot_motion_by_the_gate(rng, tmp_path):
    cfg = fast_config(horizon=3, robot_follow_features=True, robot_follow_gate=True)
    torch.manual_seed(0)
    summed = PointWorldModel(cfg).eval()
    path = tmp_path / "sum.safetensors"
    save_checkpoint(path, summed.state_dict(), None, {"step": 1, "model": model_spec("pointworld", cfg)})
    mixed = PointWorldModel(dataclasses.replace(cfg, robot_follow_mixture=True)).eval()
    assert warm_start(mixed, path)["added"] == []  # the same parameters, another way of combining them
    batch = collate_clips([random_flow_clip(rng, num_points=60, horizon=3)])
    x0 = batch.scene_points[None]
    follow = robot_follow_displacements(batch).view(-1, 3, 3).permute(1, 0, 2)  # (H, N, 3)
    with torch.no_grad():
        for model in (summed, mixed):
            model.gate_head.bias.fill_(0.03)  # g = sigmoid(10 x 0.03) = 0.574 everywhere
        g = torch.sigmoid(torch.tensor(0.3))
        head = summed(batch)[0] - x0 - g * follow  # the head's own displacement
        torch.testing.assert_close(mixed(batch)[0] - x0, g * follow + (1 - g) * head, atol=1e-6, rtol=1e-5)
        mixed.gate_head.bias.fill_(50.0)  # fully open: exactly the nearest robot point's motion, no head
        torch.testing.assert_close(mixed(batch)[0] - x0, follow, atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="robot_follow_gate"):
        PointWorldModel(dataclasses.replace(cfg, robot_follow_gate=False, robot_follow_mixture=True))
