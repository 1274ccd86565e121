"""Expert-confidence filtering of real evaluation data (supplementary A.8).

An expert model with an uncertainty head, trained only on the evaluation split, predicts a log-variance
s_{t,i} per point and step. Confidence c = 1 / (1 + e^s) ∈ (0, 1) (a monotone map of the variance, so the
quantile cut does not depend on the choice). Over all points and steps of the split, the point-steps whose
variance lies above the `keep_quantile` (0.8) quantile — equivalently confidence below the 0.2 quantile,
so the top 80 % by confidence are kept, as the walkthrough summarises — are low-confidence. For each clip
and step the low-confidence points are voxelised in world coordinates (the views' frame, from
scene.source_points when the pipeline provides it, else scene.points) at the training grid (1.5 cm) and
the voxel sets are cached, one file per clip, so every later evaluation of every model variant reuses
them: a point is filtered out at step t when its t = 0 world position falls in a low-confidence voxel of
step t.

Cache folder: `filter.json` ({format, voxel_size, keep_quantile, threshold, expert, num_clips}) and
`<clip_id>.npz` with `voxels` (M, 4) int64 rows [t, ix, iy, iz].
"""

from __future__ import annotations

import io
import json
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pointworld.atomic import atomic_write_bytes, atomic_write_text
from pointworld.errors import CorruptFileError, reading
from pointworld.types import FlowClip

REBUILD_HINT = "delete the cache folder to rebuild it"

FORMAT = "pointworld-expert-filter-v1"
_OFFSET = 1 << 20  # voxel coordinates in (-2^20, 2^20) pack into 21 bits each


def confidence_from_log_variance(log_variance: np.ndarray) -> np.ndarray:
    """c = 1 / (1 + σ²) with σ² = e^s, elementwise, in (0, 1]."""
    return 1.0 / (1.0 + np.exp(np.clip(log_variance.astype(np.float64), -60, 60)))


def world_points(clip: FlowClip) -> np.ndarray:
    """(N, 3) t = 0 positions in the views' world frame (source_points), or model-frame points if absent."""
    src = clip.scene.source_points
    return src if src is not None else clip.scene.points


def voxel_keys(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """(N,) int64 key of each point's voxel; points (N, 3) in metres."""
    ijk = np.floor(points.astype(np.float64) / voxel_size).astype(np.int64)
    if (np.abs(ijk) >= _OFFSET).any():
        raise ValueError(f"points: coordinates beyond ±{_OFFSET * voxel_size:.0f} m cannot be voxel-keyed")
    return _pack(ijk)


def _pack(ijk: np.ndarray) -> np.ndarray:
    u = ijk + _OFFSET
    return (u[:, 0] << 42) | (u[:, 1] << 21) | u[:, 2]


def low_confidence_voxels(points: np.ndarray, low: np.ndarray, voxel_size: float) -> np.ndarray:
    """(M, 4) int64 unique [t, ix, iy, iz] voxels holding low-confidence points. points (N, 3), low (H, N)."""
    ijk = np.floor(points.astype(np.float64) / voxel_size).astype(np.int64)  # (N, 3)
    t, i = np.nonzero(low)
    rows = np.concatenate([t[:, None], ijk[i]], axis=1)
    return np.unique(rows, axis=0) if len(rows) else np.zeros((0, 4), np.int64)


def keep_mask(points: np.ndarray, voxels: np.ndarray, horizon: int, voxel_size: float) -> np.ndarray:
    """(H, N) bool: True where the point's voxel is not low-confidence at that step."""
    keys = voxel_keys(points, voxel_size)
    keep = np.ones((horizon, len(points)), dtype=bool)
    for t in range(horizon):
        low = voxels[voxels[:, 0] == t, 1:]
        if len(low):
            keep[t] = ~np.isin(keys, _pack(low))
    return keep


class ExpertFilter:
    """Cached low-confidence voxel sets of an evaluation split, reusable across models."""

    def __init__(self, cache_dir: str | Path) -> None:
        self.cache_dir = Path(cache_dir)
        meta_path = self.cache_dir / "filter.json"
        if not meta_path.is_file():
            raise FileNotFoundError(f"filter cache: no {meta_path}; build it with an expert checkpoint first")
        with reading(meta_path, "filter cache JSON", hint=REBUILD_HINT):
            self.meta = json.loads(meta_path.read_text(encoding="utf-8"))
            fmt = self.meta.get("format")
            if fmt == FORMAT:
                self.voxel_size = float(self.meta["voxel_size"])
        if fmt != FORMAT:
            raise CorruptFileError(meta_path, f"unknown filter cache format {fmt!r}, expected {FORMAT!r}")

    def voxels(self, clip_id: str) -> np.ndarray:
        path = self.cache_dir / f"{clip_id}.npz"
        if not path.is_file():
            raise ValueError(f"filter cache: clip {clip_id!r} has no cached mask in {self.cache_dir}")
        with reading(path, "filter cache mask", hint=REBUILD_HINT):
            with np.load(path, allow_pickle=False) as data:
                return data["voxels"]

    def mask(self, clip: FlowClip) -> np.ndarray:
        """(H, N) bool: which point-steps of `clip` the expert trusts."""
        return keep_mask(world_points(clip), self.voxels(clip.clip_id), clip.horizon, self.voxel_size)


def build_expert_filter(
    predict_log_variance: Callable[[list[FlowClip]], list[np.ndarray]],
    clips: Iterable[FlowClip],
    cache_dir: str | Path,
    keep_quantile: float = 0.8,
    voxel_size: float = 0.015,
    expert: str = "",
    batch_size: int = 4,
) -> ExpertFilter:
    """Run the expert over `clips`, cut at the quantile, write the per-clip voxel sets, return the filter.

    predict_log_variance: maps a list of clips to their (H, N_b) log-variances; the quantile is taken over
    every point and step of every clip.
    """
    if not 0 < keep_quantile <= 1:
        raise ValueError(f"keep_quantile: must lie in (0, 1], got {keep_quantile}")
    kept: list[tuple[str, np.ndarray, np.ndarray]] = []  # (clip_id, world points, confidence (H, N))
    pending: list[FlowClip] = []

    def flush() -> None:
        for clip, s in zip(pending, predict_log_variance(pending)):
            kept.append((clip.clip_id, world_points(clip), confidence_from_log_variance(s)))
        pending.clear()

    for clip in clips:
        pending.append(clip)
        if len(pending) == batch_size:
            flush()
    if pending:
        flush()
    if not kept:
        raise ValueError("filter: no evaluation clips to build the expert filter from")
    ids = [k[0] for k in kept]
    if len(set(ids)) != len(ids) or any(not i for i in ids):
        raise ValueError("filter: evaluation clips need unique, non-empty clip_ids to cache masks")
    threshold = float(np.quantile(np.concatenate([c.ravel() for _, _, c in kept]), 1.0 - keep_quantile))
    cache = Path(cache_dir)
    cache.mkdir(parents=True, exist_ok=True)
    for clip_id, points, conf in kept:
        buf = io.BytesIO()
        np.savez(buf, voxels=low_confidence_voxels(points, conf < threshold, voxel_size))
        atomic_write_bytes(cache / f"{clip_id}.npz", buf.getvalue())
    meta: dict[str, Any] = {
        "format": FORMAT,
        "voxel_size": voxel_size,
        "keep_quantile": keep_quantile,
        "threshold": threshold,
        "expert": expert,
        "num_clips": len(kept),
    }
    atomic_write_text(cache / "filter.json", json.dumps(meta, indent=2))
    return ExpertFilter(cache)


def model_log_variance_fn(model: torch.nn.Module, device: torch.device) -> Callable[[list[FlowClip]], list[np.ndarray]]:
    """Adapter: a world model -> predict_log_variance for build_expert_filter."""
    from pointworld.data.collate import collate_clips

    @torch.no_grad()
    def run(clips: list[FlowClip]) -> list[np.ndarray]:
        batch = collate_clips(clips).to(device)
        _, s = model(batch)
        s = s.float().cpu().numpy()
        off = batch.scene_offsets.tolist()
        return [s[:, off[b] : off[b + 1]] for b in range(len(clips))]

    return run
