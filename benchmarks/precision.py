"""bf16 against fp32 predictions of a trained model on evaluation clips: how far apart, and how much faster.

    .venv/bin/pointworld sim generate --out /tmp/eval10 --num-clips 8 --seed 11 --workers 1
    .venv/bin/python benchmarks/precision.py --checkpoint src/pointworld/checkpoints/tiny --data /tmp/eval10

For every clip (read as `pointworld eval` reads them: no augmentation, Table 1 preprocessing) the model predicts
positions (H, N, 3) once in float32 and once under bf16 autocast; the JSON holds the mean and max per-point L2
distance between the two (millimetres) over all clips, points and steps, and the forward times of both (process
CPU seconds, one thread unless --threads). The evaluation metrics of both precisions come from
`pointworld eval --precision fp32|bf16` (see the note of issue 10).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--max-clips", type=int, default=64)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from pointworld.data.collate import collate_clips
    from pointworld.data.opening import open_shards
    from pointworld.model.inference import WorldModel
    from pointworld.model.precision import bf16_support

    ok, why = bf16_support("cpu")
    if not ok:
        raise SystemExit(f"precision benchmark: {why}")
    models = {p: WorldModel.from_checkpoint(args.checkpoint, device="cpu", precision=p) for p in ("fp32", "bf16")}
    dists, times = [], {"fp32": 0.0, "bf16": 0.0}
    for i, clip in enumerate(open_shards(args.data, train=False, seed=0, num_cameras=None, augment=False)):
        if i >= args.max_clips:
            break
        batch = collate_clips([clip])
        out = {}
        for p, wm in models.items():
            wm.predict_batch(batch)  # warm-up (first call of each shape)
            t = time.process_time()
            out[p], _ = wm.predict_batch(batch)
            times[p] += time.process_time() - t
        dists.append((out["bf16"] - out["fp32"]).norm(dim=-1).flatten())  # (H N,)
    if not dists:
        raise SystemExit(f"--data {args.data}: no clips")
    d = torch.cat(dists)
    result = {
        "checkpoint": args.checkpoint, "data": args.data, "clips": len(dists), "bf16": why,
        "mean_l2_mm": 1e3 * float(d.mean()), "max_l2_mm": 1e3 * float(d.max()),
        "p99_l2_mm": 1e3 * float(d.quantile(0.99)), "cpu_s_fp32": times["fp32"], "cpu_s_bf16": times["bf16"],
        "speedup_bf16": times["fp32"] / times["bf16"],
    }  # fmt: skip
    json.dump(result, sys.stdout, indent=1)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
