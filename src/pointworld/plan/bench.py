"""The closed-loop planning benchmark: task families x fixed-seed configurations x dynamics x open loop /
replanning, every episode planned, executed and judged in simulation.

Each finished episode is appended (one JSON line, flushed) to `<out>.episodes.jsonl`, and a rerun with
the same settings skips the episodes already there, so an interrupted benchmark resumes. The summary
table has, per family, dynamics and mode: success rate, mean final task-point error, planning time per
plan and dynamics (model) calls per plan.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pointworld.atomic import atomic_write_text
from pointworld.plan.config import MPPIConfig

MODES: tuple[str, ...] = ("open_loop", "replan")


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    """What the benchmark runs."""

    families: tuple[str, ...]
    """Task families (pointworld.plan.families.FAMILIES)."""
    configurations: int = 10
    """Initial configurations per family (indices 0..n-1 of the fixed-seed draw)."""
    seed: int = 0
    """Seed of the configuration draw."""
    dynamics: tuple[str, ...] = ("oracle", "model", "zero_motion", "gripper_follow")
    """Dynamics to compare."""
    modes: tuple[str, ...] = MODES
    """'open_loop' (one plan, all executed, as the paper) and/or 'replan' (warm-started every replan_every steps)."""
    replan_every: int = 10
    """Executed steps between replans in 'replan' mode."""


def _key(r: dict[str, Any]) -> tuple:
    return (r["family"], r["index"], r["dynamics"], r["mode"])


def _load_done(path: Path, settings: dict[str, Any]) -> dict[tuple, dict[str, Any]]:
    """Finished episodes of an earlier run with the same settings (others are ignored)."""
    done = {}
    if not path.is_file():
        return done
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        try:
            r = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line cut by an interruption (or damaged bytes)
        if isinstance(r, dict) and r.get("settings") == settings:
            done[_key(r)] = r
    return done


def summarise(episodes: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (family, dynamics, mode): n, success rate, mean final error, planning s per plan, calls per plan."""
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for r in episodes:
        groups.setdefault((r["family"], r["dynamics"], r["mode"]), []).append(r)
    rows = []
    for (family, dyn, mode), rs in sorted(groups.items()):
        rows.append({
            "family": family, "dynamics": dyn, "mode": mode, "n": len(rs),
            "success_rate": float(np.mean([r["success"] for r in rs])),
            "final_error_m": float(np.mean([r["final_error_m"] for r in rs])),
            "start_error_m": float(np.mean([r["start_error_m"] for r in rs])),
            "planning_s_per_plan": float(np.mean([r["planning_s_per_plan"] for r in rs])),
            "dynamics_calls_per_plan": float(np.mean([r["dynamics_calls_per_plan"] for r in rs])),
        })  # fmt: skip
    return rows


def run_bench(bench: BenchConfig, cfg: MPPIConfig, out: Path, world_model=None, checkpoint: str | None = None,
              progress: bool = True, threads: int | None = None) -> dict[str, Any]:  # fmt: skip
    """Run (or resume) the benchmark; writes `out` (JSON summary) and `<out>.episodes.jsonl`. threads: the
    model's forwarding threads (run_task); not a setting of the episodes, which resume across thread counts."""
    from tqdm import tqdm

    from pointworld.plan.families import default_task, make_env
    from pointworld.plan.runner import run_task

    for m in bench.modes:
        if m not in MODES:
            raise ValueError(f"--modes: expected values from {list(MODES)}, got {m!r}")
    if "model" in bench.dynamics and world_model is None:
        raise ValueError("--dynamics model: needs a world model (--checkpoint)")
    settings = {"mppi": dataclasses.asdict(cfg), "seed": bench.seed, "replan_every": bench.replan_every,
                "checkpoint": checkpoint}  # fmt: skip
    log_path = out.with_name(out.name + ".episodes.jsonl")
    done = _load_done(log_path, settings)
    todo = [(f, i, d, m) for f in bench.families for i in range(bench.configurations)
            for d in bench.dynamics for m in bench.modes]  # fmt: skip
    tic = time.perf_counter()
    bar = tqdm(total=len(todo), initial=sum(k in done for k in todo), unit="episode", disable=not progress,
               dynamic_ncols=True, desc="plan bench")  # fmt: skip
    out.parent.mkdir(parents=True, exist_ok=True)
    with log_path.open("a") as log:
        for family in bench.families:
            for index in range(bench.configurations):
                pending = [k for k in todo if k[:2] == (family, index) and k not in done]
                if not pending:
                    continue
                env = make_env(family, bench.seed, index)
                start = env.save_state()
                task = default_task(family, bench.seed, index)
                for _, _, dyn, mode in pending:
                    env.restore_state(start)
                    every = bench.replan_every if mode == "replan" else None
                    report, _ = run_task(env, task, dyn, cfg, world_model, replan_every=every, threads=threads)
                    record = {
                        "family": family, "index": index, "dynamics": dyn, "mode": mode, "settings": settings,
                        **{k: report[k] for k in ("success", "measured", "final_error_m", "start_error_m",
                                                  "predicted_error_m", "planning_s", "planning_s_per_plan",
                                                  "dynamics_calls", "dynamics_calls_per_plan", "wall_s")},
                        "costs": [p["costs"] for p in report["plans"]],
                        "timings_s": [p["timings_s"] for p in report["plans"]],
                    }  # fmt: skip
                    log.write(json.dumps(record) + "\n")
                    log.flush()
                    done[_key(record)] = record
                    bar.update(1)
                    bar.set_postfix_str(f"{family}#{index} {dyn}/{mode}: {'ok' if report['success'] else 'fail'}")
                env.close()
    bar.close()
    episodes = [done[k] for k in todo]
    result = {
        "families": list(bench.families),
        "configurations": bench.configurations,
        "dynamics": list(bench.dynamics),
        "modes": list(bench.modes),
        "settings": settings,
        "table": summarise(episodes),
        "episodes": [{k: v for k, v in r.items() if k != "settings"} for r in episodes],
        "wall_s_this_run": time.perf_counter() - tic,
    }
    atomic_write_text(out, json.dumps(result, indent=1) + "\n")
    return result
