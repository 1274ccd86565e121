"""PTv3 backbone benchmark: the PTv3 default configuration, forward and forward + backward, in matmul units.

    .venv/bin/python benchmarks/ptv3.py > ptv3_bench.json                 # 1k/3k/12k/50k, fp32+bf16, 1+2 threads
    .venv/bin/python benchmarks/ptv3.py --points 1000,3000,12000 --threads 1 --repeats 5
    .venv/bin/python benchmarks/ptv3.py --precisions fp32 --threads 1 --reference CHECKOUT   # + Pointcept's PTv3

With --reference, a checkout of Pointcept/PointTransformerV3 (and spconv, torch_scatter, addict importable: see
benchmarks/ptv3_reference.py) is timed on the same clouds right after each pointworld case, and every case gets its
ratio to it (`ratio_to_measured_reference_cpu`): the issue's targets are such ratios, and only ratios measured on
one machine compare.

The configuration is Pointcept's PTv3 default (46.1M parameters here: encoder depths 2/2/2/6/2, channels
32/64/128/256/512, heads 2/4/8/16/32, decoder depths 2/2/2/2 at 64/64/128/256, patch 256, drop path 0.3),
built with pointworld.model.ptv3.PointTransformerV3 (LayerNorm, no 5^3 stem: see ptv3.py). The cloud is a
noisy tabletop surface at one point per voxel (grid coordinates, like the 1.5 cm grid of the model).

Every case runs in its own subprocess (threads are set before the first op) and times `repeats` runs after one
warm-up; the JSON holds medians and minimums of both wall time and process CPU time (the CPU time is the
steadier on a shared machine), each also divided by the same process's median 2048^3 float32 matmul time
("units"), so numbers from noisy runs and other machines compare. fwd is under inference mode (eval mode, as
for inference); fwd_bwd is training mode (order shuffling and drop path on) and includes serialization and the
kernel maps, which a training step pays too. gemm_floor_units is the step's GEMM flops (torch's flop counter;
CPU flash attention is not counted) at the 2048^3 matmul's rate: what those GEMMs alone would cost at that
matmul's efficiency, a floor for any implementation that does them. bf16 is CPU autocast
(pointworld.model.precision); it is skipped with a note where the CPU lacks AMX / AVX-512 BF16.

Every case process (pointworld's and the reference's alike) first keeps freed memory in the heap as `pointworld
train` does (pointworld.model.allocator; `keep_freed_memory` in the JSON), so that neither pays glibc's page faults
on its large temporaries that a training run does not pay.
"""

from __future__ import annotations

import argparse
import itertools
import json
import statistics
import subprocess
import sys
import time

import numpy as np
import torch

# The reference measurements of issue 10 (Pointcept PTv3 on CPU spconv, one thread), in matmul units.
REFERENCE_UNITS = {"fwd_bwd": {1000: 4.7, 3000: 6.6, 12000: 16.0}}


def ptv3_default_config():
    from pointworld.config import ModelConfig

    return ModelConfig(
        enc_depths=(2, 2, 2, 6, 2), enc_channels=(32, 64, 128, 256, 512), enc_heads=(2, 4, 8, 16, 32),
        enc_strides=(1, 2, 2, 2, 2), enc_patch_size=(256,) * 5, dec_depths=(2, 2, 2, 2),
        dec_channels=(64, 64, 128, 256), dec_heads=(4, 4, 8, 16), dec_patch_size=(256,) * 4, drop_path=0.3,
    )  # fmt: skip


def tabletop_grid(num_points: int, seed: int = 0) -> torch.Tensor:
    """(N, 3) int64 voxel coords of a noisy horizontal surface, about one point per voxel."""
    rng = np.random.default_rng(seed)
    side = np.sqrt(num_points)
    xy = rng.uniform(0, side, (num_points, 2))
    z = np.clip(rng.normal(side / 8, 2.0, (num_points, 1)), 0, None)
    return torch.from_numpy(np.floor(np.concatenate([xy, z], 1))).long()


def _clock(fn, repeats: int) -> tuple[list[float], list[float]]:
    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return wall, cpu


def matmul_seconds(dtype: torch.dtype = torch.float32, n: int = 2048, repeats: int = 5) -> dict[str, float]:
    """Median wall and CPU seconds of one n^3 matmul in `dtype`."""
    a, b = torch.randn(n, n).to(dtype), torch.randn(n, n).to(dtype)
    a @ b
    wall, cpu = _clock(lambda: a @ b, repeats)
    return {"wall_s": statistics.median(wall), "cpu_s": statistics.median(cpu)}


def _autocast():
    """pointworld.model.precision.autocast, or a float32-only stand-in on trees that predate it (so this script
    also times an older checkout: PYTHONPATH=<old tree>/src python benchmarks/ptv3.py --precisions fp32)."""
    try:
        from pointworld.model.precision import autocast
    except ImportError:
        import contextlib

        def autocast(precision: str, device: str = "cpu"):
            if precision != "fp32":
                raise SystemExit("this pointworld tree has no pointworld.model.precision: use --precisions fp32")
            return contextlib.nullcontext()

    return autocast


def pointworld_step(num_points: int, mode: str, precision: str):
    """(step function, parameter count) of pointworld's backbone on the benchmark cloud."""
    from pointworld.model.ptv3 import PointTransformerV3, full_resolution_level

    autocast = _autocast()

    cfg = ptv3_default_config()
    torch.manual_seed(0)
    model = PointTransformerV3(cfg)
    grid = tabletop_grid(num_points)
    batch = torch.zeros(num_points, dtype=torch.int64)
    feat = torch.randn(num_points, cfg.enc_channels[0])
    model.train(mode == "fwd_bwd")

    def step() -> None:
        with autocast(precision, "cpu"):
            level = full_resolution_level(grid, batch, 1, cfg.orders, cfg.serialization_depth)
            if mode == "fwd":
                with torch.inference_mode():
                    model(feat, level)
            else:
                # as a training step's optimizer.zero_grad(): the backward hands over fresh gradients instead of
                # adding them into the last repeat's (46M parameters: an add of 184 MB a step otherwise)
                model.zero_grad(set_to_none=True)
                model(feat, level).float().square().mean().backward()

    return step, sum(p.numel() for p in model.parameters())


def keep_freed_memory() -> bool:
    """pointworld.model.allocator.keep_freed_memory() (as a training run sets it), False on trees without it."""
    try:
        from pointworld.model.allocator import keep_freed_memory as keep
    except ImportError:
        return False
    return keep()


def run_case(num_points: int, mode: str, precision: str, repeats: int, reference: str | None = None) -> dict:
    """One (points, mode, precision) case in this process; precision "reference" times Pointcept's PTv3 (fp32)
    from the checkout `reference` (benchmarks/ptv3_reference.py) on the same cloud."""
    if precision == "reference":
        from ptv3_reference import reference_step

        step, params = reference_step(reference, tabletop_grid(num_points), mode)
        step()  # warm-up (spconv's GEMMs are not torch ops: no flop count)
        gemm_flop = None
    else:
        step, params = pointworld_step(num_points, mode, precision)
        from torch.utils.flop_counter import FlopCounterMode

        with FlopCounterMode(display=False) as counter:
            step()  # warm-up, counting the GEMM flops (mm / addmm / bmm; CPU flash attention is not counted)
        gemm_flop = counter.get_total_flops()
    mm_before = matmul_seconds()
    wall, cpu = _clock(step, repeats)
    mm_after = matmul_seconds()
    mm_wall = statistics.median([mm_before["wall_s"], mm_after["wall_s"]])
    mm_cpu = statistics.median([mm_before["cpu_s"], mm_after["cpu_s"]])
    row = {
        "points": num_points, "mode": mode, "precision": precision, "threads": torch.get_num_threads(),
        "params": params, "repeats": repeats,
        "wall_s_median": statistics.median(wall), "wall_s_min": min(wall),
        "cpu_s_median": statistics.median(cpu), "cpu_s_min": min(cpu),
        "matmul_fp32_wall_s": mm_wall, "matmul_fp32_cpu_s": mm_cpu,
        "units_wall_median": statistics.median(wall) / mm_wall, "units_cpu_median": statistics.median(cpu) / mm_cpu,
    }  # fmt: skip
    if gemm_flop is not None:
        # the step's GEMMs at the 2048^3 matmul's own rate: a floor no implementation of these GEMMs goes under
        row.update(gemm_gflop=gemm_flop / 1e9, gemm_floor_units=gemm_flop / (2 * 2048**3))
    ref = REFERENCE_UNITS.get(mode, {}).get(num_points)
    if ref is not None and precision != "reference":
        row["reference_units"] = ref
        row["ratio_to_reference_wall"] = row["units_wall_median"] / ref
    return row


def _add_measured_ratios(cases: list[dict]) -> None:
    """Each pointworld case gets its units over the same run's reference case (same points, mode and threads):
    `ratio_to_measured_reference_cpu` (process CPU time; the steadier on a shared machine) and `_wall`."""
    refs = {(c["points"], c["mode"], c["threads"]): c for c in cases if c["precision"] == "reference"}
    for c in cases:
        ref = refs.get((c["points"], c["mode"], c["threads"]))
        if ref is not None and c is not ref:
            c["ratio_to_measured_reference_cpu"] = c["units_cpu_median"] / ref["units_cpu_median"]
            c["ratio_to_measured_reference_wall"] = c["units_wall_median"] / ref["units_wall_median"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", default="1000,3000,12000,50000")
    ap.add_argument("--skip-50k", action="store_true", help="drop 50000 from --points (slow on a shared machine)")
    ap.add_argument("--modes", default="fwd,fwd_bwd")
    ap.add_argument("--precisions", default="fp32,bf16")
    ap.add_argument("--threads", default="1,2", help="comma list of torch thread counts")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--reference", metavar="DIR",
                    help="also time Pointcept's PTv3 (fp32) from this checkout of Pointcept/PointTransformerV3 on the "
                         "same clouds, and report each case's ratio to it (benchmarks/ptv3_reference.py)")  # fmt: skip
    ap.add_argument("--case", help=argparse.SUPPRESS)  # internal: points:mode:precision in a subprocess
    args = ap.parse_args()
    if args.repeats < 1:
        raise SystemExit("--repeats: must be at least 1")
    if args.case:
        n, mode, precision = args.case.split(":")
        torch.set_num_threads(int(args.threads))
        kept = keep_freed_memory()
        row = run_case(int(n), mode, precision, args.repeats, args.reference)
        print(json.dumps({**row, "keep_freed_memory": kept}))
        return
    if args.reference:
        from ptv3_reference import load_reference

        load_reference(args.reference)  # a clear error now, not in every subprocess

    try:
        from pointworld.model.precision import bf16_support

        bf16_ok, bf16_why = bf16_support("cpu")
    except ImportError:  # an older tree (see _autocast)
        bf16_ok, bf16_why = False, "this pointworld tree has no pointworld.model.precision"
    points = [int(p) for p in args.points.split(",") if p and not (args.skip_50k and int(p) == 50000)]
    threads = [int(t) for t in args.threads.split(",") if t]
    result: dict = {"torch": torch.__version__, "bf16": bf16_why, "cases": [], "skipped": []}
    for t in threads:
        torch.set_num_threads(t)
        result[f"matmul_2048_threads{t}"] = {
            "fp32": matmul_seconds(torch.float32),
            **({"bf16": matmul_seconds(torch.bfloat16)} if bf16_ok else {}),
        }
    precisions = []
    for precision in args.precisions.split(","):
        if precision == "bf16" and not bf16_ok:
            result["skipped"].append(f"bf16: {bf16_why}")
        else:
            precisions.append(precision)
    if args.reference:
        precisions.append("reference")
    # the precisions innermost: each pointworld case runs next to its reference case (a shared machine drifts)
    for t, mode, n, precision in itertools.product(threads, args.modes.split(","), points, precisions):
        cmd = [sys.executable, __file__, "--case", f"{n}:{mode}:{precision}", "--threads", str(t),
               "--repeats", str(args.repeats)]  # fmt: skip
        if precision == "reference":
            cmd += ["--reference", args.reference]
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
        row = json.loads(out.strip().splitlines()[-1])
        result["cases"].append(row)
        print(f"{precision} threads={t} {mode} N={n}: {row['wall_s_median']:.3f} s "
              f"({row['units_wall_median']:.2f} units wall, {row['units_cpu_median']:.2f} cpu)",
              file=sys.stderr)  # fmt: skip
    _add_measured_ratios(result["cases"])
    json.dump(result, sys.stdout, indent=1)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
