"""Inference rollouts over a window of robot frames (supplementary A.2).

`sliding_window_rollout`: a model with horizon H_m is applied repeatedly, keeping the first W predicted steps of
each call and restarting from the last kept prediction; the robot motion of a window shorter than H_m is padded
by holding its last frame (the robot rests after the window). W = H_m and one call is chunked inference; a
one-step model with W = 1 is autoregressive self-feeding. Evaluation uses it; training's rollouts
(pointworld.train.rollout) build their sub-problems with the same `window_batch`.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn

from pointworld.types import PackedBatch


def window_batch(batch: PackedBatch, start: int, scene_points: torch.Tensor, frames: int) -> PackedBatch:
    """The sub-problem starting at frame `start` from `scene_points` (sum N, 3), `frames` robot frames long.

    Robot frames past the end of the clip repeat its last frame. Ground truth (if any) is cut to the
    window's H = frames - 1 steps where it exists; it is dropped when the window runs past the clip.
    """
    T = batch.num_frames
    idx = torch.arange(start, start + frames, device=batch.robot_positions.device).clamp_max(T - 1)
    sub = dataclasses.replace(
        batch,
        scene_points=scene_points,
        robot_positions=batch.robot_positions[idx],
        robot_normals=batch.robot_normals[idx],
        robot_openness=batch.robot_openness[idx],
        gripper_openness=batch.gripper_openness[:, idx],
        future_positions=None,
        visibility=None,
        robot_distance=None,  # precomputed for the clip's own scene points and frames, not this window's
        robot_nearest=None,
    )
    if batch.future_positions is not None and start + frames <= T:
        sub.future_positions = batch.future_positions[start : start + frames - 1]
        sub.visibility = batch.visibility[start : start + frames - 1]
    return sub


def model_horizon(model: nn.Module) -> int | None:
    """The horizon a model was built for, when it records one (cfg.horizon), else None."""
    inner = getattr(model, "module", model)  # DDP wraps the model
    cfg = getattr(inner, "cfg", None)
    return getattr(cfg, "horizon", None)


def sliding_window_rollout(
    model: nn.Module, batch: PackedBatch, window: int, model_steps: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Predict batch.horizon steps by repeated calls of a `model_steps`-step model, keeping `window` each.

    Returns positions (H, sum N, 3) and log-variance (H, sum N).
    """
    if not 1 <= window <= model_steps:
        raise ValueError(f"window: must lie in [1, {model_steps}] for a {model_steps}-step model, got {window}")
    H = batch.horizon
    current, start = batch.scene_points, 0
    positions, log_vars = [], []
    while start < H:
        keep = min(window, H - start)
        pos, log_var = model(window_batch(batch, start, current, model_steps + 1))
        positions.append(pos[:keep])
        log_vars.append(log_var[:keep])
        current, start = pos[keep - 1], start + keep
    return torch.cat(positions), torch.cat(log_vars)
