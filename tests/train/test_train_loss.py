"""The training loss: hand-computed value, visibility masking, simulation constant-variance rule."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from pointworld.config import LossConfig
from pointworld.data.collate import collate_clips
from pointworld.train.loss import movement_weights, pointworld_loss
from tests.conftest import random_flow_clip


def _two_point_clip(rng, future, visibility, domain="real", depth_valid=(True, True)):
    clip = random_flow_clip(rng, num_points=2, num_robot=4, horizon=1, domain=domain)
    scene = dataclasses.replace(
        clip.scene,
        points=np.array([[0, 0, 0], [1, 0, 0]], np.float32),
        depth_valid=np.array(depth_valid),
    )
    return dataclasses.replace(
        clip, scene=scene, future_positions=np.asarray(future, np.float32)[None], visibility=np.array([visibility])
    )


def _sigmoid(x):
    return 1 / (1 + math.exp(-x))


def test_loss_equals_hand_computed_value(rng):
    cfg = LossConfig()
    clip = _two_point_clip(rng, [[0.03, 0, 0], [1.0, 0.002, 0]], [True, True])
    batch = collate_clips([clip])
    pred = torch.tensor([[[0.10, 0, 0], [1.0, 0.0, 0]]])
    s = torch.tensor([[0.5, -0.3]])
    loss, parts = pointworld_loss(pred, s, batch, cfg)

    # residuals / 1 cm: point 0 → 7 (beyond δ = 5, linear part), point 1 → 0.2 (quadratic part).
    rho = [5.0 * (7.0 - 2.5), 0.5 * 0.2**2]
    m = [_sigmoid(100 * (0.03 - 0.01)), _sigmoid(100 * (0.002 - 0.01))]
    w = [mi / sum(m) for mi in m]
    expected = sum(wi * (ri * math.exp(-si) + si) for wi, ri, si in zip(w, rho, [0.5, -0.3]))
    assert loss.item() == pytest.approx(expected, rel=1e-5)
    assert parts["huber"] == pytest.approx(sum(wi * ri for wi, ri in zip(w, rho)), rel=1e-5)


def test_batch_loss_is_mean_of_clip_losses(rng):
    cfg = LossConfig()
    clips = [random_flow_clip(rng, num_points=30, horizon=3, domain="real") for _ in range(3)]
    batch = collate_clips(clips)
    pred = batch.future_positions + 0.02 * torch.randn(batch.future_positions.shape)
    s = 0.3 * torch.randn(pred.shape[:2])
    loss, _ = pointworld_loss(pred, s, batch, cfg)
    singles = []
    for b in range(3):
        lo, hi = batch.scene_offsets[b], batch.scene_offsets[b + 1]
        singles.append(pointworld_loss(pred[:, lo:hi], s[:, lo:hi], collate_clips([clips[b]]), cfg)[0])
    assert loss.item() == pytest.approx(float(torch.stack(singles).mean()), rel=1e-5)
    w = movement_weights(batch, cfg)
    for b in range(3):
        assert w[:, batch.scene_offsets[b] : batch.scene_offsets[b + 1]].sum().item() == pytest.approx(1.0)


@pytest.mark.parametrize("domain", ["real", "sim"])
def test_invisible_and_depth_invalid_points_get_zero_weight(rng, domain):
    cfg = LossConfig(sim_supervise_all=False)
    clip = random_flow_clip(rng, num_points=40, horizon=4, domain=domain)
    depth_valid = np.ones(40, bool)
    depth_valid[:5] = False
    clip = dataclasses.replace(clip, scene=dataclasses.replace(clip.scene, depth_valid=depth_valid))
    batch = collate_clips([clip])
    unsupervised = ~batch.visibility | ~batch.scene_depth_valid[None]
    assert unsupervised.any() and (~unsupervised).any()
    pred = batch.future_positions + 0.01
    s = torch.zeros(pred.shape[:2])
    base, _ = pointworld_loss(pred, s, batch, cfg)
    pred2 = pred.clone()
    pred2[unsupervised] += 5.0
    s2 = s.clone()
    s2[unsupervised] = 3.0
    changed, _ = pointworld_loss(pred2, s2, batch, cfg)
    assert changed.item() == base.item()
    # ... while changing a supervised point does change it (the test can fail).
    pred2[~unsupervised] += 0.05
    assert pointworld_loss(pred2, s2, batch, cfg)[0].item() != base.item()


def test_sim_clips_supervise_all_depth_valid_points_by_default(rng):
    clip = random_flow_clip(rng, num_points=40, horizon=4, domain="sim")
    batch = collate_clips([clip])
    assert (~batch.visibility).any()
    pred = batch.future_positions.clone()
    base, _ = pointworld_loss(pred, torch.zeros(pred.shape[:2]), batch, LossConfig())
    pred[~batch.visibility] += 0.05
    assert pointworld_loss(pred, torch.zeros(pred.shape[:2]), batch, LossConfig())[0].item() > base.item()


def test_sim_loss_independent_of_predicted_log_variance(rng):
    cfg = LossConfig()
    batch = collate_clips([random_flow_clip(rng, num_points=30, horizon=3, domain="sim") for _ in range(2)])
    pred = batch.future_positions + 0.01
    s = torch.randn(pred.shape[:2], requires_grad=True)
    loss, parts = pointworld_loss(pred, s, batch, cfg)
    loss2, _ = pointworld_loss(pred, 5 * torch.randn(pred.shape[:2]), batch, cfg)
    assert loss.item() == loss2.item()
    assert parts["sim_log_var"] == cfg.sim_log_var
    loss.backward()
    assert torch.count_nonzero(s.grad) == 0


def test_sim_constant_matches_mean_real_variance(rng):
    cfg = LossConfig()
    clips = [
        random_flow_clip(rng, num_points=30, horizon=3, domain="real"),
        random_flow_clip(rng, num_points=20, horizon=3, domain="sim"),
    ]
    batch = collate_clips(clips)
    pred = batch.future_positions + 0.01
    s = torch.randn(pred.shape[:2], requires_grad=True)
    loss, parts = pointworld_loss(pred, s, batch, cfg)
    real_supervised = batch.visibility[:, :30]
    expected = math.log(float(s.detach()[:, :30][real_supervised].exp().mean()))
    assert parts["sim_log_var"] == pytest.approx(expected, rel=1e-5)
    loss.backward()
    assert torch.count_nonzero(s.grad[:, 30:]) == 0  # sim predictions get no log-variance gradient
    assert torch.count_nonzero(s.grad[:, :30][real_supervised]) > 0


def test_loss_rejects_wrong_shapes(rng):
    batch = collate_clips([random_flow_clip(rng, num_points=10, horizon=2)])
    with pytest.raises(ValueError, match="positions"):
        pointworld_loss(torch.zeros(2, 9, 3), torch.zeros(2, 10), batch, LossConfig())
    with pytest.raises(ValueError, match="log_variance"):
        pointworld_loss(torch.zeros(2, 10, 3), torch.zeros(3, 10), batch, LossConfig())


def test_gate_loss_equals_hand_computed_value(rng):
    cfg = LossConfig(gate_weight=0.5)
    # point 0 is carried (moves 3 cm with its robot point), point 1 stays while its robot point moves 2 cm
    clip = _two_point_clip(rng, [[0.03, 0, 0], [1.0, 0, 0]], [True, True])
    batch = collate_clips([clip])
    follow = torch.tensor([[[0.03, 0, 0], [0.0, 0.02, 0]]])  # (H, N, 3)
    logit = torch.tensor([[0.4, -1.0]])
    pred, s = batch.future_positions.clone(), torch.zeros(1, 2)
    loss, parts = pointworld_loss(pred, s, batch, cfg, gate_aux={"follow_logit": logit, "follow": follow})
    m = [_sigmoid(100 * (0.03 - 0.01)), _sigmoid(100 * (0.0 - 0.01))]
    w = [mi / sum(m) for mi in m]
    # targets: share of the robot's motion followed, 1 and 0; BCE with logits
    bce = [-math.log(_sigmoid(0.4)), -math.log(1 - _sigmoid(-1.0))]
    gate = sum(wi * bi for wi, bi in zip(w, bce))
    assert parts["gate"] == pytest.approx(gate, rel=1e-5)
    assert loss.item() == pytest.approx(0.5 * gate, rel=1e-5)  # the Huber term is 0 here (exact prediction)


def test_balanced_gate_loss_halves_the_followed_and_the_not_followed_weight(rng):
    cfg = LossConfig(gate_weight=1.0, gate_balanced=True)
    # point 0 follows half of its robot point's 3 cm motion (share 0.5), point 1 stays while its robot point moves
    clip = _two_point_clip(rng, [[0.015, 0, 0], [1.0, 0, 0]], [True, True])
    batch = collate_clips([clip])
    follow = torch.tensor([[[0.03, 0, 0], [0.0, 0.02, 0]]])
    logit = torch.tensor([[0.4, -1.0]])
    _, parts = pointworld_loss(batch.future_positions.clone(), torch.zeros(1, 2), batch, cfg,
                               gate_aux={"follow_logit": logit, "follow": follow})  # fmt: skip
    m = [_sigmoid(100 * (0.015 - 0.01)), _sigmoid(100 * (0.0 - 0.01))]
    # followed class: m c = (0.5 m0, 0) -> (1, 0); not followed: m (1 - c) = (0.5 m0, m1), normalised; then halved
    negative = [0.5 * m[0] / (0.5 * m[0] + m[1]), m[1] / (0.5 * m[0] + m[1])]
    w = [0.5 * (1 + negative[0]), 0.5 * negative[1]]
    bce = [-(0.5 * math.log(_sigmoid(0.4)) + 0.5 * math.log(1 - _sigmoid(0.4))), -math.log(1 - _sigmoid(-1.0))]
    assert parts["gate"] == pytest.approx(w[0] * bce[0] + w[1] * bce[1], rel=1e-5)
    unbalanced = dataclasses.replace(cfg, gate_balanced=False)
    _, parts = pointworld_loss(batch.future_positions.clone(), torch.zeros(1, 2), batch, unbalanced,
                               gate_aux={"follow_logit": logit, "follow": follow})  # fmt: skip
    assert parts["gate"] == pytest.approx((m[0] * bce[0] + m[1] * bce[1]) / sum(m), rel=1e-5)


def test_gate_loss_skips_still_robot_points_and_clamps_the_share(rng):
    from pointworld.train.loss import gate_targets

    cfg = LossConfig(gate_weight=1.0, gate_min_motion=0.005)
    # point 0 moves twice as far as its robot point (share clamps to 1); point 1's robot point moves 1 mm (skipped)
    clip = _two_point_clip(rng, [[0.04, 0, 0], [1.01, 0, 0]], [True, True])
    batch = collate_clips([clip])
    follow = torch.tensor([[[0.02, 0, 0], [0.001, 0, 0]]])
    target, eligible = gate_targets(follow, batch, cfg)
    assert target[0, 0].item() == pytest.approx(1.0)
    assert eligible.tolist() == [[True, False]]
    logit = torch.tensor([[0.0, 3.0]], requires_grad=True)
    aux = {"follow_logit": logit, "follow": follow}
    _, parts = pointworld_loss(batch.future_positions.clone(), torch.zeros(1, 2), batch, cfg, gate_aux=aux)
    assert parts["gate"] == pytest.approx(math.log(2.0), rel=1e-5)  # only point 0: BCE(σ(0), 1)
    with pytest.raises(ValueError, match="gate"):
        pointworld_loss(batch.future_positions.clone(), torch.zeros(1, 2), batch, cfg)


def test_motion_gate_loss_balances_moving_and_still_point_steps(rng):
    from pointworld.train.loss import motion_gate_loss

    cfg = LossConfig(motion_weight=2.0, motion_threshold=0.001)
    # one clip, 3 points, 1 step: point 0 moves 3 mm, points 1 and 2 move 0.5 mm and 0 (still)
    clip = random_flow_clip(rng, num_points=3, num_robot=4, horizon=1, domain="sim")
    points = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], np.float32)
    future = points + np.array([[0.003, 0, 0], [0, 0.0005, 0], [0, 0, 0]], np.float32)
    clip = dataclasses.replace(clip, scene=dataclasses.replace(clip.scene, points=points, depth_valid=np.ones(3, bool)),
                               future_positions=future[None], visibility=np.ones((1, 3), bool))
    batch = collate_clips([clip])
    logit = torch.tensor([[1.0, 0.5, -2.0]])
    got = motion_gate_loss(logit, batch, cfg)
    # movers get half the weight, the two still point-steps a quarter each
    bce = [-math.log(_sigmoid(1.0)), -math.log(1 - _sigmoid(0.5)), -math.log(1 - _sigmoid(-2.0))]
    expected = 0.5 * bce[0] + 0.25 * bce[1] + 0.25 * bce[2]
    assert got.item() == pytest.approx(expected, rel=1e-5)
    loss, parts = pointworld_loss(batch.future_positions.clone(), torch.zeros(1, 3), batch, cfg,
                                  gate_aux={"motion_logit": logit})
    assert parts["motion"] == pytest.approx(expected, rel=1e-5)
    assert loss.item() == pytest.approx(2.0 * expected, rel=1e-5)
    # a clip with only still points puts all its weight on them
    still = dataclasses.replace(clip, future_positions=points[None].copy())
    only = motion_gate_loss(logit, collate_clips([still]), cfg)
    assert only.item() == pytest.approx(np.mean([-math.log(1 - _sigmoid(v)) for v in (1.0, 0.5, -2.0)]), rel=1e-5)
    with pytest.raises(ValueError, match="motion"):
        pointworld_loss(batch.future_positions.clone(), torch.zeros(1, 3), batch, cfg)
