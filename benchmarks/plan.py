"""Planning speed: learned-dynamics candidates/s at K = 1, 16, 64, 256, the time of one full plan per MPPI
profile, and the planner's own overhead (splines, IK residuals, costs, weighting) as a fraction of the
dynamics time, and the robot-distance features of one first-window call of 16 candidates packed together (their
shared step 0 queried once) against the same candidates packed one at a time (robot_feature_time). Prints one
JSON object (and writes it to --out when given).

Run: MUJOCO_GL=egl OMP_NUM_THREADS=1 OMP_WAIT_POLICY=PASSIVE .venv/bin/python benchmarks/plan.py \
        [--family push_box] [--ks 1 16 64 256] [--rounds 3] [--measure-profile bench] [--threads 1] \
        [--dynamics-threads 1 2] [--precision fp32|bf16|auto] [--out FILE]

learned_dynamics puts each K in one forward; learned_dynamics_planner_batches forwards K candidates as `plan run`
does, in batches of at most the profile's batch size (16), on the first --dynamics-threads value. Each K is timed
once per round, the Ks growing in one round and shrinking in the next (--rounds), and larger_k gives, per round,
each larger K's candidates per CPU second over the next smaller K's from the same round: the box's drift over
minutes cancels in those ratios, which it does not between Ks timed one after the other. Every K of 16 or more
is the same 16 sampled candidates repeated (_candidates), so it does the same work per candidate. Each rate also
gives the process's peak resident memory after its first call (peak_rss_mb; the first round runs the Ks in
growing order, and peak_rss_mb_before_calls is the level before the first).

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

BASE_CANDIDATES = 16
"""The rates' candidates: one sampled set of this many, repeated to make a larger K (below)."""


def _candidates(env, cfg, K: int, seed: int = 0):
    """K sampled candidates; K > BASE_CANDIDATES repeats the first BASE_CANDIDATES in turn. A candidate's cost
    depends on its motion (the robot tokens its sweep occupies), so K fresh samples would put a different workload
    at every K; repeated, every K >= BASE_CANDIDATES does the same work per candidate and only how it is batched
    differs."""
    basis = SplineBasis.for_config(cfg)
    gen = torch.Generator().manual_seed(seed)
    n = min(K, BASE_CANDIDATES)
    controls = sample_controls(torch.zeros(cfg.num_knots, cfg.action_dims, dtype=torch.float64), 0.3, n, gen)
    cands = offsets_to_candidates(basis.offsets(controls), env.tcp_pose(), env.openness(), cfg)
    return cands.select(np.arange(K) % n) if K > n else cands


def window_rates(world_model, scene, env, cfg, ks: list[int], rounds: int, threads: int = 1,
                 batch_size: int | None = None) -> list[dict]:  # fmt: skip
    """Candidate-windows per second of the learned dynamics at each K of `ks` (growing), on `threads` threads, in
    forwards of `batch_size` candidates (default: each K in one forward), timed one call per K per round for
    `rounds` rounds (round_order: K_1 ... K_n, then K_n ... K_1, and so on). The box's speed drifts over minutes, so
    a K timed only after another would also measure the drift; alternated, every round compares the Ks at one
    moment (larger_k), and each K is timed as often before as after its neighbour."""
    sizes = {K: min(batch_size or K, K) for K in ks}  # candidates per forward
    calls = []
    for K in ks:
        dyn = model_dynamics(world_model, batch_size=sizes[K], threads=threads)
        cands = _candidates(env, cfg, K).window(0, world_model.horizon)
        dyn(scene, cands.select(slice(0, 1)))  # warm-up
        calls.append((K, dyn, cands))
    wall = {K: [] for K in ks}
    cpu = {K: [] for K in ks}
    peak_mb = {}
    for r in range(rounds):
        for K, dyn, cands in (calls[i] for i in round_order(len(calls), r)):
            tic, cpu_tic = time.perf_counter(), time.process_time()
            dyn(scene, cands)
            wall[K].append(time.perf_counter() - tic)
            cpu[K].append(time.process_time() - cpu_tic)
            # the process's peak resident memory after the first call of each K: the first round's Ks grow, so its
            # rise is what a larger call costs
            peak_mb.setdefault(K, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    # process CPU time too: on a shared machine the wall time also measures the neighbours
    return [{"K": K, "dynamics_threads": threads, "batch_size": sizes[K], "rounds": rounds,
             "seconds_per_call": min(wall[K]), "candidates_per_s": K / min(wall[K]),
             "cpu_seconds_per_call": min(cpu[K]), "candidates_per_cpu_s": K / min(cpu[K]),
             "candidates_per_cpu_s_median": K / float(np.median(cpu[K])),
             "candidates_per_cpu_s_by_round": [K / c for c in cpu[K]], "peak_rss_mb": peak_mb[K]}
            for K in ks]  # fmt: skip


def round_order(n: int, round_index: int) -> list[int]:
    """The order the n Ks are timed in, in round `round_index`: growing in even rounds, shrinking in odd ones. In
    the same order every round the largest K always came last: 8 of 8 such rounds of `plan run`'s batches, over two
    days, gave K = 256 a lower rate than K = 64, while one process timing them back to back, 64 / 256 / 64 / 256,
    gave the same 58-63 ms per candidate. (Timed in this order, 4 more rounds still gave 0.93-0.99: the place in
    the round was not the whole of it.)"""
    order = list(range(n))
    return order if round_index % 2 == 0 else order[::-1]


def larger_k(rates: list[dict]) -> list[dict]:
    """For each K and the next larger one of `rates` (window_rates' rows): the larger K's candidates per CPU second
    over the smaller one's, per round (both timed in that round), with their median, min and max: above 1, the
    larger K planned more candidates per second."""
    out = []
    for a, b in zip(rates, rates[1:]):
        ratios = [rb / ra for ra, rb in zip(a["candidates_per_cpu_s_by_round"], b["candidates_per_cpu_s_by_round"])]
        out.append({"from_K": a["K"], "to_K": b["K"], "cpu_rate_ratio_by_round": ratios,
                    "cpu_rate_ratio_median": float(np.median(ratios)), "cpu_rate_ratio_min": min(ratios),
                    "cpu_rate_ratio_max": max(ratios)})  # fmt: skip
    return out


def robot_feature_time(scene, env, cfg, K: int, horizon: int, repeats: int = 5) -> dict:
    """CPU seconds of the robot-distance features (Table 2's d_t and the robot-follow displacements: the
    nearest-robot-point searches) of one first-window call of K candidates, medians of `repeats`, alternated:
    packed as the planner packs them (one scene, one robot start: step 0 is searched once) and as the forward
    computes them (robot_queries); the same candidates packed one at a time (nothing shared); and one at a time
    with step 0 searched twice, once for the distances and once for the robot-follow indices (what the forward did
    before robot_queries)."""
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
    parser.add_argument("--rounds", type=int, default=3,
                        help="rounds of the K cases, alternated within each (default 3)")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    if args.rounds < 1:
        raise ValueError(f"--rounds: expected at least 1, got {args.rounds}")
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
    all_rates = [row for n in args.dynamics_threads
                 for row in window_rates(world_model, prepared.scene, env, cfg, ks, args.rounds, n)]  # fmt: skip
    result["learned_dynamics"] = all_rates
    # what `plan run` does with K samples: forwards of at most the profile's batch size (one forward of 256
    # candidates is slower per candidate than sixteen of 16 on a CPU: its gathers and scatters leave the caches)
    batched = window_rates(world_model, prepared.scene, env, cfg, ks, args.rounds, args.dynamics_threads[0],
                           cfg.batch_size)  # fmt: skip
    result["learned_dynamics_planner_batches"] = batched
    first = [r for r in all_rates if r["dynamics_threads"] == args.dynamics_threads[0]]
    result["larger_k"] = {"one_forward": larger_k(first), "planner_batches": larger_k(batched)}
    result["robot_distance_features"] = robot_feature_time(prepared.scene, env, cfg, 16, world_model.horizon)
    plans = [measured_plan(world_model, prepared, env, cfg, n, args.measure_profile) for n in args.dynamics_threads]
    result["measured_plan"], result["measured_plan_by_threads"] = plans[0][0], [row for row, _ in plans]
    plan = plans[0][1]
    t = plan.timings
    windows = -(-cfg.horizon // world_model.horizon)
    overhead_per_candidate = t["planner_s"] / plan.candidates_evaluated
    # seconds per candidate-window in the real plan, rescaled by the single-call rates at other batch sizes
    measured_window_s = t["dynamics_s"] / (plan.candidates_evaluated * windows)
    by_k = {r["K"]: r["candidates_per_s"] for r in first}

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
