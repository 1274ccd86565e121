"""Evaluation runner: the same A.8 metrics for every model (trained models and baselines) on the same clips.

Each model maps a PackedBatch to (positions (H, sum N, 3), log_variance (H, sum N)). An inference
strategy per model (default: one chunked forward) implements the A.2 ablations: sliding windows of W
steps over a chunk model, or autoregressive application of a one-step model.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterable
from typing import Any, TypeVar

import torch
from torch import nn

from pointworld.config import EvalConfig
from pointworld.data.collate import collate_clips
from pointworld.eval.expert_filter import ExpertFilter
from pointworld.eval.groups import GROUP_KEYS, clip_group, grouped_summaries
from pointworld.eval.metrics import (
    MetricAccumulator,
    SigmaErrorPairs,
    clip_metrics,
    movers,
    point_errors,
    ratio_with_ci,
    sigma_metres,
    valid_point_steps,
)
from pointworld.model.rollout import model_horizon, sliding_window_rollout
from pointworld.parallel import thread_map
from pointworld.types import FlowClip, PackedBatch

T = TypeVar("T")

REFERENCE = "zero_motion"  # the baseline whose l2_moved every other model is compared with, as a ratio

Strategy = Callable[[nn.Module, PackedBatch], tuple[torch.Tensor, torch.Tensor]]


def chunked(model: nn.Module, batch: PackedBatch) -> tuple[torch.Tensor, torch.Tensor]:
    """One forward pass for all H steps."""
    return model(batch)


def make_strategy(model: nn.Module, window: int | None) -> Strategy:
    """Chunked when `window` is None or covers the model's horizon, else a sliding window of `window` steps.

    A one-step model (horizon 1) is always rolled out autoregressively (window 1).
    """
    steps = model_horizon(model)
    if steps is None:
        if window is not None:
            raise ValueError("window: this model does not record its horizon; sliding windows need cfg.horizon")
        return chunked
    if window is None:
        window = steps
    if steps == 1 or window < steps:
        return functools.partial(_sliding, window=min(window, steps), model_steps=steps)
    return chunked


def _sliding(model: nn.Module, batch: PackedBatch, window: int, model_steps: int):
    if model_steps == batch.horizon and window == model_steps:
        return model(batch)
    return sliding_window_rollout(model, batch, window, model_steps)


def _runs(items: Iterable[T], size: int) -> Iterable[list[T]]:
    """Consecutive runs of `size` items (the last may be shorter)."""
    run: list[T] = []
    for item in items:
        run.append(item)
        if len(run) == size:
            yield run
            run = []
    if run:
        yield run


def _chunk_outputs(models: dict[str, nn.Module], strategies: dict[str, Strategy], cfg: EvalConfig,
                   device: torch.device | str, chunk: list[FlowClip]):  # fmt: skip
    """Every model's predictions on one chunk of clips, split per clip, with the clips' valid and moved masks.

    Returns ({name: (positions [(H, N_b, 3)] per clip, σ in metres [(H, N_b)] per real clip or None)}, valid,
    moved). Pure per chunk, so forwarding threads run it on several chunks at once.
    """
    batch = collate_clips(chunk).to(device)
    offsets = batch.scene_offsets.tolist()
    spans = [slice(offsets[b], offsets[b + 1]) for b in range(len(chunk))]
    real = any(c.domain == "real" for c in chunk)
    outputs = {}
    for name, model in models.items():
        positions, log_var = strategies.get(name, chunked)(model, batch)
        positions = positions.float().cpu().numpy()
        sigma = None
        if real and log_var is not None:  # σ only where the Spearman pairs of real clips need it
            log_var = log_var.float().cpu().numpy()
            sigma = [sigma_metres(log_var[:, s]) if c.domain == "real" else None for c, s in zip(chunk, spans)]
        outputs[name] = ([positions[:, s] for s in spans], sigma)
    valid = [valid_point_steps(c, cfg) for c in chunk]
    moved = [movers(c.future_positions, c.scene.points, v, cfg.move_threshold) for c, v in zip(chunk, valid)]
    return outputs, valid, moved


def _checked(clips: Iterable[FlowClip], max_clips: int | None) -> Iterable[FlowClip]:
    """The first `max_clips` clips (all when None), each with the ground truth evaluation needs."""
    for n, clip in enumerate(clips):
        if max_clips is not None and n >= max_clips:
            return
        if clip.future_positions is None:
            raise ValueError(f"clip {clip.clip_id}: evaluation needs ground-truth future positions")
        yield clip


@torch.no_grad()
def evaluate_models(
    models: dict[str, nn.Module],
    clips: Iterable[FlowClip],
    cfg: EvalConfig,
    device: torch.device | str = "cpu",
    max_clips: int | None = None,
    expert_filter: ExpertFilter | None = None,
    strategies: dict[str, Strategy] | None = None,
    threads: int = 1,
) -> dict[str, dict[str, Any]]:
    """Evaluate every model on the same clips. Returns {name: summary}, each summary holding l2, l2_moved,
    l2_static, their *_per_step curves, num_clips, num_clips_moved, l2_moved_per_clip and, with an expert
    filter, 'filtered' (the same keys on expert-trusted point-steps only). When 'zero_motion' is among the
    models, every other one also gets 'l2_moved_vs_zero_motion': its l2_moved over zero_motion's with a
    95 % paired bootstrap interval over clips (metrics.ratio_with_ci). When real-domain clips are among the
    clips, each summary holds 'sigma_error_real' = {'spearman', 'pairs', 'clips'}: Spearman correlation of
    predicted σ and actual error over their valid (visible, depth-valid) point-steps (metrics.SigmaErrorPairs).
    Each summary also holds 'by_category'
    and 'by_behaviour': {group: the same keys over that group's clips, with l2 and l2_moved ratios to
    zero_motion on those clips} (eval.groups; clips without the metadata key fall in group 'unknown').

    threads: chunks of `cfg.batch_size` clips forwarded at once, one per thread (pointworld.parallel); the
    chunks and the order the metrics are gathered in do not change, so neither do the results."""
    if not models:
        raise ValueError("models: nothing to evaluate")
    if threads < 1:
        raise ValueError(f"threads: must be >= 1, got {threads}")
    strategies = strategies or {}
    plain = {name: MetricAccumulator() for name in models}
    filtered = {name: MetricAccumulator() for name in models} if expert_filter is not None else None
    groups: dict[str, list[str]] = {key: [] for key in GROUP_KEYS}  # one name per clip, in evaluation order
    sigma_pairs = {name: SigmaErrorPairs() for name in models}
    for model in models.values():
        model.eval()
    forward = functools.partial(_chunk_outputs, models, strategies, cfg, device)
    # chunks of cfg.batch_size clips, `threads` chunks at a time (one per forwarding thread)
    for chunks in _runs(_runs(_checked(clips, max_clips), cfg.batch_size), threads):
        for chunk, (outputs, valid, moved) in zip(chunks, thread_map(forward, chunks, threads)):
            for key in GROUP_KEYS:
                groups[key].extend(clip_group(c.metadata, key) for c in chunk)
            trusted = [expert_filter.mask(c) for c in chunk] if expert_filter is not None else None
            for name, (positions, sigma) in outputs.items():
                for b, clip in enumerate(chunk):
                    errors = point_errors(positions[b], clip.future_positions)
                    plain[name].add(clip_metrics(errors, valid[b], moved[b]), clip.clip_id)
                    if sigma is not None and sigma[b] is not None:
                        sigma_pairs[name].add(sigma[b], errors, valid[b])
                    if filtered is not None:
                        filtered[name].add(clip_metrics(errors, valid[b] & trusted[b], moved[b]), clip.clip_id)
    reference = REFERENCE if REFERENCE in models else None
    by_group = {key: grouped_summaries(plain, groups[key], reference) for key in GROUP_KEYS}
    out = {}
    for name in models:
        out[name] = plain[name].summary()
        if sigma_pairs[name].sigma:
            out[name]["sigma_error_real"] = sigma_pairs[name].summary()
        for key in GROUP_KEYS:
            out[name][f"by_{key}"] = by_group[key][name]
        if filtered is not None:
            out[name]["filtered"] = filtered[name].summary()
        if name != REFERENCE and REFERENCE in models:
            out[name][f"l2_moved_vs_{REFERENCE}"] = ratio_with_ci(
                plain[name].per_clip("moved"), plain[REFERENCE].per_clip("moved"))
    return out
