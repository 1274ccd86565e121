"""`pointworld sim generate` (optionally split by --rank/--world-size), `pointworld sim merge` and
`pointworld sim preview`."""

from __future__ import annotations

import argparse
from pathlib import Path

from pointworld.reporting import emit


def register(sub) -> None:
    p = sub.add_parser("sim", help="simulated interaction clips with exact ground-truth point flows (MuJoCo)")
    sim = p.add_subparsers(dest="sim_command", metavar="SIM_COMMAND")
    sim.required = True

    g = sim.add_parser("generate", help="generate N accepted clips into shards (parallel, resumable)")
    g.add_argument("--out", required=True, type=Path, help="shard folder (resumed if it holds a manifest)")
    g.add_argument("--num-clips", type=int, required=True, help="number of accepted clips the folder should hold")
    g.add_argument("--seed", type=int, default=0, help="run seed; clip i depends only on (seed, i)")
    g.add_argument("--workers", type=int, default=1, help="worker processes (0 = run in this process)")
    g.add_argument("--rank", type=int, default=0,
                   help="this worker's index in a split run (block b of 16 clips goes to rank b mod W)")
    g.add_argument("--world-size", type=int, default=1,
                   help="workers splitting the run (> 1: blocks go to OUT/parts/; join them with `sim merge`)")
    g.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    g.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    g.set_defaults(func=_generate)

    m = sim.add_parser("merge", help="join the blocks of a split `sim generate` run into one shard folder")
    m.add_argument("--out", required=True, type=Path, help="the --out every rank wrote to")
    m.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    m.set_defaults(func=_merge)

    v = sim.add_parser("preview", help="picture of a generated clip: RGB views, fused cloud, first/last GT flow")
    v.add_argument("--data", required=True, type=Path, help="shard folder")
    v.add_argument("--clip", default=None, help="clip id (default: the first clip)")
    v.add_argument("--out", required=True, type=Path, help="output PNG")
    v.add_argument("--video", action="store_true", help="also write an animated GIF beside the PNG")
    v.add_argument("--json", action="store_true", help="print what was written as JSON")
    v.set_defaults(func=_preview)

    from pointworld.sim.episode_commands import register_episode  # issue 13: synthetic DROID episodes

    register_episode(sim)


def _generate(args: argparse.Namespace) -> int:
    from pointworld.sim.generate import generate

    manifest = generate(args.out, args.num_clips, seed=args.seed, workers=args.workers,
                        progress=not args.no_progress, rank=args.rank, world_size=args.world_size)
    if args.world_size > 1:
        emit(manifest, args.json)  # this rank's report
        return 0
    summary = dict(out=str(args.out), num_shards=manifest["num_shards"], total_bytes=manifest["total_bytes"],
                   **manifest["summary"])
    emit(summary, args.json)
    return 0


def _merge(args: argparse.Namespace) -> int:
    from pointworld.sim.generate import merge_parts

    manifest = merge_parts(args.out)
    emit(dict(out=str(args.out), num_shards=manifest["num_shards"], total_bytes=manifest["total_bytes"],
              merged_blocks=manifest["stats"]["merged_blocks"], **manifest["summary"]), args.json)
    return 0


def _preview(args: argparse.Namespace) -> int:
    from pointworld.sim.preview import find_clip, write_preview, write_video

    if args.out.suffix.lower() != ".png":
        raise ValueError(f"--out: expected a .png file, got {args.out}")
    clip = find_clip(args.data, args.clip)
    written = [str(write_preview(clip, args.out))]
    if args.video:
        written.append(str(write_video(clip, args.out.with_suffix(".gif"))))
    emit(dict(clip_id=clip.clip_id, category=clip.metadata.get("category"), written=written), args.json)
    return 0
