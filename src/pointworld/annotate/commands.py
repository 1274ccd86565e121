"""`pointworld annotate` (episodes -> real-domain shards), `annotate merge`, `annotate metrics`, and
see pointworld.sim.episode_commands for `pointworld sim episode`.

    pointworld annotate --episode EP [EP ...] --out SHARDS [--rank R --world-size W] [--max-clips N]
        [--(no-)both-views] [--stereo-mode M] [--(no-)edge-fix] [--droid-width W] [--num-disparities N]
    pointworld annotate merge --out SHARDS
    pointworld annotate metrics --episode EP [--clips N] [--json]
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from pointworld.reporting import emit

_SUBCOMMANDS = ("merge", "metrics")


def register(sub) -> None:
    p = sub.add_parser("annotate", help="DROID-style stereo episodes -> 3D point-flow clips (domain 'real', A.5)",
                       description="Run the A.5 pipeline: `annotate --episode EP... --out SHARDS`; "
                                   "`annotate merge --out SHARDS`; `annotate metrics --episode EP`.")
    p.add_argument("action", nargs="?", choices=_SUBCOMMANDS, default=None,
                   help="merge: join finished episode folders; metrics: A.5.3 metrics (+ truth for sim episodes)")
    p.add_argument("--episode", type=Path, nargs="+", default=None,
                   help="episode folders (pointworld layout with episode.json, or DROID raw with trajectory.h5)")
    p.add_argument("--out", type=Path, default=None, help="output shard folder (episodes/<name>/ inside; resumed)")
    p.add_argument("--rank", type=int, default=0, help="this worker's index (episode i goes to rank i mod W)")
    p.add_argument("--world-size", type=int, default=1, help="number of workers splitting the episodes")
    p.add_argument("--max-clips", type=int, default=None, help="at most N kept windows per episode (evenly spread)")
    p.add_argument("--stride", type=int, default=1, help="frames between candidate windows (A.5.4: 1)")
    p.add_argument("--no-refine", action="store_true", help="keep the dataset extrinsics (no A.5.2 refinement)")
    p.add_argument("--min-robot-pixels", type=int, default=None,
                   help="robot pixels a camera-frame needs for refinement (default 1000; A.5.2 uses 2000 at DROID's "
                        "full resolution)")
    p.add_argument("--both-views", action=argparse.BooleanOptionalAction, default=None,
                   help="refine on both views of each stereo pair (left- and right-referenced depth); off by "
                        "default (RefineConfig.both_views: on held-out sim episodes it was no better)")
    p.add_argument("--stereo-mode", choices=("sgbm_3way", "sgbm", "hh", "hh4"), default=None,
                   help="OpenCV SGBM path aggregation (default: StereoConfig.mode, sgbm_3way)")
    p.add_argument("--edge-fix", action=argparse.BooleanOptionalAction, default=None,
                   help="re-decide SGBM's disparity near depth edges with one-sided 3x3 windows "
                        "(StereoConfig.edge_fix; default: off)")
    p.add_argument("--droid-width", type=int, default=None,
                   help="width DROID raw videos are resized to (default 640; 320 takes about a quarter of the time and "
                        "refines the extrinsics less well; 0 = as recorded, 1280); pointworld-layout episodes keep "
                        "their size")
    p.add_argument("--num-disparities", type=int, default=None,
                   help="SGBM disparity range, a multiple of 16 (default: sized per camera to reach 0.25 m)")
    p.add_argument("--clips", type=int, default=4, help="metrics: kept windows to score track errors on")
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.set_defaults(func=_annotate)


def _config(args: argparse.Namespace):
    from pointworld.annotate.pipeline import AnnotateConfig

    if args.stride < 1:
        raise ValueError(f"--stride: must be >= 1, got {args.stride}")
    if args.max_clips is not None and args.max_clips < 1:
        raise ValueError(f"--max-clips: must be >= 1, got {args.max_clips}")
    cfg = AnnotateConfig(refine=not args.no_refine, max_clips=args.max_clips)
    cfg = dataclasses.replace(cfg, clips=dataclasses.replace(cfg.clips, stride=args.stride))
    if args.min_robot_pixels is not None:
        if args.min_robot_pixels < 1:
            raise ValueError(f"--min-robot-pixels: must be >= 1, got {args.min_robot_pixels}")
        cfg = dataclasses.replace(cfg, refinement=dataclasses.replace(cfg.refinement,
                                                                      min_pixels=args.min_robot_pixels))
    if args.stereo_mode is not None:
        cfg = dataclasses.replace(cfg, stereo=dataclasses.replace(cfg.stereo, mode=args.stereo_mode))
    if args.edge_fix is not None:
        cfg = dataclasses.replace(cfg, stereo=dataclasses.replace(cfg.stereo, edge_fix=args.edge_fix))
    if args.both_views is not None:
        cfg = dataclasses.replace(cfg, refinement=dataclasses.replace(cfg.refinement, both_views=args.both_views))
    if args.droid_width is not None:
        if args.droid_width < 0:
            raise ValueError(f"--droid-width: must be >= 0 (0 = as recorded), got {args.droid_width}")
        cfg = dataclasses.replace(cfg, droid_width=args.droid_width or None)
    if args.num_disparities is not None:
        if args.num_disparities <= 0 or args.num_disparities % 16:
            raise ValueError(f"--num-disparities: must be a positive multiple of 16, got {args.num_disparities}")
        cfg = dataclasses.replace(cfg, stereo=dataclasses.replace(cfg.stereo, num_disparities=args.num_disparities))
    return cfg


def _annotate(args: argparse.Namespace) -> int:
    from pointworld.annotate import pipeline

    if args.action == "merge":
        if args.out is None:
            raise ValueError("--out: `annotate merge` needs the shard folder")
        emit(pipeline.merge_shards(args.out), args.json)
        return 0
    if not args.episode:
        raise ValueError("--episode: give at least one episode folder")
    for ep in args.episode:
        if not ep.is_dir():
            raise ValueError(f"--episode: {ep} is not a folder")
    if args.action == "metrics":
        from pointworld.annotate.metrics import annotation_quality, evaluate_episode

        cfg = _config(args)
        results = []
        for ep in args.episode:
            if (ep / "truth" / "truth.json").is_file():
                results.append(evaluate_episode(ep, cfg, num_clips=args.clips))
            else:
                prep = pipeline.prepare_episode(pipeline.load_episode(ep, cfg.droid_width), cfg)
                results.append(dict(episode=str(ep), **annotation_quality(prep)))
        emit(results[0] if len(results) == 1 else dict(episodes=results), args.json)
        return 0
    if args.out is None:
        raise ValueError("--out: give the output shard folder")
    result = pipeline.annotate(list(args.episode), args.out, _config(args), rank=args.rank,
                               world_size=args.world_size, progress=not args.no_progress)
    emit(result, args.json)
    return 0
