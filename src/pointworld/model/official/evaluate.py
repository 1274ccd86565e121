"""Evaluating a converted release checkpoint on shards, one clip per forward, with our A.8 metrics.

The released model needs the camera images (DINOv3 features) and the release's own preprocessing, which
our PackedBatch path does not carry, so `pointworld eval` hands converted checkpoints to this module.
Clips come from official-layout shards (data/official_shards.py) or from our shards holding DROID-robot
clips (exported to the official layout in memory). Each clip goes through model/official/pipeline.py;
errors are taken on the frames t = 1..H of visible, depth-valid points, in the centred frame, for the model
and for the zero-motion baseline on the same points.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pointworld.data.official_shards import (
    OfficialClip,
    from_raw_clip,
    is_official_layout,
    official_shard_files,
    read_official_shard,
)
from pointworld.eval.metrics import MetricAccumulator, clip_metrics, movers, point_errors, ratio_with_ci
from pointworld.model.official.convert import load_converted
from pointworld.model.official.pipeline import release_sample, robot_points


def official_clips(data: str | Path) -> Iterator[OfficialClip]:
    """Records of an official WDS folder/file, or of our shard folder (DROID-robot clips only)."""
    if is_official_layout(data):
        for path in official_shard_files(data):
            yield from read_official_shard(path)
        return
    from pointworld.data.shards import read_shards

    for clip in read_shards(data):
        yield from_raw_clip(clip)


@torch.no_grad()
def evaluate_official(checkpoint: str | Path, data: str | Path, max_clips: int | None = None,
                      num_cameras: int | None = None, move_threshold: float = 0.01,
                      device: str = "cpu", vit_precision: str = "fp32") -> dict[str, Any]:  # fmt: skip
    """Summary of the model and zero_motion on the clips of `data` (see module); also seconds per forward.

    vit_precision: 'fp32' (exact) or 'bf16'/'auto' (the frozen ViT under bf16 autocast; the rest stays fp32).
    """
    if vit_precision not in ("fp32", "bf16", "auto"):
        raise ValueError(f"precision: expected fp32, bf16 or auto, got {vit_precision!r}")
    model = load_converted(checkpoint, device)
    model.vit_dtype = None if vit_precision == "fp32" else torch.bfloat16
    cams = (2, 2) if num_cameras is None else (num_cameras, num_cameras)
    acc = {"model": MetricAccumulator(), "zero_motion": MetricAccumulator()}
    seconds, points = [], []
    for n, clip in enumerate(official_clips(data)):
        if max_clips is not None and n >= max_clips:
            break
        rp, rn = robot_points(clip)
        sample = release_sample(clip, rp, rn, model.cfg.grid_size, cams, domain=model.real_domain)
        inputs = sample.inputs
        start = time.perf_counter()
        out = model(_to(inputs, device))
        seconds.append(time.perf_counter() - start)
        points.append(int(inputs.scene_coord0.shape[0]))
        gt, x0 = sample.flows[1:], sample.flows[0]
        valid = sample.visibility[1:] & sample.depth_valid[0][None]
        moved = movers(gt, x0, valid, move_threshold)
        pred = out["scene_flows"][1:].float().cpu().numpy()
        acc["model"].add(clip_metrics(point_errors(pred, gt), valid, moved), clip.key)
        still = np.broadcast_to(x0, gt.shape)
        acc["zero_motion"].add(clip_metrics(point_errors(still, gt), valid, moved), clip.key)
    if acc["model"].num_clips == 0:
        raise ValueError(f"--data {data}: no clips")
    result = {name: a.summary() for name, a in acc.items()}
    result["model"]["l2_moved_vs_zero_motion"] = ratio_with_ci(acc["model"].per_clip("moved"),
                                                               acc["zero_motion"].per_clip("moved"))  # fmt: skip
    result["model"]["seconds_per_forward"] = float(np.mean(seconds))
    result["model"]["scene_points_per_clip"] = float(np.mean(points))
    return result


def _to(x, device: str):
    if device == "cpu":
        return x
    from dataclasses import fields, replace

    return replace(
        x, **{f.name: getattr(x, f.name).to(device) for f in fields(x) if torch.is_tensor(getattr(x, f.name))}
    )


def run_release_eval(args) -> int:
    """`pointworld eval --checkpoint CONVERTED --data SHARDS`: the release model and zero_motion (JSON/lines)."""
    from pointworld.reporting import emit

    given = {"--baselines": args.baselines, "--expert-checkpoint": args.expert_checkpoint,
             "--filter-cache": args.filter_cache, "--window": args.window,
             "--threads": getattr(args, "threads", None)}  # fmt: skip
    unsupported = [flag for flag, value in given.items() if value]
    if unsupported:
        raise ValueError(f"{', '.join(unsupported)}: not available for a converted release checkpoint (zero_motion "
                         "is always reported beside it; its clips are forwarded one at a time, on torch's own "
                         "threads)")  # fmt: skip
    num_cameras = args.num_cameras if isinstance(args.num_cameras, int) else None
    device = args.device or "cpu"
    precision = getattr(args, "precision", "fp32")
    results = evaluate_official(args.checkpoint, args.data, args.max_clips, num_cameras, args.move_threshold, device,
                                precision)  # fmt: skip
    out = {"data": str(args.data), "checkpoint": str(args.checkpoint), "model": "official", "vit_precision": precision,
           **results.pop("model"),
           "baselines": results}  # fmt: skip
    emit(out, args.json)
    return 0
