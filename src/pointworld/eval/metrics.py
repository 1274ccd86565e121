"""Evaluation metrics of supplementary A.8: per-point, per-step ℓ2 on all, moved and static points.

For one clip with per-point errors e_{t,i} = ‖P̂_{t,i} − P_{t,i}‖ and valid sets V_t:

    ℓ2 = (1 / |T'|) Σ_{t ∈ T'} (1 / |V_t|) Σ_{i ∈ V_t} e_{t,i}

where T' are the steps with a non-empty V_t (a step with no valid point has no error to average).
Moved and static ℓ2 restrict V_t to the clip's movers / non-movers: a point is a mover when its
ground-truth displacement from t = 0 exceeds a small threshold at any of its valid steps. Dataset
numbers are the mean of the per-clip numbers over the clips where they are defined ("per-sequence
losses aggregated into dataset-level summaries"); per-step curves average each step over clips.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from pointworld.config import EvalConfig
    from pointworld.types import FlowClip

SPLITS: tuple[str, ...] = ("all", "moved", "static")


def sigma_metres(log_variance: np.ndarray) -> np.ndarray:
    """Predicted σ in metres, same shape as `log_variance` (the model's log-variance of residuals in units of
    the loss's residual scale: σ = scale · e^{s/2}). s is clamped to the loss's [log_var_min, log_var_max], the
    only range training ever sees (outside it the loss is flat), so an untrained head reads at most ~55 cm."""
    from pointworld.config import LossConfig

    cfg = LossConfig()
    s = np.clip(np.asarray(log_variance, dtype=np.float64), cfg.log_var_min, cfg.log_var_max)
    return cfg.residual_scale * np.exp(0.5 * s)


def valid_point_steps(clip: FlowClip, cfg: EvalConfig) -> np.ndarray:
    """(H, N) bool point-steps the metrics count: depth-valid points, visible at that step (simulation: all
    depth-valid points, when cfg.sim_use_all_points)."""
    depth = clip.scene.depth_valid[None, :]
    if clip.domain == "sim" and cfg.sim_use_all_points:
        return np.broadcast_to(depth, clip.visibility.shape).copy()
    return clip.visibility & depth


def point_errors(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """(H, N) Euclidean error per point and step; pred and gt are (H, N, 3)."""
    if pred.shape != gt.shape or pred.ndim != 3 or pred.shape[-1] != 3:
        raise ValueError(f"pred: expected shape {gt.shape} matching gt (H, N, 3), got {pred.shape}")
    return np.linalg.norm(pred.astype(np.float64) - gt.astype(np.float64), axis=-1)


def movers(gt: np.ndarray, x0: np.ndarray, valid: np.ndarray, threshold: float) -> np.ndarray:
    """(N,) bool: GT displacement from x0 exceeds `threshold` at some valid step. gt (H, N, 3), x0 (N, 3)."""
    displacement = np.linalg.norm(gt - x0[None], axis=-1)  # (H, N)
    return (np.where(valid, displacement, 0.0) > threshold).any(axis=0)


def per_step_means(errors: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(H,) mean error over the valid points of each step; NaN for a step with no valid point."""
    count = valid.sum(axis=1)
    total = np.where(valid, errors, 0.0).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def _nanmean(values: np.ndarray, axis: int | None = None) -> Any:
    """Mean ignoring NaN; NaN (not a warning) where nothing is defined."""
    values = np.asarray(values, dtype=np.float64)
    finite = ~np.isnan(values)
    count = finite.sum(axis=axis)
    total = np.where(finite, values, 0.0).sum(axis=axis)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def clip_metrics(errors: np.ndarray, valid: np.ndarray, moved: np.ndarray) -> dict[str, np.ndarray]:
    """Per-step curves of one clip: {'all' | 'moved' | 'static': (H,) with NaN where undefined}.

    errors: (H, N) point errors; valid: (H, N) bool valid point-steps; moved: (N,) bool movers.
    """
    return {
        "all": per_step_means(errors, valid),
        "moved": per_step_means(errors, valid & moved[None]),
        "static": per_step_means(errors, valid & ~moved[None]),
    }


@dataclass
class MetricAccumulator:
    """Collects per-clip curves and summarises them into the dataset-level JSON keys."""

    curves: dict[str, list[np.ndarray]] = field(default_factory=lambda: {s: [] for s in SPLITS})
    clip_ids: list[str] = field(default_factory=list)  # one per added clip, in order ('' when not given)

    def add(self, clip: dict[str, np.ndarray], clip_id: str = "") -> None:
        for split in SPLITS:
            self.curves[split].append(np.asarray(clip[split], dtype=np.float64))
        self.clip_ids.append(clip_id)

    @property
    def num_clips(self) -> int:
        return len(self.curves["all"])

    def per_clip(self, split: str) -> np.ndarray:
        """(clips,) the per-clip number of `split` (its mean over steps), NaN where the clip has none."""
        if not self.curves[split]:
            return np.zeros(0)
        return np.array([_nanmean(c) for c in self.curves[split]], dtype=np.float64)

    def summary(self) -> dict[str, Any]:
        """{'l2', 'l2_moved', 'l2_static' (floats, NaN if undefined), their '_per_step' lists, 'num_clips',
        'num_clips_moved' (clips with at least one mover), 'l2_per_clip', 'l2_moved_per_clip',
        'l2_static_per_clip' (None where undefined) and 'clip_ids' (the clips of those lists, in order)}."""
        out: dict[str, Any] = {}
        for split in SPLITS:
            key = "l2" if split == "all" else f"l2_{split}"
            if not self.curves[split]:
                out[key], out[f"{key}_per_step"] = float("nan"), []
                continue
            stack = np.stack(self.curves[split])  # (clips, H)
            out[key] = float(_nanmean(np.array([_nanmean(c) for c in stack])))
            out[f"{key}_per_step"] = [float(v) for v in _nanmean(stack, axis=0)]
        out["num_clips"] = self.num_clips
        out["num_clips_moved"] = int(sum(not np.isnan(c).all() for c in self.curves["moved"]))
        for split in SPLITS:
            key = "l2" if split == "all" else f"l2_{split}"
            out[f"{key}_per_clip"] = [None if np.isnan(v) else float(v) for v in self.per_clip(split)]
        out["clip_ids"] = list(self.clip_ids)
        return out


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman rank correlation of two (M,) samples: Pearson's r of their ranks, ties given their average
    rank. NaN when M < 2 or either sample is constant (no ranking to compare)."""
    from scipy.stats import rankdata

    a, b = np.asarray(a, dtype=np.float64).ravel(), np.asarray(b, dtype=np.float64).ravel()
    if a.shape != b.shape:
        raise ValueError(f"spearman: samples of different sizes {a.shape} and {b.shape}")
    if len(a) < 2:
        return float("nan")
    ra, rb = rankdata(a) - (len(a) + 1) / 2, rankdata(b) - (len(b) + 1) / 2
    denom = np.sqrt((ra * ra).sum() * (rb * rb).sum())
    return float((ra * rb).sum() / denom) if denom > 0 else float("nan")


@dataclass
class SigmaErrorPairs:
    """(predicted σ, actual error) of the valid point-steps of real-domain clips, pooled over clips, for the
    uncertainty metric: does a larger predicted σ go with a larger error? (Spearman, rank-based, so the
    σ scale does not matter.) Simulated clips are left out: A.7 trains σ only on real data."""

    sigma: list[np.ndarray] = field(default_factory=list)
    error: list[np.ndarray] = field(default_factory=list)

    def add(self, sigma: np.ndarray, errors: np.ndarray, valid: np.ndarray) -> None:
        """sigma, errors, valid: (H, N) of one clip."""
        self.sigma.append(np.asarray(sigma, dtype=np.float64)[valid])
        self.error.append(np.asarray(errors, dtype=np.float64)[valid])

    def summary(self) -> dict[str, Any]:
        """{'spearman': float (None if undefined), 'pairs': point-steps, 'clips': real clips}."""
        s = np.concatenate(self.sigma) if self.sigma else np.zeros(0)
        e = np.concatenate(self.error) if self.error else np.zeros(0)
        r = spearman(s, e)
        return dict(spearman=None if np.isnan(r) else r, pairs=int(len(s)), clips=len(self.sigma))


def ratio_with_ci(
    values: np.ndarray, reference: np.ndarray, resamples: int = 2000, level: float = 0.95, seed: int = 0
) -> dict[str, Any]:
    """mean(values) / mean(reference) over the clips where both are defined, with a paired bootstrap interval.

    values, reference: (clips,) per-clip numbers of two models on the same clips (NaN = undefined). The
    interval resamples clips with replacement (both models together) and takes the central `level` share
    of the resampled ratios; it shows how much the ratio depends on which clips were drawn. Returns
    {'ratio', 'ci': [low, high], 'level', 'num_clips'}; the ratio is NaN when no clip has both numbers.
    """
    values, reference = np.asarray(values, dtype=np.float64), np.asarray(reference, dtype=np.float64)
    if values.shape != reference.shape or values.ndim != 1:
        raise ValueError(f"values: expected one number per clip like reference {reference.shape}, got {values.shape}")
    both = ~np.isnan(values) & ~np.isnan(reference)
    a, b = values[both], reference[both]
    if len(a) == 0 or b.sum() <= 0:
        return {"ratio": float("nan"), "ci": [float("nan"), float("nan")], "level": level, "num_clips": int(len(a))}
    draws = np.random.default_rng(seed).integers(0, len(a), size=(resamples, len(a)))
    with np.errstate(invalid="ignore", divide="ignore"):
        ratios = a[draws].sum(axis=1) / b[draws].sum(axis=1)
    tail = 100 * (1 - level) / 2
    low, high = np.nanpercentile(ratios, [tail, 100 - tail])
    return {"ratio": float(a.sum() / b.sum()), "ci": [float(low), float(high)], "level": level,
            "num_clips": int(len(a))}
