"""`pointworld train`, plus fitting the model's input normalisation to the training data before step 0.

Usage: exactly the flags of `pointworld train` (this script builds the same parser), e.g.

    python recipes/train_with_stats.py --preset tiny --data DATA --out RUN --steps 500 --batch-size 2

Why a wrapper: PointWorldModel keeps per-channel feature means/stds and a displacement scale in buffers
(issue 4: "inputs normalised with dataset statistics stored in the checkpoint") and provides
`fit_normalization`, but the trainer starts from the identity statistics. This script fits them on the
first `--stats-clips` training clips (no augmentation, deterministic) when the run starts fresh, then
hands over to the unchanged Trainer; on a resumed run the checkpoint's statistics are kept. Everything
else (data order, loss, optimiser, schedule, checkpoints, resume) is the trainer's own.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import sys

from pointworld.data.collate import collate_clips
from pointworld.reporting import emit
from pointworld.train import commands
from pointworld.train.checkpoint import latest_checkpoint
from pointworld.train.distributed import init_distributed
from pointworld.train.trainer import Trainer


def parse(argv: list[str]) -> argparse.Namespace:
    extra = argparse.ArgumentParser(add_help=False)
    extra.add_argument("--stats-clips", type=int, default=32, help="training clips the statistics use")
    extra.add_argument("--stats-batch", type=int, default=4, help="clips per feature batch while fitting")
    ns, rest = extra.parse_known_args(argv)
    parser = argparse.ArgumentParser(prog="train_with_stats")
    commands.register(parser.add_subparsers(dest="command"))  # the `pointworld train` flags, unchanged
    args = parser.parse_args(["train", *rest])
    args.stats_clips, args.stats_batch = ns.stats_clips, ns.stats_batch
    return args


def fit_statistics(model, folder: str, num_clips: int, batch: int, move_tau: float) -> dict:
    """Fit `model`'s normalisation buffers on the first `num_clips` clips of `folder` (fixed order).

    The input statistics are the model's own `fit_normalization`. Its displacement scale (RMS over all
    visible points) is dominated by the static majority (a few mm), so the head would need outputs of ~30
    for a 10 cm push; the scale is set instead to the RMS displacement of the moving point-steps (GT
    displacement > `move_tau`, the loss's movement threshold), which the loss weights most.
    """
    clips = list(itertools.islice(iter(commands.open_shards(folder, train=False, seed=0, num_cameras=None,
                                                            augment=False)), num_clips))  # fmt: skip
    batches = [collate_clips(clips[i : i + batch]) for i in range(0, len(clips), batch)]
    counts = model.fit_normalization(batches)
    squares, count = 0.0, 0
    for b in batches:
        d = (b.future_positions - b.scene_points[None]).double()  # (H, N, 3)
        moving = d.norm(dim=-1) > move_tau
        squares += float((d**2).sum(-1)[moving].sum())
        count += int(moving.sum()) * 3
    if count:
        model.displacement_scale.fill_((squares / count) ** 0.5)
    return dict(counts, displacement_scale=float(model.displacement_scale), moving_point_steps=count // 3)


def main(argv: list[str]) -> int:
    args = parse(argv)
    cfg = commands._config(args)
    if "normalization_clips" in {f.name for f in dataclasses.fields(cfg)}:
        # The trainer would refit (and overwrite) the statistics on a fresh run: this script sets them.
        cfg = dataclasses.replace(cfg, normalization_clips=0)
    info = init_distributed(args.device)
    sources = [
        commands.open_shards(d, train=True, seed=cfg.seed + i, num_cameras=args.num_cameras,
                             augment=not args.no_augment)
        for i, d in enumerate(args.data)
    ]  # fmt: skip
    horizon = sources[0].index.read(0).num_frames - 1
    trainer = Trainer(cfg, args.out, sources, horizon=horizon, progress=not args.no_progress, dist_info=info)
    stats = None
    fresh = latest_checkpoint(f"{args.out}/checkpoints") is None
    if fresh and hasattr(trainer.model, "fit_normalization"):
        stats = fit_statistics(
            trainer.model, args.data[0], args.stats_clips, args.stats_batch, cfg.loss.move_tau
        )
        print(f"fitted normalisation on {args.stats_clips} clips: {stats}", file=sys.stderr, flush=True)
    summary = trainer.run()
    if info.is_main:
        summary["train_config"] = dataclasses.asdict(cfg)
        summary["normalization"] = stats
        emit(summary, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
