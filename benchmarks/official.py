"""CPU forward time of the released PointWorld architecture (random weights); prints one JSON object.

The configuration is a release size (default `small` with predictor_dim 128 and patch 256, what we take
`small-droid` to be: the real checkpoint's contract is authoritative) with the release's DINOv3 ViT-L/16
on 2 views of 320 x 180. A synthetic clip: `--points` scene points (table + box), 11 frames of `--robot`
gripper points. Times the whole forward and its two big parts (ViT on the views, PTv3 backbone).

Run: OMP_NUM_THREADS=1 .venv/bin/python benchmarks/official.py [--points 3500 12000] [--threads 1] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import time

import numpy as np
import torch

from pointworld.model.official.config import official_config
from pointworld.model.official.model import OfficialInputs, OfficialPointWorld


def synthetic_clip(num_points: int, num_robot: int, rng: np.random.Generator) -> OfficialInputs:
    """Points 0.5-1.2 m in front of two cameras at the origin (identity extrinsics), a gripper sweeping over them."""
    T = 11
    xy = rng.uniform([-0.4, -0.3], [0.4, 0.3], (num_points, 2))
    z = 1.0 + 0.1 * (np.abs(xy[:, 0]) < 0.05) * (np.abs(xy[:, 1]) < 0.04)  # a box on the table
    scene = np.c_[xy, z].astype(np.float32)
    robot0 = rng.normal(0, 0.03, (num_robot, 3)) + [-0.2, 0.0, 0.8]
    robot = (robot0[None] + np.linspace(0, 0.3, T)[:, None, None] * [1, 0, 0]).astype(np.float32)
    feat = np.c_[scene, rng.uniform(0, 1, (num_points, 3)), np.tile([0, 0, -1.0], (num_points, 1)),
                 np.ones((num_points, T)), rng.uniform(0, 0.5, (num_points, T))].astype(np.float32)  # fmt: skip
    rfeat = np.concatenate([robot, np.broadcast_to([1.0, 0, 1], (T, num_robot, 3)), np.zeros((T, num_robot, 10))], -1)
    K = np.array([[130.0, 0, 160], [0, 130, 90], [0, 0, 1]], np.float32)
    return OfficialInputs(
        scene_coord0=torch.from_numpy(scene), scene_features=torch.from_numpy(feat),
        scene_exists=torch.ones(num_points, dtype=torch.bool), robot_flows=torch.from_numpy(robot),
        robot_features=torch.from_numpy(rfeat.astype(np.float32)),
        robot_exists=torch.ones(T, num_robot, dtype=torch.bool),
        rgb=torch.from_numpy(rng.integers(0, 256, (2, 180, 320, 3), dtype=np.uint8)),
        depth=torch.full((2, 180, 320), 1.0), intrinsic=torch.from_numpy(np.stack([K, K])),
        extrinsic=torch.eye(4).expand(2, 4, 4).contiguous(),
    )  # fmt: skip


def _seconds(fn, repeats: int) -> dict[str, float]:
    """Wall and process-CPU seconds. With one thread on a shared machine the CPU time is what an idle
    machine's wall time would be; the wall time also counts time other processes held the cores."""
    fn()  # warm-up
    wall, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    return {"wall_median_s": float(np.median(wall)), "wall_min_s": float(np.min(wall)),
            "cpu_median_s": float(np.median(cpu))}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--size", default="small")
    parser.add_argument("--predictor-dim", type=int, default=128)
    parser.add_argument("--patch-size", type=int, default=256)
    parser.add_argument("--points", type=int, nargs="+", default=[3500, 12000])
    parser.add_argument("--robot", type=int, default=190, help="robot points per frame (500 before grid sampling)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--vit-bf16", action="store_true", help="run the frozen ViT under bf16 autocast")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = official_config(args.size, args.predictor_dim, args.patch_size)
    model = OfficialPointWorld(cfg).eval()
    model.vit_dtype = torch.bfloat16 if args.vit_bf16 else None
    vit = sum(p.numel() for p in model.vit.parameters())
    total = sum(p.numel() for p in model.parameters())
    result = {"size": args.size, "predictor_dim": args.predictor_dim, "patch_size": args.patch_size,
              "threads": args.threads, "vit_bf16": args.vit_bf16, "params_millions": round(total / 1e6, 1),
              "vit_params_millions": round(vit / 1e6, 1), "runs": []}  # fmt: skip
    rng = np.random.default_rng(0)
    with torch.no_grad():
        for n in args.points:
            x = synthetic_clip(n, args.robot, rng)
            run = {"scene_points": n, "robot_points_per_frame": args.robot, "views": 2}
            run["forward"] = _seconds(lambda: model(x), args.repeats)  # noqa: B023
            run["vit_two_views"] = _seconds(lambda: model.image_tokens(x.rgb), args.repeats)  # noqa: B023
            result["runs"].append(run)
    result["peak_rss_gib"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, 2)
    result["load_average_1min"] = round(os.getloadavg()[0], 2)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
