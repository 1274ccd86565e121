"""bf16 against fp32 predictions of a trained model on evaluation clips: how far apart, and how much faster.

    .venv/bin/pointworld sim generate --out /tmp/eval10 --num-clips 8 --seed 11 --workers 1
    .venv/bin/python benchmarks/precision.py --checkpoint src/pointworld/checkpoints/tiny --data /tmp/eval10

For every clip (read as `pointworld eval` reads them: no augmentation, Table 1 preprocessing) the model predicts
positions (H, N, 3) once in float32 and once under bf16 autocast; the JSON holds the mean and max per-point L2
distance between the two (millimetres) over all clips, points and steps, and the forward times of both (process
CPU seconds, one thread unless --threads). The evaluation metrics of both precisions come from
`pointworld eval --precision fp32|bf16` (see the note of issue 10).

--emulated: also on a CPU without AMX / AVX-512 BF16, where torch emulates bf16. The arithmetic is the same (bf16
inputs and outputs of every GEMM, float32 accumulation), so the distances are the ones a bf16 CPU gives, but the
GEMMs run up to ~300x slower (a 2048^3 one: 68 s against 0.21 s in float32 on a Zen 1; the shipped model's forward
~7x), so the timings and the speed-up are then meaningless (the JSON says so).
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
    ap.add_argument("--emulated", action="store_true", help="measure the distances where bf16 is only emulated")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from pointworld.data.collate import collate_clips
    from pointworld.data.opening import open_shards
    from pointworld.model.inference import WorldModel
    from pointworld.model.precision import autocast, bf16_support

    ok, why = bf16_support("cpu")
    if not ok and not args.emulated:
        raise SystemExit(f"precision benchmark: {why} (--emulated measures the distances all the same)")
    wm = WorldModel.from_checkpoint(args.checkpoint, device="cpu", precision="fp32")

    def bf16_forward(batch):  # the float32 model under bf16 autocast: all that WorldModel(precision="bf16") adds
        with autocast("bf16"):
            return wm.predict_batch(batch)

    passes = {"fp32": wm.predict_batch, "bf16": bf16_forward}
    dists, times = [], {"fp32": 0.0, "bf16": 0.0}
    for i, clip in enumerate(open_shards(args.data, train=False, seed=0, num_cameras=None, augment=False)):
        if i >= args.max_clips:
            break
        batch = collate_clips([clip])
        out = {}
        for p, forward in passes.items():
            if ok:
                forward(batch)  # warm-up (first call of each shape); emulated, timings mean nothing anyway
            t = time.process_time()
            out[p], _ = forward(batch)
            times[p] += time.process_time() - t
        dists.append((out["bf16"] - out["fp32"]).norm(dim=-1).flatten())  # (H N,)
    if not dists:
        raise SystemExit(f"--data {args.data}: no clips")
    d = torch.cat(dists)
    result = {
        "checkpoint": args.checkpoint, "data": args.data, "clips": len(dists), "bf16": why,
        "mean_l2_mm": 1e3 * float(d.mean()), "max_l2_mm": 1e3 * float(d.max()),
        "p99_l2_mm": 1e3 * float(d.quantile(0.99)), "cpu_s_fp32": times["fp32"], "cpu_s_bf16": times["bf16"],
        "speedup_bf16": times["fp32"] / times["bf16"], "bf16_emulated": not ok,
    }  # fmt: skip
    json.dump(result, sys.stdout, indent=1)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
