"""What the rollout view draws: one clip's predictions by a world model and the baselines, against the truth.

Everything is computed once per clip, in the world frame of the clip's cameras (the pipeline centres
points for the model; the centre is added back so frusta and points agree). Per model: positions
(H, N, 3), per-point error (H, N) against the ground truth, predicted σ (H, N) where the model predicts
one, and the A.8 metrics of the clip (the same functions `pointworld eval` uses).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pointworld.config import EvalConfig, PreprocessConfig, run_preprocess_config
from pointworld.eval.metrics import (
    MetricAccumulator,
    clip_metrics,
    movers,
    point_errors,
    sigma_metres,
    valid_point_steps,
)
from pointworld.types import FlowClip, RawClip

PARAMETER_FREE = ("zero_motion", "gripper_follow")
"""Baselines the view can always add; gbnd comes from its own checkpoint (load_gbnd)."""


@dataclass
class Prediction:
    """One model's rollout of the clip: positions (H, N, 3) world frame; error (H, N) metres;
    sigma (H, N) metres or None (a model that predicts no uncertainty); metrics: A.8 numbers of the clip."""

    positions: np.ndarray
    error: np.ndarray
    sigma: np.ndarray | None
    metrics: dict[str, Any]


@dataclass
class Rollout:
    """A clip, its ground truth and every model's prediction, world frame. H steps, N points, R robot points.

    x0: (N, 3); gt: (H, N, 3); colors: (N, 3) uint8; robot: (T, R, 3); valid: (H, N) point-steps the
    metrics count; moved: (N,) movers.
    """

    clip_id: str
    domain: str
    x0: np.ndarray
    gt: np.ndarray
    colors: np.ndarray
    robot: np.ndarray
    valid: np.ndarray
    moved: np.ndarray
    predictions: dict[str, Prediction] = field(default_factory=dict)
    metadata: dict[str, Any] = field(default_factory=dict)

    @property
    def horizon(self) -> int:
        return int(self.gt.shape[0])


def checkpoint_preprocess(path: str | Path) -> PreprocessConfig:
    """The preprocessing a checkpoint was trained with (its recorded train_config), else Table 1: the
    same reading `pointworld eval` does (pointworld.model.checkpoints.checkpoint_train_config)."""
    from pointworld.model.checkpoints import checkpoint_train_config

    return run_preprocess_config(checkpoint_train_config(path))


def load_gbnd(path: str | Path):
    """A trained GBND baseline (eval mode) from its training checkpoint (a file or a run folder), through the
    package's one checkpoint loader; a damaged file raises CorruptFileError naming it, another model's
    checkpoint a ValueError."""
    from pointworld.model.checkpoints import load_trained_model

    return load_trained_model(path, "cpu", expect="gbnd")[0]


def clip_summary(error: np.ndarray, valid: np.ndarray, moved: np.ndarray) -> dict[str, Any]:
    """l2, l2_moved, l2_static (metres, NaN where undefined) and their per-step curves for one clip."""
    acc = MetricAccumulator()
    acc.add(clip_metrics(error, valid, moved))
    summary = acc.summary()
    keys = ("l2", "l2_moved", "l2_static", "l2_per_step", "l2_moved_per_step", "l2_static_per_step")
    return {k: summary[k] for k in keys}


def model_input(raw: RawClip, preprocess: PreprocessConfig, world_model=None) -> FlowClip:
    """The evaluation pipeline's sample of `raw` (no augmentation), with 2D features if the model needs them."""
    from pointworld.data.pipeline import build_flow_clip

    clip = build_flow_clip(raw, preprocess, None)
    if world_model is not None and world_model.model.image_dim:
        from pointworld.model.encoders import build_encoder, fill_scene_features

        cfg = world_model.cfg
        encoder = build_encoder(cfg.encoder, cfg.encoder_weights, tuple(cfg.encoder_image_size))
        clip = fill_scene_features(clip, encoder)
    return clip


def baseline_positions(clip: FlowClip, name: str, radius: float) -> np.ndarray:
    """(H, N, 3) prediction of a parameter-free baseline, in the clip's (centred) frame."""
    import torch

    from pointworld.data.collate import collate_clips
    from pointworld.model.baselines import build_parameter_free_baseline

    with torch.inference_mode():
        positions, _ = build_parameter_free_baseline(name, radius)(collate_clips([clip]))
    return positions.numpy()


def build_rollout(raw: RawClip, preprocess: PreprocessConfig, world_model=None,
                  baselines: tuple[str, ...] = PARAMETER_FREE, gbnd=None) -> Rollout:  # fmt: skip
    """Predict the clip with `world_model` (a pointworld.model.inference.WorldModel, shown as 'model'), the
    named parameter-free baselines and a trained GBND (`load_gbnd`, shown as 'gbnd'); score each against the
    ground truth."""
    unknown = [b for b in baselines if b not in PARAMETER_FREE]
    if unknown:
        raise ValueError(f"--baselines: unknown {unknown}; choose from {list(PARAMETER_FREE)}")
    if world_model is None and not baselines and gbnd is None:
        raise ValueError("--checkpoint: give a model, baselines, or both")
    cfg = EvalConfig()
    clip = model_input(raw, preprocess, world_model)
    if world_model is not None and clip.horizon != world_model.horizon:
        raise ValueError(f"clip {raw.clip_id}: {clip.horizon} steps, but the model predicts {world_model.horizon}")
    centre = np.asarray(clip.metadata["preprocess"]["centre"], dtype=np.float32)
    valid = valid_point_steps(clip, cfg)
    moved = movers(clip.future_positions, clip.scene.points, valid, cfg.move_threshold)
    out = Rollout(
        clip_id=raw.clip_id,
        domain=raw.domain,
        x0=clip.scene.points + centre,
        gt=clip.future_positions + centre,
        colors=(clip.scene.colors * 255).round().astype(np.uint8),
        robot=clip.robot.positions + centre,
        valid=valid,
        moved=moved,
        metadata=dict(raw.metadata),
    )
    predicted: dict[str, tuple[np.ndarray, np.ndarray | None]] = {}
    if world_model is not None:
        positions, log_variance = world_model.predict(clip.scene, clip.robot)  # (H, N, 3), (H, N)
        predicted["model"] = (positions, sigma_metres(log_variance))
    for name in baselines:
        predicted[name] = (baseline_positions(clip, name, cfg.gripper_follow_radius), None)
    if gbnd is not None:
        import torch

        from pointworld.data.collate import collate_clips

        with torch.inference_mode():
            positions, log_variance = gbnd(collate_clips([clip]))  # (H, N, 3), (H, N)
        predicted["gbnd"] = (positions.numpy(), sigma_metres(log_variance.numpy()))
    for name, (positions, sigma) in predicted.items():
        error = point_errors(positions, clip.future_positions)  # (H, N)
        out.predictions[name] = Prediction(positions + centre, error, sigma, clip_summary(error, valid, moved))
    return out


def metrics_markdown(rollout: Rollout, step: int) -> str:
    """A Markdown table of every model's clip metrics (mm), plus l2_moved at `step` (1..H)."""
    def mm(value) -> str:
        return "–" if value is None or not np.isfinite(value) else f"{1000 * value:.1f}"

    lines = [f"**{rollout.clip_id}**: {int(rollout.moved.sum())} of {len(rollout.moved)} points move",
             "", f"| model | l2 | l2 moved | l2 static | moved @ t={step} |", "|---|---|---|---|---|"]  # fmt: skip
    for name, pred in rollout.predictions.items():
        m = pred.metrics
        at = m["l2_moved_per_step"][step - 1] if m["l2_moved_per_step"] else None
        lines.append(f"| {name} | {mm(m['l2'])} | {mm(m['l2_moved'])} | {mm(m['l2_static'])} | {mm(at)} |")
    lines += ["", "errors in mm (A.8: mean over valid points, then over steps)"]
    return "\n".join(lines)
