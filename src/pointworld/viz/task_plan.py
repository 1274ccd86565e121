"""Planning a GUI-specified task in simulation, keeping what the task view draws.

The same steps as pointworld.plan.runner.run_task (prepare the thinned scene, build the dynamics, MPPI
with the arm's IK reachability, execute, judge with the simulator), built from the runner's public pieces,
with one addition: the dynamics is wrapped so the gripper paths of every sampled candidate are kept, and
the view can draw the last iteration's samples next to the nominal and the executed path.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from pointworld.plan.task import Task


class RecordingDynamics:
    """A Dynamics that passes everything to `inner` and keeps each batch's TCP paths (K, L+1, 3)."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.paths: list[np.ndarray] = []

    @property
    def calls(self) -> int:
        return int(getattr(self.inner, "calls", 0))

    def __call__(self, scene, candidates):
        self.paths.append(candidates.poses[:, :, :3, 3].copy())
        return self.inner(scene, candidates)


@dataclass
class PlanOutcome:
    """What one planning run gives the view. P task points, L steps, S sampled candidates kept.

    candidates: (S, L+1, 3) TCP paths of the last MPPI iteration's samples; nominal: (L+1, 3) the final
    nominal (the MPPI mean); plan: (L+1, 3) the executed plan (the best candidate); task_start/targets/
    predicted/executed: (P, 3) the task points at the start, their targets, where the dynamics predicted
    them after the plan, and where the simulator put them; executed_tcp: (L', 3) reached TCP positions;
    success / measured: the simulator's judgement; report: JSON-ready numbers.
    """

    candidates: np.ndarray
    nominal: np.ndarray
    plan: np.ndarray
    task_start: np.ndarray
    targets: np.ndarray
    predicted: np.ndarray
    executed: np.ndarray
    executed_tcp: np.ndarray
    success: bool
    measured: dict[str, Any]
    report: dict[str, Any]


def plan_and_execute(env, task: Task, dynamics_name: str, cfg, world_model=None) -> PlanOutcome:
    """Plan `task` open loop in `env` (at its start state) with the named dynamics, execute, and judge."""
    from pointworld.plan.families import judge_success
    from pointworld.plan.mppi import run_episode
    from pointworld.plan.runner import arm_reachability, build_dynamics, prepare, tracked_observer
    from pointworld.plan.splines import SplineBasis, offsets_to_candidates

    tic = time.perf_counter()
    prepared = prepare(env, task)
    dynamics = RecordingDynamics(build_dynamics(dynamics_name, env, cfg, world_model))
    observe = tracked_observer(env, prepared)
    openness = task.gripper.openness if task.gripper.pregrasp is None else env.openness()
    start_pose = env.tcp_pose()
    episode = run_episode(env, prepared.scene, prepared.task, dynamics, cfg, openness=openness,
                          reachability=arm_reachability, observe=observe)  # fmt: skip
    executed_scene, _ = observe(env)
    first = episode.plans[0]
    nominal = offsets_to_candidates(SplineBasis.for_config(cfg).offsets(first.nominal[None]), start_pose,
                                    openness, cfg).poses[0, :, :3, 3]  # fmt: skip
    # The last iteration's samples: the batches before the final nominal's own evaluation.
    sampled = np.concatenate(dynamics.paths[:-1]) if len(dynamics.paths) > 1 else dynamics.paths[0]
    sampled = sampled[-cfg.num_samples :]
    t = prepared.task
    success, measured = judge_success(env, task)
    reached = [np.asarray(x["reached"])[:, :3, 3] for x in episode.executed]  # executor: (L, 4, 4) per chunk
    report = {
        "task": task.name,
        "dynamics": dynamics_name,
        "success": bool(success),
        "measured": {k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in measured.items()},
        "costs": first.costs,
        "num_scene_points": prepared.scene.num_points,
        "num_task_points": int(len(t.indices)),
        "planning_s": episode.planning_s,
        "wall_s": time.perf_counter() - tic,
    }
    return PlanOutcome(
        candidates=sampled,
        nominal=nominal,
        plan=first.plan.poses[0, :, :3, 3],
        task_start=prepared.scene.points[t.indices].astype(np.float64),
        targets=t.targets,
        predicted=first.predicted[-1, t.indices].astype(np.float64),
        executed=executed_scene.points[t.indices].astype(np.float64),
        executed_tcp=np.concatenate(reached) if reached else np.zeros((0, 3)),
        success=bool(success),
        measured=report["measured"],
        report=report,
    )
