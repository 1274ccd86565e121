"""Training rollouts of supplementary A.2: chunked prediction vs autoregressive one-step models.

Training (`rollout_forward`):
- 'chunked': one forward pass predicts all H steps (the paper's choice);
- 'teacher_forcing': a one-step model is applied H times, each time starting from the ground-truth
  positions of the previous step;
- 'self_feeding': like teacher forcing for the first `warmup` optimiser steps, then each step starts from
  the model's own (detached) previous prediction.
Inference over windows (sliding windows, used by evaluation) lives in pointworld.model.rollout.
"""

from __future__ import annotations

import torch
from torch import nn

from pointworld.config import ROLLOUTS
from pointworld.model.rollout import window_batch
from pointworld.types import PackedBatch


def teacher_forced_windows(batch: PackedBatch) -> list[PackedBatch]:
    """The H one-step sub-problems of a batch with ground truth: step k starts from the true positions at k.

    What a teacher-forced one-step model sees in training (and what its input statistics are fitted on).
    """
    if batch.future_positions is None:
        raise ValueError("rollout: teacher forcing needs ground-truth future positions")
    starts = [batch.scene_points, *batch.future_positions[:-1]]
    return [window_batch(batch, k, current, 2) for k, current in enumerate(starts)]


def autoregressive_forward(
    model: nn.Module, batch: PackedBatch, teacher_forcing: bool
) -> tuple[torch.Tensor, torch.Tensor]:
    """Apply a one-step model H times. Returns positions (H, sum N, 3) and log-variance (H, sum N)."""
    if teacher_forcing:
        outputs = [model(window) for window in teacher_forced_windows(batch)]
        return torch.stack([pos[0] for pos, _ in outputs]), torch.stack([lv[0] for _, lv in outputs])
    current = batch.scene_points
    positions, log_vars = [], []
    for k in range(batch.horizon):
        pos, log_var = model(window_batch(batch, k, current, 2))
        positions.append(pos[0])
        log_vars.append(log_var[0])
        current = pos[0].detach()
    return torch.stack(positions), torch.stack(log_vars)


def rollout_forward(
    model: nn.Module, batch: PackedBatch, mode: str, step: int = 0, warmup: int = 0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Training forward under rollout `mode` (one of ROLLOUTS) at optimiser step `step`."""
    if mode == "chunked":
        return model(batch)
    if mode == "teacher_forcing":
        return autoregressive_forward(model, batch, teacher_forcing=True)
    if mode == "self_feeding":
        return autoregressive_forward(model, batch, teacher_forcing=step < warmup)
    raise ValueError(f"rollout: expected one of {ROLLOUTS}, got {mode!r}")
