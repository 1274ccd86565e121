"""`pointworld eval`: A.8 metrics of a trained model and the baselines on a shard folder.

    pointworld eval --checkpoint RUN --data DIR [--baselines zero_motion,gripper_follow,gbnd \
        [--gbnd-checkpoint GBND_RUN]] [--expert-checkpoint EXPERT_RUN --filter-cache DIR] \
        [--window W] [--num-cameras K] [--max-clips N] [--json]

JSON: the model's l2, l2_moved, l2_static, *_per_step curves and num_clips at the top level, and
`baselines: {name: same keys}`; with an expert filter each block also holds `filtered: {same keys}`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pointworld.config import EvalConfig, PreprocessConfig, run_preprocess_config
from pointworld.data.opening import camera_count
from pointworld.reporting import emit

if TYPE_CHECKING:
    import torch


def register(sub: argparse._SubParsersAction) -> None:
    d = EvalConfig()
    p = sub.add_parser("eval", help="evaluate a checkpoint and baselines with the paper's metrics")
    p.add_argument("--checkpoint", help="trained model: checkpoint file or run folder")
    p.add_argument("--data", required=True, help="evaluation shard folder")
    p.add_argument("--baselines", default="", help="comma list of zero_motion, gripper_follow, gbnd")
    p.add_argument("--gbnd-checkpoint",
                   help="trained GBND baseline (checkpoint file or run folder); default: the shipped one")
    p.add_argument("--expert-checkpoint", help="expert model for confidence filtering (A.8)")
    p.add_argument("--filter-cache", help="folder of cached expert low-confidence voxel sets (built if absent)")
    p.add_argument("--window", type=int, default=None,
                   help="sliding-window inference: keep W steps per model call (A.2); default chunked")
    p.add_argument("--num-cameras", type=camera_count, default=None,
                   help="evaluate with the first K cameras of each clip, or 'random' (A.3)")
    p.add_argument("--max-clips", type=int, default=None)
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument("--move-threshold", type=float, default=d.move_threshold)
    p.add_argument("--gripper-radius", type=float, default=d.gripper_follow_radius)
    p.add_argument("--device", choices=("cpu", "cuda"), default=None)
    p.add_argument("--precision", choices=("fp32", "bf16", "auto"), default="fp32",
                   help="bf16 autocast of the learned models' forwards (a CPU needs AMX / AVX-512 BF16); auto = bf16 "
                        "where supported")
    p.add_argument("--threads", type=int, default=None,
                   help="chunks of --batch-size clips forwarded at once, one per thread, one torch thread each on a "
                   "2-core CPU (default: the available CPUs, at most 8, on CPU; 1 on a GPU); the metrics do not "
                   "change. 2 threads on 2 cores: the shipped model's forwards 1.5x faster than one forward on "
                   "torch's two intra-op threads, a whole eval 1.07-1.26x")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run_eval)


def shipped_gbnd_checkpoint() -> Path | None:
    """The GBND baseline shipped beside the model (pointworld/checkpoints/gbnd), or None when absent."""
    from importlib.resources import files

    path = Path(str(files("pointworld") / "checkpoints" / "gbnd" / "model.safetensors"))
    return path if path.is_file() else None


def _baseline_names(text: str) -> list[str]:
    from pointworld.model.baselines import BASELINE_NAMES

    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in BASELINE_NAMES]
    if unknown:
        raise ValueError(f"--baselines: unknown {unknown}; choose from {list(BASELINE_NAMES)}")
    return names


def _clips(args: argparse.Namespace, preprocess: PreprocessConfig):
    from pointworld.data.opening import open_shards

    return iter(open_shards(args.data, train=False, seed=0, num_cameras=args.num_cameras, augment=False,
                            preprocess=preprocess))


def _expert_filter(args: argparse.Namespace, cfg: EvalConfig, device: torch.device, preprocess: PreprocessConfig):
    from pointworld.eval.expert_filter import ExpertFilter, build_expert_filter, model_log_variance_fn
    from pointworld.model.checkpoints import load_trained_model
    from pointworld.model.inference import weights_file

    if not args.filter_cache:
        if args.expert_checkpoint:
            raise ValueError("--expert-checkpoint: also give --filter-cache (where the masks are cached)")
        return None
    meta_path = Path(args.filter_cache) / "filter.json"
    if meta_path.is_file():
        from pointworld.errors import reading
        from pointworld.eval.expert_filter import REBUILD_HINT

        with reading(meta_path, "filter cache JSON", hint=REBUILD_HINT):
            cached = json.loads(meta_path.read_text(encoding="utf-8"))
            expert = cached["expert"]
        wanted = str(weights_file(args.expert_checkpoint)) if args.expert_checkpoint else expert
        if cached.get("expert") == wanted and cached.get("voxel_size") == cfg.expert_voxel_size:
            return ExpertFilter(args.filter_cache)  # reuse the masks across models
    if not args.expert_checkpoint:
        raise ValueError(f"--filter-cache: {args.filter_cache} has no usable masks; give --expert-checkpoint")
    expert, _ = load_trained_model(args.expert_checkpoint, device)
    return build_expert_filter(
        model_log_variance_fn(expert, device), _clips(args, preprocess), args.filter_cache,
        keep_quantile=cfg.expert_keep_quantile, voxel_size=cfg.expert_voxel_size,
        expert=str(weights_file(args.expert_checkpoint)), batch_size=cfg.batch_size,
    )


def run_eval(args: argparse.Namespace) -> int:
    from pointworld.eval.runner import evaluate_models, make_strategy
    from pointworld.model.baselines import build_parameter_free_baseline
    from pointworld.model.checkpoints import load_trained_model

    if args.batch_size < 1:
        raise ValueError(f"--batch-size: must be at least 1, got {args.batch_size}")
    if args.max_clips is not None and args.max_clips < 1:
        raise ValueError(f"--max-clips: must be at least 1, got {args.max_clips}")
    if not args.move_threshold >= 0:
        raise ValueError(f"--move-threshold: must be a non-negative distance in metres, got {args.move_threshold}")
    if not args.gripper_radius > 0:
        raise ValueError(f"--gripper-radius: must be a positive distance in metres, got {args.gripper_radius}")
    if args.window is not None and args.window < 1:
        raise ValueError(f"--window: must be at least 1, got {args.window}")
    if args.threads is not None and args.threads < 1:
        raise ValueError(f"--threads: expected at least 1, got {args.threads}")
    from pointworld.model.official.convert import is_converted_checkpoint

    if args.checkpoint and is_converted_checkpoint(args.checkpoint):  # a converted release checkpoint (issue 12)
        from pointworld.model.official.evaluate import run_release_eval

        return run_release_eval(args)
    cfg = EvalConfig(move_threshold=args.move_threshold, gripper_follow_radius=args.gripper_radius,
                     batch_size=args.batch_size)
    import torch

    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    baselines = _baseline_names(args.baselines)
    if not args.checkpoint and not baselines:
        raise ValueError("--checkpoint: give a trained model, --baselines, or both")
    if "gbnd" in baselines and not args.gbnd_checkpoint:
        args.gbnd_checkpoint = shipped_gbnd_checkpoint()
        if args.gbnd_checkpoint is None:
            raise ValueError("--baselines gbnd: no shipped GBND checkpoint in this install; give --gbnd-checkpoint "
                             "(train one with `pointworld train --model gbnd`)")

    models, strategies, info = {}, {}, {}
    train_config = None  # the preprocessing of the evaluated run applies to every model (same clips for all)
    if args.checkpoint:
        model, meta = load_trained_model(args.checkpoint, device)
        models["model"], strategies["model"] = model, make_strategy(model, args.window)
        info = {"checkpoint": str(args.checkpoint), "model": meta["model"]["name"], "train_step": meta.get("step")}
        train_config = meta.get("train_config")
    for name in baselines:
        if name == "gbnd":
            models[name], gbnd_meta = load_trained_model(args.gbnd_checkpoint, device)
            info["gbnd_checkpoint"] = str(args.gbnd_checkpoint)
            if not args.checkpoint:
                train_config = gbnd_meta.get("train_config")
        else:
            models[name] = build_parameter_free_baseline(name, cfg.gripper_follow_radius).to(device)
    preprocess = run_preprocess_config(train_config)
    expert_filter = _expert_filter(args, cfg, device, preprocess)

    from pointworld.model.precision import autocast, resolve_precision
    from pointworld.parallel import default_threads

    try:
        precision = resolve_precision(getattr(args, "precision", "fp32"), device)
    except ValueError as exc:
        raise ValueError(f"--{exc}") from None
    with autocast(precision, device):  # the model's outputs (and so the metrics) stay float32
        results = evaluate_models(models, _clips(args, preprocess), cfg, device, max_clips=args.max_clips,
                                  expert_filter=expert_filter, strategies=strategies,
                                  threads=args.threads or default_threads(device))
    if next(iter(results.values()))["num_clips"] == 0:
        raise ValueError(f"--data {args.data}: no evaluation clips (make some with `pointworld sim generate`)")
    out: dict[str, Any] = {"data": str(args.data), **info}
    if "model" in results:
        out.update(results.pop("model"))
    if args.window is not None:
        out["window"] = args.window
    if args.num_cameras is not None:
        out["num_cameras"] = args.num_cameras
    out["preprocess"] = {"voxel_size": preprocess.voxel_size, "max_scene_points": preprocess.max_scene_points}
    out["precision"] = precision
    out["baselines"] = results
    emit(out, args.json)
    return 0
