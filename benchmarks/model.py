"""World-model forward benchmark: latency, peak memory, achieved GFLOP/s, batched-K throughput.

    .venv/bin/python benchmarks/model.py > model_bench.json            # CPU, tiny + small
    .venv/bin/python benchmarks/model.py --device cuda --presets base   # on a GPU
    .venv/bin/python benchmarks/model.py --skip-forward --precision bf16 --ks 1,16,64,256   # planning throughput

Prints one JSON object. Each (preset, scene points) case runs in a fresh subprocess so that peak memory
is that case's own: on CPU it is the peak resident set (getrusage ru_maxrss) minus the resident set
before the first forward (model and inputs already built), on CUDA torch.cuda.max_memory_allocated
(model included).
FLOPs are counted with torch.utils.flop_counter.FlopCounterMode (matmuls, attention); index gathers
and elementwise work are not counted, so GFLOP/s is a lower bound on work done. A dense 2048^3 float32
matmul is timed in the same run as the reference. Robot points: R per step for all T = H + 1 steps.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import statistics
import subprocess
import sys
import time

import numpy as np
import torch

from matmul_unit import matmul_seconds


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def _timed(fn, device: torch.device, repeats: int) -> list[float]:
    times = []
    for _ in range(repeats):
        _sync(device)
        t = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t)
    return times


def matmul_gflops(device: torch.device, n: int = 2048, repeats: int = 5, dtype: torch.dtype = torch.float32) -> float:
    """The n^3 matmul's rate from its median wall time (matmul_unit)."""
    return 2 * n**3 / matmul_seconds(n, repeats, device=str(device), dtype=dtype) / 1e9


def make_clip(rng: np.random.Generator, num_points: int, num_robot: int, horizon: int):
    """A scene cloud at 1.5 cm-ish density on a table with a gripper cloud sweeping over it."""
    from pointworld.types import FlowClip, RobotFlows, SceneState

    T = horizon + 1
    side = 0.015 * np.sqrt(num_points)  # about one point per voxel on a square table
    pts = np.stack([rng.uniform(-side / 2, side / 2, num_points), rng.uniform(-side / 2, side / 2, num_points),
                    rng.normal(0, 0.01, num_points)], 1).astype(np.float32)  # fmt: skip
    normals = np.tile(np.array([0, 0, 1], np.float32), (num_points, 1))
    grip = rng.normal(0, 0.03, (num_robot, 3)).astype(np.float32) + np.array([-side / 3, 0, 0.1], np.float32)
    sweep = np.linspace(0, side / 2, T, dtype=np.float32)[:, None, None] * np.array([1, 0, -0.1], np.float32)
    robot = RobotFlows(positions=grip[None] + sweep, normals=np.tile(normals[:1], (T, num_robot, 1)),
                       gripper_openness=np.linspace(1, 0, T, dtype=np.float32)[:, None],
                       gripper_index=np.zeros(num_robot, np.int64))  # fmt: skip
    scene = SceneState(points=pts, colors=rng.uniform(0, 1, (num_points, 3)).astype(np.float32), normals=normals,
                       depth_valid=np.ones(num_points, bool))  # fmt: skip
    return FlowClip(scene=scene, robot=robot, domain="sim", clip_id="bench")


def _with_token_cell(cfg, robot_token_cell: float):
    """The preset with ModelConfig.robot_token_cell set; left alone at 0, so an older tree without the field runs."""
    return dataclasses.replace(cfg, robot_token_cell=robot_token_cell) if robot_token_cell else cfg


def run_case(preset: str, num_points: int, num_robot: int, device: str, repeats: int, precision: str,
             robot_token_cell: float = 0.0) -> dict:
    """One forward case, measured in this process."""
    from torch.utils.flop_counter import FlopCounterMode

    from pointworld.config import model_preset
    from pointworld.data.collate import collate_clips
    from pointworld.model.inference import WorldModel
    from pointworld.model.pointworld import PointWorldModel, count_parameters

    torch.manual_seed(0)
    dev = torch.device(device)
    cfg = _with_token_cell(model_preset(preset), robot_token_cell)
    wm = WorldModel(PointWorldModel(cfg), device=dev, precision=precision)
    batch = collate_clips([make_clip(np.random.default_rng(0), num_points, num_robot, cfg.horizon)]).to(dev)
    # Baseline before the first forward: the allocator keeps freed pages, so a later baseline would
    # already hold the forward's peak.
    rss0 = _rss_bytes()
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    with FlopCounterMode(display=False) as counter:
        wm.predict_batch(batch)
    flops = counter.get_total_flops()
    times = _timed(lambda: wm.predict_batch(batch), dev, repeats)
    # The Table 2 feature computation (pointworld.data.features) is part of the forward; time it alone.
    from pointworld.data.features import robot_features, scene_features

    with torch.inference_mode():
        feature_times = _timed(lambda: (scene_features(batch), robot_features(batch)), dev, repeats)
    peak = torch.cuda.max_memory_allocated() if dev.type == "cuda" else resource.getrusage(
        resource.RUSAGE_SELF).ru_maxrss * 1024 - rss0  # fmt: skip
    med = statistics.median(times)
    return {
        "preset": preset, "precision": precision, "robot_token_cell": robot_token_cell,
        "params": count_parameters(wm.model), "scene_points": num_points,
        "robot_points": num_robot * (cfg.horizon + 1), "latency_ms_median": 1e3 * med,
        "latency_ms_min": 1e3 * min(times), "features_ms_median": 1e3 * statistics.median(feature_times),
        "peak_memory_mb": peak / 2**20, "gflop": flops / 1e9, "gflops_per_s": flops / med / 1e9,
    }  # fmt: skip


def candidate_flows(robot, k: int, sigma: float = 0.01, seed: int = 2) -> list:
    """K candidate robot motions of one scene: the clip's robot flow shifted by a per-candidate offset ~ N(0, sigma)
    metres per axis, as an MPPI sample spreads around its nominal. The spread does not grow with K (an earlier
    2 mm x i shift put candidate 255 51 cm away, stretching its clip's box and slowing the kernel map at large K)."""
    offsets = np.random.default_rng(seed).normal(scale=sigma, size=(k, 1, 1, 3)).astype(np.float32)
    return [dataclasses.replace(robot, positions=robot.positions + offsets[i]) for i in range(k)]


def run_batched(preset: str, num_points: int, num_robot: int, ks: list[int], device: str, precision: str,
                max_batch: int, repeats: int = 1, robot_token_cell: float = 0.0,
                threads: int = 1) -> list[dict]:  # fmt: skip
    """Throughput of WorldModel.predict with K candidate robot motions for one scene (max_batch per forward,
    `threads` forwards at once: WorldModel(threads=...)).

    Wall and process CPU seconds (the median of `repeats` calls after a warm-up call with the same K), each
    also in units of a 2048^3 float32 matmul timed right before.
    """
    from pointworld.config import model_preset
    from pointworld.model.inference import WorldModel
    from pointworld.model.pointworld import PointWorldModel

    torch.manual_seed(0)
    cfg = _with_token_cell(model_preset(preset), robot_token_cell)
    clip = make_clip(np.random.default_rng(1), num_points, num_robot, cfg.horizon)
    rows = []
    more = {"threads": threads} if threads != 1 else {}  # left out at 1, so an older tree without it runs
    wm = WorldModel(PointWorldModel(cfg), device=device, precision=precision, max_batch=max_batch, **more)
    for k in ks:
        flows = candidate_flows(clip.robot, k)
        wm.predict(clip.scene, flows[: min(k, max_batch)])  # warm-up at this batch size
        mm = matmul_seconds(device=device)
        wall, cpu = [], []
        for _ in range(repeats):
            t, c = time.perf_counter(), time.process_time()
            wm.predict(clip.scene, flows)
            wall.append(time.perf_counter() - t)
            cpu.append(time.process_time() - c)
        dt, dc = statistics.median(wall), statistics.median(cpu)
        rows.append({
            "preset": preset, "precision": precision, "robot_token_cell": robot_token_cell, "K": k,
            "max_batch": max_batch, "candidate_threads": threads, "scene_points": num_points,
            "robot_points_per_step": num_robot, "seconds": dt, "cpu_seconds": dc, "candidates_per_s": k / dt,
            "candidates_per_cpu_s": k / dc, "matmul_fp32_s": mm, "units_per_candidate": dt / k / mm,
        })  # fmt: skip
        print(f"batched {precision} K={k}: {k / dt:.1f} candidates/s ({k / dc:.1f} per CPU s)", file=sys.stderr)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", default="tiny,small")
    ap.add_argument("--points", default="1000,3000,12000")
    ap.add_argument("--robot-points", type=int, default=500, help="robot points per step")
    ap.add_argument("--ks", default="1,16,64,256")
    ap.add_argument("--max-batch", type=int, default=16,
                    help="candidates per forward in the batched-K runs (per-candidate cost was lowest at 16)")
    ap.add_argument("--batched-repeats", type=int, default=3)
    ap.add_argument("--candidate-threads", type=int, default=1,
                    help="WorldModel(threads=N) in the batched-K runs: N forwards at once, each on CPUs / N torch "
                         "threads (pointworld.parallel)")
    ap.add_argument("--skip-forward", action="store_true", help="only the batched-K throughput")
    ap.add_argument("--batched-preset", default="tiny")
    ap.add_argument("--batched-points", type=int, default=1000)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--precision", default="fp32", help="fp32, bf16 or auto (pointworld.model.precision)")
    ap.add_argument("--bf16", action="store_true", help="same as --precision bf16")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--robot-token-cell", type=float, default=0.0,
                    help="ModelConfig.robot_token_cell of the benchmarked model (0 = one token per robot point)")
    ap.add_argument(
        "--threads", type=int, default=1, help="torch threads (1 by default: on a shared 2-core machine, "
        "2 OpenMP threads oversubscribe the cores and small ops slow down ~10x)"
    )  # fmt: skip
    ap.add_argument("--case", help=argparse.SUPPRESS)  # internal: one case in a subprocess
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from pointworld.model.precision import bf16_support, resolve_precision

    precision = resolve_precision("bf16" if args.bf16 else args.precision, args.device)
    if args.case:
        preset, n = args.case.split(":")
        print(json.dumps(run_case(preset, int(n), args.robot_points, args.device, args.repeats, precision,
                                  args.robot_token_cell)))
        return
    result = {
        "device": args.device,
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "precision": precision,
        "matmul_2048_gflops_per_s": matmul_gflops(torch.device(args.device)),
        # None where the CPU lacks bf16 units: emulated, a 2048^3 bf16 matmul takes minutes and measures nothing
        "matmul_2048_bf16_gflops_per_s": (matmul_gflops(torch.device(args.device), dtype=torch.bfloat16)
                                          if bf16_support(args.device)[0] else None),
        "forward": [],
    }
    for preset in ([] if args.skip_forward else args.presets.split(",")):
        for n in args.points.split(","):
            cmd = [sys.executable, __file__, "--case", f"{preset}:{n}", "--robot-points", str(args.robot_points),
                   "--device", args.device, "--repeats", str(args.repeats), "--threads", str(args.threads),
                   "--robot-token-cell", str(args.robot_token_cell)]  # fmt: skip
            cmd += ["--precision", precision]
            out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
            row = json.loads(out.strip().splitlines()[-1])
            row["fraction_of_matmul"] = row["gflops_per_s"] / result["matmul_2048_gflops_per_s"]
            result["forward"].append(row)
            print(f"{preset} N={n}: {row['latency_ms_median']:.0f} ms", file=sys.stderr)
    ks = [int(k) for k in args.ks.split(",") if k]
    result["batched_k"] = run_batched(args.batched_preset, args.batched_points, args.robot_points, ks,
                                      args.device, precision, args.max_batch, args.batched_repeats,
                                      args.robot_token_cell, args.candidate_threads)  # fmt: skip
    # matmul again at the end: the machine is shared, so the reference brackets the run
    result["matmul_2048_gflops_per_s_end"] = matmul_gflops(torch.device(args.device))
    json.dump(result, sys.stdout, indent=1)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
