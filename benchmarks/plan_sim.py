"""Time the simulation side of planning per task family; prints one JSON object.

Per family: physics microseconds per 2 ms step at the start state, the oracle's candidates per second (K
candidates of L steps of 0.1 s, each driven through the executor's path on the simulated arm), the batched IK
reachability residual for K x L poses, and one executed plan of L steps. A shared machine's load changes these
numbers; `load_average` is recorded with them.

Run: MUJOCO_GL=egl .venv/bin/python benchmarks/plan_sim.py [--families push_box fold_cloth] [--k 16] [--steps 30]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import mujoco
import numpy as np


def _straight_candidates(env, k: int, steps: int, rng: np.random.Generator):
    """K straight TCP paths of `steps` frames, 1 cm per frame in random horizontal directions."""
    from pointworld.plan.candidates import Candidates

    start = env.tcp_pose()
    poses = np.repeat(start[None, None], k, axis=0).repeat(steps + 1, axis=1)
    angle = rng.uniform(-np.pi, np.pi, k)
    direction = np.stack([np.cos(angle), np.sin(angle), np.zeros(k)], axis=-1)  # (K, 3)
    poses[:, :, :3, 3] += np.arange(steps + 1)[None, :, None] * 0.01 * direction[:, None]
    return Candidates(poses, np.full((k, steps + 1), env.openness()))


def bench_family(family: str, k: int, steps: int) -> dict:
    from pointworld.plan.families import make_env
    from pointworld.plan.oracle import OracleDynamics

    tic = time.perf_counter()
    env = make_env(family, 0, 0)
    build_s = time.perf_counter() - tic
    state = env.save_state()
    m, d = env.model, env.data
    n = 250
    tic = time.perf_counter()
    for _ in range(n):
        mujoco.mj_step(m, d)
    step_us = (time.perf_counter() - tic) / n * 1e6
    env.restore_state(state)
    scene, _ = env.capture()
    cands = _straight_candidates(env, k, steps, np.random.default_rng(0))
    oracle = OracleDynamics(env)
    tic = time.perf_counter()
    oracle(scene, cands)
    oracle_s = time.perf_counter() - tic
    tic = time.perf_counter()
    env.ik_residual(np.repeat(cands.poses, max(1, 256 // k), axis=0))
    ik_s = time.perf_counter() - tic
    tic = time.perf_counter()
    env.execute(cands.poses[0, 1:], cands.openness[0, 1:])
    execute_s = time.perf_counter() - tic
    env.close()
    return {
        "build_s": round(build_s, 3),
        "physics_us_per_step": round(step_us, 1),
        "oracle_candidates_per_s": round(k / oracle_s, 2),
        "oracle_s_per_call": round(oracle_s, 3),
        "ik_residual_s_256xL": round(ik_s, 3),
        "execute_s": round(execute_s, 3),
        "scene_points": scene.num_points,
    }


def main() -> None:
    from pointworld.plan.families import FAMILIES

    parser = argparse.ArgumentParser()
    parser.add_argument("--families", nargs="+", default=list(FAMILIES))
    parser.add_argument("--k", type=int, default=16, help="oracle candidates per call")
    parser.add_argument("--steps", type=int, default=30, help="L, steps of 0.1 s per candidate")
    args = parser.parse_args()
    out = {"k": args.k, "steps": args.steps, "load_average": os.getloadavg(), "families": {}}
    for family in args.families:
        out["families"][family] = bench_family(family, args.k, args.steps)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")
    main()
