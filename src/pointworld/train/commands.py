"""`pointworld train`: train a world model (PointWorld or the GBND baseline) on shard folders.

    pointworld train --preset tiny --data SIM_DIR [REAL_DIR ...] [--domain-weights 0.5 0.5] \
        [--eval-data DIR] --out RUN [--steps N] [--batch-size B] [--model gbnd] ...

Multi-process: `pointworld train ... --processes P` on one machine (it starts torchrun itself, train/launch.py),
or `torchrun --nproc-per-node P -m pointworld.cli train ...` (gloo on CPU, NCCL on GPU; multi-node through
torchrun's own flags). Rerunning the same command resumes from RUN's newest checkpoint.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING

from pointworld.config import (
    DISTANCE_CACHE_MB,
    MODEL_NAMES,
    ROLLOUTS,
    GBNDConfig,
    LossConfig,
    TrainConfig,
    run_preprocess_config,
)
from pointworld.data.opening import camera_count, open_shards
from pointworld.reporting import emit

if TYPE_CHECKING:  # the parser is built without scipy and torch (tests/test_cli.py)
    from pointworld.data.distance_cache import DistanceCache
    from pointworld.train.distributed import DistInfo


def default_workers() -> int:
    """--workers default: one DataLoader worker where this process may run on 2 or more CPUs, else none.

    The worker reads, decodes and prepares clips (PointWorld's robot distances) beside the training step, and the
    model is the same step for step (train/data.py). Measured on 2 cores with the stage-5 flags: a lone training
    took 1.17-1.27x fewer seconds per step, and two trainings side by side (the recipe's) lost nothing."""
    from pointworld.parallel import available_cpus

    return 1 if available_cpus() >= 2 else 0


def register(sub: argparse._SubParsersAction) -> None:
    d = TrainConfig()
    p = sub.add_parser("train", help="train a world model on shard folders (resumes automatically)")
    p.add_argument("--data", nargs="+", required=True, help="training shard folder(s), one source each")
    p.add_argument("--out", required=True, help="run folder (checkpoints, logs, final model)")
    p.add_argument("--eval-data", help="shard folder evaluated periodically and at the end")
    p.add_argument("--model", choices=MODEL_NAMES, default=d.model)
    p.add_argument("--preset", default=d.preset, help="PointWorld model preset (tiny, small, base, large)")
    p.add_argument("--steps", type=int, default=d.steps)
    p.add_argument("--batch-size", type=int, default=d.batch_size, help="global batch size (all processes)")
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--weight-decay", type=float, default=d.weight_decay)
    p.add_argument("--grad-clip", type=float, default=d.grad_clip)
    p.add_argument("--warmup-steps", type=int, default=d.warmup_steps)
    p.add_argument("--domain-weights", type=float, nargs="+", default=None,
                   help="sampling weight per --data folder (mixed-domain sampling)")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--workers", type=int, default=default_workers(),
                   help="DataLoader workers per process (default: 1 where the process may use 2+ CPUs, else 0; 0 "
                        "reads clips in the training process)")  # fmt: skip
    p.add_argument("--distance-cache-mb", type=int, default=DISTANCE_CACHE_MB, metavar="MB",
                   help="disk budget of the run's robot-distance cache, <out>/cache/robot_distance (default "
                        f"{DISTANCE_CACHE_MB}; 0: none): each clip's Table-2 kd-tree distances are computed on its "
                        "first visit and read back on later ones, whatever the augmentation")  # fmt: skip
    p.add_argument("--processes", type=int, default=1,
                   help="train as this many local DDP processes (torchrun --standalone, one torch thread each "
                        "on CPU): the same run to float rounding, and how one training uses several CPU cores; "
                        "--batch-size must divide by it; resume with the same count")
    p.add_argument("--log-every", type=int, default=d.log_every)
    p.add_argument("--checkpoint-every", type=int, default=d.checkpoint_every)
    p.add_argument("--keep-checkpoints", type=int, default=d.keep_checkpoints)
    p.add_argument("--eval-every", type=int, default=d.eval_every)
    p.add_argument("--eval-max-clips", type=int, default=d.eval_max_clips)
    g = GBNDConfig()
    p.add_argument("--gbnd-hidden", type=int, default=g.hidden, help="GBND baseline: embedding width")
    p.add_argument("--gbnd-rounds", type=int, default=g.rounds, help="GBND baseline: message-passing rounds")
    p.add_argument("--rollout", choices=ROLLOUTS, default=d.rollout, help="A.2 training rollout")
    p.add_argument("--self-feeding-warmup", type=int, default=d.self_feeding_warmup)
    p.add_argument("--num-cameras", type=camera_count, default=None,
                   help="fuse this many cameras per clip, or 'random' (A.3); default all")
    p.add_argument("--voxel-size", type=float, default=None,
                   help="preprocessing: voxel size in metres (default Table 1's 0.015); recorded with the run")
    p.add_argument("--max-scene-points", type=int, default=None,
                   help="preprocessing: scene point cap (default Table 1's 12000); recorded with the run")
    p.add_argument("--displacement-scale", type=float, default=None,
                   help="fixed output scale of the displacement head in metres (default: fitted RMS of the "
                        "ground-truth displacements)")
    p.add_argument("--robot-follow-features", action="store_true",
                   help="PointWorld: add each scene point's nearest-robot-point motion to its inputs (grasp signal)")
    p.add_argument("--robot-follow-gate", action="store_true",
                   help="PointWorld: add a learned gate times that motion to the predicted displacement")
    p.add_argument("--robot-follow-gate-inputs", action="store_true",
                   help="PointWorld: the gate also reads the raw scene features (robot distances, openness) "
                        "through a small MLP; needs --robot-follow-gate")
    p.add_argument("--robot-follow-mixture", action="store_true",
                   help="PointWorld: displacement = g * follow + (1 - g) * head instead of head + g * follow, so "
                        "carried points copy the robot's motion exactly; needs --robot-follow-gate")
    p.add_argument("--gate-loss-weight", type=float, default=LossConfig().gate_weight,
                   help="weight of the auxiliary gate loss (BCE against the share of the robot's motion the "
                        "ground truth follows; needs --robot-follow-gate); 0 = off")
    p.add_argument("--gate-balanced", action="store_true",
                   help="gate loss: the followed and the not-followed share each carry half of a clip's weight "
                        "(needs --gate-loss-weight > 0)")
    p.add_argument("--motion-gate", action="store_true",
                   help="PointWorld: multiply the head's displacement by a learned 'has it moved yet' gate")
    p.add_argument("--motion-loss-weight", type=float, default=LossConfig().motion_weight,
                   help="weight of the motion gate's auxiliary BCE (needs --motion-gate); 0 = off")
    p.add_argument("--robot-token-cell", type=float, default=0.0,
                   help="PointWorld: robot points of one step sharing a cell of this edge (metres) become one "
                        "backbone token (e.g. 0.015, the grid); 0 = one token per robot point")
    p.add_argument("--init-from", default=None,
                   help="warm start a fresh run from this checkpoint (file or run folder); see train.warm_start")
    p.add_argument("--no-augment", action="store_true", help="disable Table 1 augmentations")
    p.add_argument("--no-amp", action="store_true", help="disable bf16 autocast on GPU")
    p.add_argument("--precision", choices=("fp32", "bf16"), default="fp32",
                   help="bf16: autocast on CPU too (needs AMX / AVX-512 BF16; measured no faster than fp32 for "
                        "training on one thread, see benchmarks/ptv3.py)")
    p.add_argument("--device", choices=("cpu", "cuda"), default=None, help="default: cuda when available")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(func=run_train)


def _precision(args: argparse.Namespace) -> str:
    """--precision checked against the training device (ValueError naming the missing CPU feature)."""
    import torch

    from pointworld.model.precision import resolve_precision

    device = getattr(args, "device", None) or ("cuda" if torch.cuda.is_available() else "cpu")
    try:
        return resolve_precision(getattr(args, "precision", "fp32"), device)
    except ValueError as exc:
        raise ValueError(f"--{exc}") from None


def _distance_cache(cfg: TrainConfig, out: str) -> DistanceCache | None:
    """The run's robot-distance cache (<out>/cache/robot_distance), or None: off, or a model that reads no
    distances (GBND)."""
    if cfg.distance_cache_mb == 0 or cfg.model != "pointworld":
        return None
    from pointworld.data.distance_cache import DistanceCache

    return DistanceCache(Path(out) / "cache" / "robot_distance", max_bytes=cfg.distance_cache_mb << 20)


def _config(args: argparse.Namespace) -> TrainConfig:
    for name in ("steps", "batch_size", "log_every", "checkpoint_every", "keep_checkpoints"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')}: must be at least 1, got {getattr(args, name)}")
    for name in ("warmup_steps", "eval_every", "workers", "self_feeding_warmup"):
        if getattr(args, name) < 0:
            raise ValueError(f"--{name.replace('_', '-')}: must be non-negative, got {getattr(args, name)}")
    for name in ("lr", "grad_clip"):
        if not getattr(args, name) > 0:
            raise ValueError(f"--{name.replace('_', '-')}: must be positive, got {getattr(args, name)}")
    if not args.weight_decay >= 0:
        raise ValueError(f"--weight-decay: must be non-negative, got {args.weight_decay}")
    if args.eval_max_clips < 1:
        raise ValueError(f"--eval-max-clips: must be at least 1, got {args.eval_max_clips}")
    for name in ("voxel_size", "displacement_scale"):
        value = getattr(args, name)
        if value is not None and not value > 0:
            raise ValueError(f"--{name.replace('_', '-')}: must be a positive length in metres, got {value}")
    if args.max_scene_points is not None and args.max_scene_points < 1:
        raise ValueError(f"--max-scene-points: must be at least 1, got {args.max_scene_points}")
    if not args.gate_loss_weight >= 0:
        raise ValueError(f"--gate-loss-weight: must be non-negative, got {args.gate_loss_weight}")
    if args.gate_loss_weight > 0 and not args.robot_follow_gate:
        raise ValueError("--gate-loss-weight: the gate loss needs --robot-follow-gate")
    if args.gate_balanced and not args.gate_loss_weight > 0:
        raise ValueError("--gate-balanced: weights the gate loss, so it needs --gate-loss-weight > 0")
    if not args.motion_loss_weight >= 0:
        raise ValueError(f"--motion-loss-weight: must be non-negative, got {args.motion_loss_weight}")
    if args.motion_loss_weight > 0 and not args.motion_gate:
        raise ValueError("--motion-loss-weight: the motion loss needs --motion-gate")
    if not args.robot_token_cell >= 0:
        raise ValueError(f"--robot-token-cell: must be a non-negative length in metres, got {args.robot_token_cell}")
    if args.robot_follow_mixture and not args.robot_follow_gate:
        raise ValueError("--robot-follow-mixture: mixes by the follow gate, so it needs --robot-follow-gate")
    if args.robot_follow_gate_inputs and not args.robot_follow_gate:
        raise ValueError("--robot-follow-gate-inputs: feeds the gate, so it needs --robot-follow-gate")
    if args.distance_cache_mb < 0:
        raise ValueError(f"--distance-cache-mb: expected a size in MiB >= 0 (0: no cache), "
                         f"got {args.distance_cache_mb}")
    if args.domain_weights is not None and len(args.domain_weights) != len(args.data):
        raise ValueError(f"--domain-weights: need one weight per --data folder ({len(args.data)})")
    return TrainConfig(
        model=args.model, preset=args.preset, steps=args.steps, batch_size=args.batch_size, lr=args.lr,
        weight_decay=args.weight_decay, grad_clip=args.grad_clip, warmup_steps=args.warmup_steps,
        domain_weights=tuple(args.domain_weights or ()), seed=args.seed, amp=not args.no_amp,
        precision=_precision(args),
        num_workers=args.workers, distance_cache_mb=args.distance_cache_mb, log_every=args.log_every,
        checkpoint_every=args.checkpoint_every,
        keep_checkpoints=args.keep_checkpoints, eval_every=args.eval_every, eval_max_clips=args.eval_max_clips,
        rollout=args.rollout, self_feeding_warmup=args.self_feeding_warmup,
        displacement_scale=args.displacement_scale, voxel_size=args.voxel_size,
        max_scene_points=args.max_scene_points, init_from=args.init_from,
        loss=LossConfig(gate_weight=args.gate_loss_weight, gate_balanced=args.gate_balanced,
                        motion_weight=args.motion_loss_weight),
    )


def _check_gpus_for(processes: int, device: str | None) -> None:
    """Each GPU process takes cuda:LOCAL_RANK, so a GPU run needs a GPU per process."""
    if device == "cpu":
        return
    import torch

    if not (device == "cuda" or torch.cuda.is_available()):
        return
    gpus = torch.cuda.device_count()
    if processes > gpus:
        raise ValueError(f"--processes {processes}: this machine has {gpus} GPU(s) and each process takes one; "
                         f"use --processes {max(gpus, 1)}, or --device cpu")


def run_train(args: argparse.Namespace) -> int:
    from pointworld.train.launch import launch_local, under_launcher

    if args.processes < 1:
        raise ValueError(f"--processes: expected at least 1, got {args.processes}")
    if args.processes > 1 and not under_launcher():
        if args.batch_size % args.processes:
            raise ValueError(f"--batch-size {args.batch_size} does not divide into --processes {args.processes}; "
                             "pick a batch size that is a multiple of the process count")
        for d in args.data:  # fail here with one line, not once per process inside torchrun
            if not Path(d).is_dir():
                raise FileNotFoundError(f"--data: no such folder {d}")
        _check_gpus_for(args.processes, args.device)
        return launch_local(args.argv, args.processes)
    from pointworld.train.distributed import init_distributed, shutdown_distributed

    cfg = _config(args)
    info = init_distributed(args.device)  # before the datasets, so they see their rank
    try:
        return _run_trainer(args, cfg, info)
    finally:  # before the interpreter's teardown, where gloo's threads holding tensors can abort the process
        if info.joined:  # a group the caller had joined before is the caller's to leave
            shutdown_distributed()


def _run_trainer(args: argparse.Namespace, cfg: TrainConfig, info: DistInfo) -> int:
    """The training of one process of `pointworld train` (all of it, or its rank under torchrun)."""
    from pointworld.train.trainer import Trainer

    preprocess = run_preprocess_config(dataclasses.asdict(cfg))
    cache = _distance_cache(cfg, args.out)
    sources = [
        open_shards(d, train=True, seed=cfg.seed + i, num_cameras=args.num_cameras, augment=not args.no_augment,
                    preprocess=preprocess, distance_cache=cache)
        for i, d in enumerate(args.data)
    ]
    for d, source in zip(args.data, sources):
        if len(source.index) == 0:
            raise ValueError(f"--data {d}: the shard folder holds no clips; make some with `pointworld sim generate`")
    horizon = sources[0].index.read(0).num_frames - 1
    eval_clips = None
    if args.eval_data:
        open_shards(args.eval_data, train=False, seed=0, num_cameras=args.num_cameras)  # fail early if missing

        def eval_clips():
            return iter(open_shards(args.eval_data, train=False, seed=0, num_cameras=args.num_cameras,
                                    augment=False, preprocess=preprocess))

    model_cfg = None
    if cfg.model == "gbnd":
        if args.gbnd_hidden < 1 or args.gbnd_rounds < 1:
            raise ValueError("--gbnd-hidden/--gbnd-rounds: must be at least 1")
        model_cfg = GBNDConfig(hidden=args.gbnd_hidden, rounds=args.gbnd_rounds,
                               horizon=horizon if cfg.rollout == "chunked" else 1)
    if args.robot_follow_features or args.robot_follow_gate or args.motion_gate or args.robot_token_cell:
        if cfg.model != "pointworld":
            raise ValueError("--robot-follow-features/--robot-follow-gate/--motion-gate/--robot-token-cell: only "
                             "the pointworld model takes them")
        from pointworld.model.registry import default_model_config

        base = default_model_config("pointworld", cfg.preset, horizon if cfg.rollout == "chunked" else 1)
        model_cfg = dataclasses.replace(base, robot_follow_features=args.robot_follow_features,
                                        robot_follow_gate=args.robot_follow_gate,
                                        robot_follow_gate_inputs=args.robot_follow_gate_inputs,
                                        robot_follow_mixture=args.robot_follow_mixture,
                                        motion_gate=args.motion_gate, robot_token_cell=args.robot_token_cell)
    if args.init_from and not Path(args.init_from).exists():
        raise FileNotFoundError(f"--init-from: no such checkpoint file or run folder {args.init_from}")
    trainer = Trainer(cfg, args.out, sources, eval_clips=eval_clips, model_cfg=model_cfg, horizon=horizon,
                      progress=not args.no_progress, dist_info=info)
    summary = trainer.run()
    if info.is_main:
        summary["train_config"] = dataclasses.asdict(cfg)
        if cache is not None:
            summary["distance_cache"] = cache.summary()
        emit(summary, args.json)
    return 0
