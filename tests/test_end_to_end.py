"""End to end on real data: `pointworld sim generate` -> dataset -> collate -> PointWorld -> loss -> eval.

Two tiny simulated clips go through every layer the training recipe uses; each stage checks what it hands
to the next, and the evaluation numbers of the zero-motion baseline are checked against a direct
computation from the ground truth.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from pointworld.cli import main
from pointworld.config import EvalConfig, LossConfig, PreprocessConfig, model_preset
from pointworld.data.collate import collate_clips
from pointworld.data.dataset import ShardDataset
from pointworld.eval.metrics import movers, valid_point_steps
from pointworld.eval.runner import evaluate_models
from pointworld.model.baselines import build_parameter_free_baseline
from pointworld.model.pointworld import PointWorldModel
from pointworld.train.loss import pointworld_loss

HORIZON = 10
# Small point budgets keep the model passes fast; the pipeline is the recipe's otherwise.
PREPROCESS = dataclasses.replace(PreprocessConfig(), max_scene_points=1200, max_robot_points=100)


def _clips(shard_dir, augment: bool):
    return list(ShardDataset(shard_dir, PREPROCESS, augment=augment, shuffle=False, seed=3))


def test_generate_train_step_and_evaluate(tmp_path, capsys):
    shard_dir = tmp_path / "shards"
    args = ["sim", "generate", "--out", str(shard_dir), "--num-clips", "2", "--seed", "11", "--workers", "0",
            "--no-progress", "--json"]  # fmt: skip
    assert main(args) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["clips"] == 2 and summary["num_shards"] >= 1

    clips = _clips(shard_dir, augment=True)
    assert len(clips) == 2
    for clip in clips:
        assert clip.domain == "sim" and clip.horizon == HORIZON
        assert 0 < clip.scene.num_points <= PREPROCESS.max_scene_points
        assert clip.robot.num_points <= PREPROCESS.max_robot_points
        assert clip.future_positions.shape == (HORIZON, clip.scene.num_points, 3)
    batch = collate_clips(clips)
    counts = [c.scene.num_points for c in clips]
    assert batch.scene_offsets.tolist() == [0, counts[0], sum(counts)]

    torch.manual_seed(0)
    cfg = dataclasses.replace(model_preset("tiny"), horizon=HORIZON)
    model = PointWorldModel(cfg)
    positions, log_var = model(batch)
    assert positions.shape == (HORIZON, sum(counts), 3) and log_var.shape == (HORIZON, sum(counts))
    loss, parts = pointworld_loss(positions, log_var, batch, LossConfig())
    assert torch.isfinite(loss) and loss.item() > 0 and parts["supervised"] > 0.5
    optimiser = torch.optim.AdamW(model.parameters(), lr=1e-3)
    first = loss.item()
    for _ in range(3):  # a few steps on the same batch must lower its loss: gradients flow end to end
        optimiser.zero_grad()
        loss.backward()
        grads = [p.grad for p in model.parameters() if p.requires_grad]
        assert all(g is not None and torch.isfinite(g).all() for g in grads)
        optimiser.step()
        loss, _ = pointworld_loss(*model(batch), batch, LossConfig())
    assert loss.item() < first

    eval_clips = _clips(shard_dir, augment=False)
    ecfg = EvalConfig()
    models = {"model": model.eval(), "zero_motion": build_parameter_free_baseline("zero_motion")}
    result = evaluate_models(models, eval_clips, ecfg)
    for name in models:
        for key in ("l2", "l2_moved", "l2_static", "l2_moved_per_step", "num_clips"):
            assert key in result[name], (name, key)
        assert result[name]["num_clips"] == 2 and len(result[name]["l2_per_step"]) == HORIZON

    # Zero motion's error is the ground-truth displacement: recompute ℓ2 and ℓ2_moved from the clips.
    l2, l2_moved = [], []
    for clip in eval_clips:
        valid = valid_point_steps(clip, ecfg)
        disp = np.linalg.norm(clip.future_positions - clip.scene.points[None], axis=-1)  # (H, N)
        moved = movers(clip.future_positions, clip.scene.points, valid, ecfg.move_threshold)
        l2.append(np.mean([disp[t][valid[t]].mean() for t in range(HORIZON)]))
        if moved.any():
            l2_moved.append(np.mean([disp[t][valid[t] & moved].mean() for t in range(HORIZON)]))
    zero = result["zero_motion"]
    assert zero["l2"] == pytest.approx(np.mean(l2), rel=1e-6)
    assert l2_moved and zero["l2_moved"] == pytest.approx(np.mean(l2_moved), rel=1e-6)
    assert zero["l2_moved"] > zero["l2_static"]  # the generated clips really contain moving points
