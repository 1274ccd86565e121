"""Warm start: a fresh run begins from a trained checkpoint's weights, even when its scene inputs grew.

A model whose config adds scene input channels (ModelConfig.robot_follow_features) has a wider
`scene_embed.weight` and longer `scene_mean`/`scene_std` than the checkpoint. The checkpoint's columns
and statistics are copied into the leading channels, the new weight columns start at zero, and the new
channels keep the statistics the fresh run fitted. So the warm-started model computes exactly the
checkpoint's function at step 0 and training only has to learn to use the new inputs. A gate head
(ModelConfig.robot_follow_gate) the checkpoint lacks starts nearly closed (model.pointworld.GATE_INIT_BIAS).
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

# Parameters/buffers whose last (input-channel) dimension may be wider in the new model than in the checkpoint.
WIDENED = ("scene_embed.weight", "scene_mean", "scene_std")
# Modules the new model may add (ModelConfig.robot_follow_gate, robot_follow_gate_inputs, motion_gate): they keep
# their own initialisation, which leaves the output where it was (gate_head nearly closed, motion_head nearly
# open, the MLPs' output layers zero).
ADDED = ("gate_head.", "gate_mlp.", "motion_head.", "motion_mlp.")


@torch.no_grad()
def warm_start(model: nn.Module, path: str | Path) -> dict[str, list[str]]:
    """Load the checkpoint at `path` (training or inference format) into `model` in place.

    Every parameter and buffer must exist in both with the same shape, except WIDENED entries, which may
    have more input channels in `model`, and ADDED modules, which only `model` may have (kept as
    initialised). Returns {'copied': [...], 'widened': [...], 'added': [...]} key lists.
    """
    from pointworld.model.checkpoints import load_trained_model

    source, _ = load_trained_model(path, "cpu")
    old = source.state_dict()
    new = model.state_dict()
    added = sorted(k for k in set(new) - set(old) if k.startswith(ADDED))
    missing = sorted((set(new) ^ set(old)) - set(added))
    if missing:
        raise ValueError(f"init_from: {path} does not match this model (keys only in one of them: {missing[:5]})")
    copied, widened = [], []
    for key, target in new.items():
        if key in added:
            continue
        value = old[key].to(target.dtype)
        if value.shape == target.shape:
            target.copy_(value)
            copied.append(key)
            continue
        grows = (key in WIDENED and value.shape[:-1] == target.shape[:-1]
                 and value.shape[-1] < target.shape[-1])  # fmt: skip
        if not grows:
            raise ValueError(f"init_from: {key} has shape {tuple(value.shape)} in {path}, this model needs "
                             f"{tuple(target.shape)}")
        if key == "scene_embed.weight":
            target.zero_()  # new input columns contribute nothing until trained
        target[..., : value.shape[-1]] = value
        widened.append(key)
    return {"copied": copied, "widened": widened, "added": added}
