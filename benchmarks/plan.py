"""Planning speed: learned-dynamics candidates/s at K = 1, 16, 64, 256, the time of one full plan per MPPI
profile, and the planner's own overhead (splines, IK residuals, costs, weighting) as a fraction of the
dynamics time, and the robot-distance features of one first-window call of 16 candidates packed together (their
shared step 0 queried once) against the same candidates packed one at a time (robot_feature_time). Prints one
JSON object (and writes it to --out when given).

Run: MUJOCO_GL=egl OMP_NUM_THREADS=1 OMP_WAIT_POLICY=PASSIVE .venv/bin/python benchmarks/plan.py \
        [--family push_box] [--ks 1 16 64 256] [--measure-profile bench] [--threads 1] \
        [--dynamics-threads 1 2] [--precision fp32|bf16|auto] [--out FILE]

Each rate also gives the process's peak resident memory after it (peak_rss_mb; the Ks run in growing order, and
peak_rss_mb_before_calls is the level before the first). learned_dynamics puts each K in one forward;
learned_dynamics_planner_batches times the K > batch-size cases as `plan run` forwards them, in batches of the
profile's batch size (16), on the first --dynamics-threads value.

--dynamics-threads: the learned dynamics' forwarding threads (pointworld.parallel; `plan run --threads`), each
value measured in turn in the same run; the rates and the full plan are reported per value, and the profile
estimates use the first.

The scene is a benchmark family's start capture prepared as `plan run` prepares it (near-task region,
1.5 cm voxels). Candidates/s counts one H = 10 window per candidate (one model call covers K of them).
One plan of --measure-profile is timed in full with the shipped model; the paper and cpu profiles are
extrapolated from it as (samples x iterations + 1) x windows / measured candidate-windows/s at their
batch size + the measured planner overhead per candidate, and marked "extrapolated".
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from pathlib import Path

import numpy as np
import torch

from pointworld.data.features import robot_follow_displacements, robot_queries, scene_features
from pointworld.plan.candidates import robot_flows_for
from pointworld.plan.commands import load_planning_model
from pointworld.plan.config import PROFILES, mppi_profile
from pointworld.plan.dynamics import model_dynamics, pack_window
from pointworld.plan.families import default_task, make_env
from pointworld.plan.mppi import plan_mppi
from pointworld.plan.runner import arm_reachability, prepare
from pointworld.plan.splines import SplineBasis, offsets_to_candidates, sample_controls


def _candidates(env, cfg, K: int, seed: int = 0):
    basis = SplineBasis.for_config(cfg)
    gen = torch.Generator().manual_seed(seed)
    controls = sample_controls(torch.zeros(cfg.num_knots, cfg.action_dims, dtype=torch.float64), 0.3, K, gen)
    return offsets_to_candidates(basis.offsets(controls), env.tcp_pose(), env.openness(), cfg)


def window_rate(world_model, scene, env, cfg, K: int, repeats: int, threads: int = 1,
                batch_size: int | None = None) -> dict:  # fmt: skip
    """Candidate-windows per second of the learned dynamics with K candidates per call, on `threads` threads, in
    forwards of `batch_size` candidates (default K: all in one forward)."""
    dyn = model_dynamics(world_model, batch_size=batch_size or K, threads=threads)
    cands = _candidates(env, cfg, K).window(0, world_model.horizon)
    dyn(scene, cands.select(slice(0, 1)))  # warm-up
    times, cpu = [], []
    for _ in range(repeats):
        tic, cpu_tic = time.perf_counter(), time.process_time()
        dyn(scene, cands)
        times.append(time.perf_counter() - tic)
        cpu.append(time.process_time() - cpu_tic)
    best = min(times)
    # process CPU time too: on a shared machine the wall time also measures the neighbours
    # the process's peak resident memory so far: the cases run by growing K, so its rise is what a larger call costs
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"K": K, "dynamics_threads": threads, "batch_size": batch_size or K,
            "seconds_per_call": best, "candidates_per_s": K / best, "cpu_seconds_per_call": min(cpu),
            "candidates_per_cpu_s": K / min(cpu), "repeats": repeats, "peak_rss_mb": peak_mb}


def robot_feature_time(scene, env, cfg, K: int, horizon: int, repeats: int = 5) -> dict:
    """CPU seconds of the robot-distance features (Table 2's d_t and the robot-follow displacements: the kd-tree
    queries) of one first-window call of K candidates, medians of `repeats`, alternated: packed as the planner packs
    them (one scene, one robot start: step 0 is queried once) and as the forward computes them (robot_queries);
    the same candidates packed one at a time (nothing shared); and one at a time with step 0 queried twice, once
    for the distances and once for the robot-follow indices (what the forward did before robot_queries)."""
    cands = _candidates(env, cfg, K).window(0, horizon)
    points = torch.as_tensor(scene.points, dtype=torch.float32).expand(K, -1, -1)

    def pack(part: slice):
        return pack_window(points[part], scene, robot_flows_for(cands.select(part), 0, horizon))[0]

    def forward_way(batch) -> None:
        queried, nearest = robot_queries(batch)
        scene_features(queried)
        robot_follow_displacements(queried, nearest)

    def step0_twice(batch) -> None:
        scene_features(batch)
        robot_follow_displacements(batch)

    packed, singles = [pack(slice(0, K))], [pack(slice(k, k + 1)) for k in range(K)]
    cases = {"packed": (packed, forward_way), "one_by_one": (singles, forward_way),
             "one_by_one_step0_twice": (singles, step0_twice)}  # fmt: skip
    times = {name: [] for name in cases}
    for _ in range(repeats):
        for name, (batches, features) in cases.items():
            tic = time.process_time()
            for batch in batches:
                features(batch)
            times[name].append(time.process_time() - tic)
    out = {"K": K, "repeats": repeats}
    out.update({f"{name}_cpu_s": float(np.median(t)) for name, t in times.items()})
    return out


def measured_plan(world_model, prepared, env, cfg, threads: int, profile: str):
    """One full plan with the model on `threads` threads, IK residual included: (its row, the plan)."""
    dyn = model_dynamics(world_model, batch_size=cfg.batch_size, threads=threads)
    tic, cpu_tic = time.perf_counter(), time.process_time()
    plan = plan_mppi(prepared.scene, env.tcp_pose(), env.openness(), dyn, prepared.task, cfg, arm_reachability(env))
    wall, cpu = time.perf_counter() - tic, time.process_time() - cpu_tic
    t = plan.timings
    row = {
        "profile": profile, "dynamics_threads": threads,
        "samples": cfg.num_samples, "iterations": cfg.iterations, "wall_s": wall, "cpu_s": cpu,
        "dynamics_s": t["dynamics_s"], "planner_s": t["planner_s"],
        "planner_overhead_fraction": t["planner_s"] / t["dynamics_s"],
        "model_calls": plan.dynamics_calls, "candidates": plan.candidates_evaluated,
    }  # fmt: skip
    return row, plan


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--family", default="push_box")
    parser.add_argument("--index", type=int, default=0)
    parser.add_argument("--ks", type=int, nargs="+", default=[1, 16, 64, 256])
    parser.add_argument("--measure-profile", default="bench", help="profile planned in full with the model")
    parser.add_argument("--checkpoint", type=Path, default=None)
    parser.add_argument("--precision", choices=("fp32", "bf16", "auto"), default="fp32",
                        help="the model's arithmetic (default fp32; bf16 needs AMX or AVX-512 BF16, auto picks it "
                        "where present), as `plan run --precision`")  # fmt: skip
    parser.add_argument("--threads", type=int, default=1, help="torch threads of this process")
    parser.add_argument("--dynamics-threads", type=int, nargs="+", default=[1],
                        help="forwarding threads of the learned dynamics, each measured (default 1)")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    env = make_env(args.family, 0, args.index)
    task = default_task(args.family, 0, args.index)
    prepared = prepare(env, task)
    world_model, checkpoint = load_planning_model(args.checkpoint, args.precision)
    cfg = mppi_profile(args.measure_profile)
    result = {
        "family": args.family, "index": args.index, "threads": args.threads,
        "dynamics_threads": args.dynamics_threads, "checkpoint": str(checkpoint),
        "precision": getattr(world_model, "precision", "fp32"),
        "num_scene_points": prepared.scene.num_points, "num_robot_points": 500,
        "window": world_model.horizon,
    }  # fmt: skip
    ks = sorted(set(args.ks))  # growing, so each case's peak_rss_mb shows what its K adds
    result["peak_rss_mb_before_calls"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    all_rates = [window_rate(world_model, prepared.scene, env, cfg, K, 3 if K <= 64 else 2, n)
                 for n in args.dynamics_threads for K in ks]  # fmt: skip
    result["learned_dynamics"] = all_rates
    # what `plan run` does with K samples: forwards of the profile's batch size (one forward of 256 candidates is
    # slower per candidate than sixteen of 16 on a CPU: its gathers and scatters leave the caches)
    result["learned_dynamics_planner_batches"] = [
        window_rate(world_model, prepared.scene, env, cfg, K, 2, args.dynamics_threads[0], cfg.batch_size)
        for K in ks if K > cfg.batch_size
    ]  # fmt: skip
    result["robot_distance_features"] = robot_feature_time(prepared.scene, env, cfg, 16, world_model.horizon)
    plans = [measured_plan(world_model, prepared, env, cfg, n, args.measure_profile) for n in args.dynamics_threads]
    result["measured_plan"], result["measured_plan_by_threads"] = plans[0][0], [row for row, _ in plans]
    plan = plans[0][1]
    t = plan.timings
    rates = [r for r in all_rates if r["dynamics_threads"] == args.dynamics_threads[0]]
    windows = -(-cfg.horizon // world_model.horizon)
    overhead_per_candidate = t["planner_s"] / plan.candidates_evaluated
    # seconds per candidate-window in the real plan, rescaled by the single-call rates at other batch sizes
    measured_window_s = t["dynamics_s"] / (plan.candidates_evaluated * windows)
    by_k = {r["K"]: r["candidates_per_s"] for r in rates}

    def nearest(k: int) -> int:
        return min(by_k, key=lambda x: abs(x - k))

    estimates = {}
    for name, prof in PROFILES.items():
        n = prof.num_samples * prof.iterations + 1
        k = nearest(prof.batch_size)
        dyn_s = n * windows * measured_window_s * by_k[nearest(cfg.batch_size)] / by_k[k]
        estimates[name] = {
            "samples": prof.num_samples, "iterations": prof.iterations, "batch_size": prof.batch_size,
            "candidates": n, "model_calls": -(-prof.num_samples // prof.batch_size) * prof.iterations * windows
            + windows, "rate_from_K": k, "dynamics_s": dyn_s, "planner_s": n * overhead_per_candidate,
            "plan_s": dyn_s + n * overhead_per_candidate, "extrapolated": name != args.measure_profile,
        }  # fmt: skip
    estimates[args.measure_profile].update(dynamics_s=t["dynamics_s"], planner_s=t["planner_s"],
                                           plan_s=t["total_s"])  # fmt: skip
    result["plan_time_by_profile"] = estimates
    env.close()
    text = json.dumps(result, indent=1, default=lambda v: float(v) if isinstance(v, np.floating) else str(v))
    print(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    try:
        main()
    except ValueError as e:  # a bad flag or a CPU without bf16: the reason, not a traceback
        raise SystemExit(f"benchmarks/plan.py: {e}") from None
