"""A.8 metrics against direct computation; the runner on baselines; rollout strategies (A.2)."""

from __future__ import annotations

import dataclasses
import json
import threading
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from torch import nn

from pointworld.config import EvalConfig, GBNDConfig
from pointworld.data.collate import collate_clips
from pointworld.eval.metrics import MetricAccumulator, clip_metrics, movers, point_errors
from pointworld.eval.runner import evaluate_models, make_strategy
from pointworld.model.baselines import GBND, ZeroMotion
from pointworld.model.rollout import sliding_window_rollout
from pointworld.train.rollout import autoregressive_forward
from tests.conftest import random_flow_clip


def test_clip_metrics_match_hand_computation():
    x0 = np.zeros((3, 3))
    gt = np.zeros((2, 3, 3))
    gt[:, 0, 0] = [0.02, 0.05]  # point 0 moves (beyond 1 cm), points 1 and 2 stay
    pred = gt.copy()
    pred[0, 0, 0] += 0.01  # errors: step 0 → [0.01, 0.02, 0.0]; step 1 → [0.03, 0.0, 0.04]
    pred[1, 0, 0] += 0.03
    pred[0, 1, 1] += 0.02
    pred[1, 2, 2] += 0.04
    valid = np.array([[True, True, True], [False, True, True]])
    errors = point_errors(pred, gt)
    moved = movers(gt, x0, valid, 0.01)
    assert moved.tolist() == [True, False, False]
    m = clip_metrics(errors, valid, moved)
    np.testing.assert_allclose(m["all"], [0.01, 0.02])  # step 0: mean(.01,.02,0); step 1: mean(0, .04)
    np.testing.assert_allclose(m["moved"][0], 0.01)
    assert np.isnan(m["moved"][1])  # the only mover is invalid at step 1
    np.testing.assert_allclose(m["static"], [0.01, 0.02])
    acc = MetricAccumulator()
    acc.add(m)
    acc.add({"all": np.array([0.03, 0.05]), "moved": np.array([np.nan, np.nan]), "static": np.array([0.03, 0.05])})
    s = acc.summary()
    assert s["l2"] == pytest.approx((0.015 + 0.04) / 2)
    assert s["l2_moved"] == pytest.approx(0.01)  # the second clip has no movers: not averaged in
    assert s["l2_moved_per_step"][0] == pytest.approx(0.01) and np.isnan(s["l2_moved_per_step"][1])
    assert s["num_clips"] == 2 and s["num_clips_moved"] == 1


def _direct_l2(clips, predict, threshold, split):
    values = []
    for c in clips:
        valid = c.visibility & c.scene.depth_valid[None] if c.domain == "real" else np.ones_like(c.visibility)
        disp = np.linalg.norm(c.future_positions - c.scene.points[None], axis=-1)
        mover = (np.where(valid, disp, 0) > threshold).any(0)
        sel = {"all": valid, "moved": valid & mover[None], "static": valid & ~mover[None]}[split]
        err = np.linalg.norm(predict(c) - c.future_positions, axis=-1)
        steps = [err[t][sel[t]].mean() for t in range(err.shape[0]) if sel[t].any()]
        if steps:
            values.append(np.mean(steps))
    return np.mean(values)


def test_runner_matches_direct_computation(rng):
    clips = [random_flow_clip(rng, num_points=50, horizon=4, domain=d) for d in ("real", "sim", "real")]
    for c in clips:
        c.future_positions[:, :10] += 0.05  # some clear movers
    cfg = EvalConfig(batch_size=2)
    res = evaluate_models({"zero": ZeroMotion()}, iter(clips), cfg)["zero"]
    for split, key in (("all", "l2"), ("moved", "l2_moved"), ("static", "l2_static")):
        expected = _direct_l2(clips, lambda c: np.broadcast_to(c.scene.points, c.future_positions.shape), 0.01, split)
        assert res[key] == pytest.approx(expected, rel=1e-6)
    assert res["num_clips"] == 3 and len(res["l2_moved_per_step"]) == 4


class _FollowRobotMean(nn.Module):
    """Scene moves by the robot's mean displacement: consistent under any re-windowing."""

    def __init__(self, horizon: int) -> None:
        super().__init__()
        self.cfg = SimpleNamespace(horizon=horizon)
        self.calls = 0

    def forward(self, batch):
        self.calls += 1
        assert batch.horizon == self.cfg.horizon
        shift = batch.robot_positions[1:].mean(1) - batch.robot_positions[0].mean(0)  # (H, 3) one clip
        pos = batch.scene_points[None] + shift[:, None]
        return pos, torch.zeros(pos.shape[:2])


def test_sliding_windows_and_autoregressive_rollouts(rng):
    clip = random_flow_clip(rng, num_points=20, horizon=6)
    batch = collate_clips([clip])
    chunk = _FollowRobotMean(6)
    full, _ = chunk(batch)
    for window in (1, 2, 4):
        chunk.calls = 0
        pos, s = sliding_window_rollout(chunk, batch, window, 6)
        torch.testing.assert_close(pos, full)
        assert chunk.calls == -(-6 // window) and s.shape == (6, 20)
    one_step = _FollowRobotMean(1)
    torch.testing.assert_close(make_strategy(one_step, None)(one_step, batch)[0], full)
    # Teacher forcing restarts every step from the ground truth.
    tf, _ = autoregressive_forward(one_step, batch, teacher_forcing=True)
    r = batch.robot_positions.mean(1)
    starts = torch.cat([batch.scene_points[None], batch.future_positions[:-1]])
    torch.testing.assert_close(tf, starts + (r[1:] - r[:-1])[:, None])
    with pytest.raises(ValueError, match="window"):
        sliding_window_rollout(chunk, batch, 7, 6)


def test_runner_rejects_clips_without_ground_truth(rng):
    clip = dataclasses.replace(random_flow_clip(rng, num_points=10, horizon=2), future_positions=None, visibility=None)
    with pytest.raises(ValueError, match="ground-truth"):
        evaluate_models({"zero": ZeroMotion()}, [clip], EvalConfig())


def test_ratio_with_ci_is_the_ratio_of_clip_means_and_its_bootstrap_interval():
    from pointworld.eval.metrics import ratio_with_ci

    reference = np.array([2.0, 4.0, np.nan, 6.0])
    same_shape = ratio_with_ci(0.5 * reference, reference)  # every clip halved: no spread at all
    assert same_shape["ratio"] == pytest.approx(0.5) and same_shape["ci"] == pytest.approx([0.5, 0.5])
    assert same_shape["num_clips"] == 3
    mixed = ratio_with_ci(np.array([1.0, 4.0, 1.0, 1.0]), reference)  # clip ratios 0.5, 1, -, 1/6
    assert mixed["ratio"] == pytest.approx(6.0 / 12.0)
    low, high = mixed["ci"]
    assert 1 / 6 <= low < mixed["ratio"] < high <= 1.0  # the interval spans the clips' own ratios
    assert np.isnan(ratio_with_ci(np.array([np.nan]), np.array([1.0]))["ratio"])
    with pytest.raises(ValueError, match="one number per clip"):
        ratio_with_ci(np.ones(3), np.ones(4))


def test_runner_reports_the_ratio_to_zero_motion_per_model(rng):
    clips = [random_flow_clip(rng, num_points=50, horizon=4, domain="sim") for _ in range(4)]
    for c in clips:
        c.future_positions[:, :10] += 0.05
    models = {"zero_motion": ZeroMotion(), "halfway": _Halfway(0.5), "most_of_the_way": _Halfway(0.8)}
    res = evaluate_models(models, iter(clips), EvalConfig())
    assert "l2_moved_vs_zero_motion" not in res["zero_motion"]
    for name, left in (("halfway", 0.5), ("most_of_the_way", 0.2)):
        # Every error is `left` times zero motion's, so every clip's ratio and the pooled ratio are `left`.
        block = res[name]["l2_moved_vs_zero_motion"]
        assert block["ratio"] == pytest.approx(res[name]["l2_moved"] / res["zero_motion"]["l2_moved"])
        assert block["ratio"] == pytest.approx(left, rel=1e-5) and block["num_clips"] == 4
        assert block["ci"][0] == pytest.approx(left, rel=1e-5) and block["ci"][1] == pytest.approx(left, rel=1e-5)
        assert len(res[name]["l2_moved_per_clip"]) == 4


class _Halfway(nn.Module):
    """Predicts x0 + fraction * (true displacement): a model whose error is known exactly."""

    def __init__(self, fraction: float) -> None:
        super().__init__()
        self.fraction = fraction

    def forward(self, batch):
        x0 = batch.scene_points[None]  # (1, sum N, 3)
        positions = x0 + self.fraction * (batch.future_positions - x0)  # (H, sum N, 3)
        return positions, torch.zeros(positions.shape[:2])


class _Shift(nn.Module):
    """Predicts every scene point moved by a fixed offset: a model with a known, nonzero error."""

    def __init__(self, offset: float) -> None:
        super().__init__()
        self.offset = offset

    def forward(self, batch):
        pos = batch.scene_points[None].expand(batch.horizon, -1, -1) + self.offset
        return pos, torch.zeros(pos.shape[:2])


def test_per_group_metrics_equal_a_direct_computation_on_each_group(rng):
    groups = [("rigid", "push"), ("rigid", "drag"), ("deformable", "drag"), ("rigid", "push"), (None, "drag")]
    clips = []
    for k, (category, behaviour) in enumerate(groups):
        c = random_flow_clip(rng, num_points=40, horizon=3, domain="sim")
        c.future_positions[:] = c.scene.points[None]  # no noise: static points stay exactly still
        c.future_positions[:, : 5 + 3 * k] += 0.02 * (k + 1)  # movers differ per clip, so groups differ
        c.metadata = {"behaviour": behaviour} if category is None else {"category": category, "behaviour": behaviour}
        clips.append(c)
    res = evaluate_models({"zero_motion": ZeroMotion(), "shift": _Shift(0.004)}, iter(clips), EvalConfig(batch_size=2))
    zero = lambda c: np.broadcast_to(c.scene.points, c.future_positions.shape)  # noqa: E731
    shift = lambda c: c.scene.points[None] + 0.004 + 0 * c.future_positions  # noqa: E731
    assert res["shift"]["clip_ids"] == [c.clip_id for c in clips]
    assert set(res["shift"]["by_category"]) == {"rigid", "deformable", "unknown"}
    for key, column in (("category", 0), ("behaviour", 1)):
        for group, block in res["shift"][f"by_{key}"].items():
            members = [c for c, g in zip(clips, groups) if (g[column] or "unknown") == group]
            assert block["num_clips"] == len(members) and block["clip_ids"] == [c.clip_id for c in members]
            for split, metric in (("all", "l2"), ("moved", "l2_moved"), ("static", "l2_static")):
                assert block[metric] == pytest.approx(_direct_l2(members, shift, 0.01, split), rel=1e-6)
            ratio = _direct_l2(members, shift, 0.01, "moved") / _direct_l2(members, zero, 0.01, "moved")
            if len(members) == 1:  # one clip: the mean ratio is the clip's own and the interval collapses on it
                assert block["l2_moved_vs_zero_motion"]["ci"] == pytest.approx([ratio, ratio])
            # mean over clips of a ratio of sums = ratio of the two groups' clip means
            assert block["l2_moved_vs_zero_motion"]["ratio"] == pytest.approx(ratio, rel=1e-6)
            low, high = block["l2_moved_vs_zero_motion"]["ci"]
            assert low <= block["l2_moved_vs_zero_motion"]["ratio"] <= high
    assert "l2_moved_vs_zero_motion" not in res["zero_motion"]["by_behaviour"]["drag"]
    assert res["zero_motion"]["by_behaviour"]["drag"]["l2_moved"] == pytest.approx(
        _direct_l2([clips[1], clips[2], clips[4]], zero, 0.01, "moved"), rel=1e-6)


class _Recorder(nn.Module):
    """Zero motion with random log-variances that notes the thread and grad mode of every forward."""

    def __init__(self) -> None:
        super().__init__()
        self.calls: list[tuple[int, bool]] = []

    def forward(self, batch):
        self.calls.append((threading.get_ident(), torch.is_grad_enabled()))
        pos = batch.scene_points[None].expand(batch.horizon, -1, -1)
        return pos, torch.sin(pos.sum(-1) * 100)  # σ varies, so the real clips' Spearman pairs mean something


def test_forwarding_threads_change_nothing_but_where_the_forwards_run(rng):
    """threads=3 forwards three chunks at once, without gradients, and gives the one-thread results exactly."""
    clips = [random_flow_clip(rng, num_points=30 + 7 * k, horizon=10, domain=("real" if k % 3 == 0 else "sim"))
             for k in range(7)]  # fmt: skip
    for k, c in enumerate(clips):
        c.future_positions[:, : 4 + k] += 0.03
        c.metadata = {"category": ("rigid", "deformable")[k % 2], "behaviour": "push"}
    torch.manual_seed(0)
    gbnd = GBND(GBNDConfig(hidden=16, rounds=1))
    results = {}
    for threads in (1, 3):
        recorder = _Recorder()
        models = {"zero_motion": ZeroMotion(), "gbnd": gbnd, "recorder": recorder}
        results[threads] = evaluate_models(models, iter(clips), EvalConfig(batch_size=2), threads=threads)
        assert len(recorder.calls) == 4 and not any(grad for _, grad in recorder.calls)
        on_caller = {t for t, _ in recorder.calls} == {threading.get_ident()}
        assert on_caller == (threads == 1)
    assert json.dumps(results[3], sort_keys=True) == json.dumps(results[1], sort_keys=True)
    assert results[1]["recorder"]["sigma_error_real"]["clips"] == 3
    with pytest.raises(ValueError, match="threads"):
        evaluate_models({"zero_motion": ZeroMotion()}, iter(clips), EvalConfig(), threads=0)
