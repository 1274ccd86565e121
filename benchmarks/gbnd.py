"""The GBND baseline on evaluation clips: its k-NN graph building and its whole forward, as `pointworld eval`
runs it (chunks of --batch-size clips, no gradients, torch's default threads).

    .venv/bin/python benchmarks/gbnd.py --data DIR [--clips 32] [--batch-size 4] [--checkpoint C]
    PYTHONPATH=<old tree>/src .venv/bin/python benchmarks/gbnd.py ...   # an older checkout, for a side by side

Prints one JSON object: wall seconds of the graph building alone (GBND._build_graph) and of the forwards, summed
over the chunks, the clips, and a 2048^3 float32 matmul timed in the same process (the unit that makes runs on a
noisy machine comparable).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

import pointworld
from matmul_unit import matmul_seconds
from pointworld.data.collate import collate_clips
from pointworld.data.opening import open_shards
from pointworld.model.checkpoints import load_trained_model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="evaluation shard folder")
    ap.add_argument("--clips", type=int, default=32)
    ap.add_argument("--batch-size", type=int, default=4, help="clips per forward (eval's default: 4)")
    ap.add_argument("--checkpoint", default=None, help="GBND checkpoint (default: the shipped one)")
    args = ap.parse_args()
    checkpoint = args.checkpoint or str(Path(pointworld.__file__).parent / "checkpoints" / "gbnd")
    model = load_trained_model(checkpoint, "cpu")[0].eval()
    clips = []
    for clip in open_shards(args.data, train=False, seed=0, num_cameras=None, augment=False):
        clips.append(clip)
        if len(clips) == args.clips:
            break
    if not clips:
        raise SystemExit(f"--data {args.data}: no clips")
    batches = [collate_clips(clips[i : i + args.batch_size]) for i in range(0, len(clips), args.batch_size)]
    graph = forward = 0.0
    with torch.no_grad():
        model(batches[0])  # warm-up: allocator and first-call costs
        for batch in batches:
            tic = time.perf_counter()
            robot_pos, _, robot_offsets = model._robot_nodes(batch)
            model._build_graph(batch, robot_pos, robot_offsets)
            graph += time.perf_counter() - tic
            tic = time.perf_counter()
            model(batch)
            forward += time.perf_counter() - tic
    json.dump({"pointworld": str(Path(pointworld.__file__).parent), "clips": len(clips),
               "batch_size": args.batch_size, "graph_s": round(graph, 3), "forward_s": round(forward, 3),
               "torch_threads": torch.get_num_threads(), "matmul_fp32_s": matmul_seconds()}, sys.stdout)  # fmt: skip
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
