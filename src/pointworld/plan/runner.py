"""One planning episode in simulation: prepare the scene, build the dynamics, plan, execute, judge.

The env is a pointworld.plan.env.ArmEnv at its start state (families.make_env leaves `start_scene` /
`start_capture` on it). Steps:

1. The captured cloud (1 cm voxels) is cut to the region near the task (PLAN_RADIUS) and thinned to the
   world model's 1.5 cm grid (PLAN_VOXEL) for every dynamics, so all four plan on the same points; the task
   is resolved on the thinned cloud.
2. The dynamics: 'model' (a WorldModel chained over its H windows), 'oracle' (pointworld.plan.oracle, the
   simulator itself), 'zero_motion', 'gripper_follow'.
3. MPPI (pointworld.plan.mppi) with the IK reachability residual of the env's arm (pointworld.plan.ik).
4. Execution through the env's A.9 path; for replanning, the scene is observed again after each executed
   chunk by following the same captured points to where they are now (their body / flex attachments: the
   simulated counterpart of a point tracker), so task points and their targets keep their identity.
5. Success by families.judge_success (the simulator's criterion) when available, and the executed
   task-point error from the attachments.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from pointworld.geometry.voxel import voxel_sample_indices
from pointworld.plan.config import MPPIConfig
from pointworld.plan.costs import TaskPoints
from pointworld.plan.dynamics import Dynamics, gripper_follow_dynamics, model_dynamics, zero_motion_dynamics
from pointworld.plan.mppi import EpisodeResult, run_episode
from pointworld.plan.task import Task, resolve_task
from pointworld.types import SceneState

DYNAMICS: tuple[str, ...] = ("oracle", "model", "zero_motion", "gripper_follow")
PLAN_VOXEL = 0.015
"""Voxel size (metres) the captured cloud is thinned to before planning: the model's training grid."""
PLAN_RADIUS = 0.25
"""Only points within this horizontal distance (metres) of a task point or the TCP are planned on: the rest
of the table cannot matter within 3 s and would only slow the model down on a CPU."""
GRIPPER_FOLLOW_RADIUS = 0.05
"""gripper_follow attachment radius (EvalConfig.gripper_follow_radius)."""


@dataclasses.dataclass
class Prepared:
    """A task resolved on the thinned start scene: scene (N points), object ids (N,), task points, and
    `keep` (N,) the indices of the thinned points in the full capture."""

    scene: SceneState
    object_ids: np.ndarray
    task: TaskPoints
    keep: np.ndarray


def thin_scene(
    scene: SceneState, object_ids: np.ndarray, voxel: float = PLAN_VOXEL, keep: np.ndarray | None = None
) -> tuple[SceneState, np.ndarray, np.ndarray]:
    """(scene, object ids, kept indices) with one point per `voxel` voxel (deterministic), optionally only
    among the candidate indices `keep`."""
    pool = np.arange(scene.num_points) if keep is None else np.asarray(keep)
    keep = np.sort(pool[voxel_sample_indices(scene.points[pool].astype(np.float64), voxel)])
    sub = SceneState(
        points=scene.points[keep],
        colors=scene.colors[keep],
        normals=scene.normals[keep],
        depth_valid=scene.depth_valid[keep],
        features=None if scene.features is None else scene.features[keep],
        source_points=None if scene.source_points is None else scene.source_points[keep],
    )
    return sub, np.asarray(object_ids)[keep], keep


def near_task(scene: SceneState, task_indices: np.ndarray, tcp: np.ndarray, radius: float) -> np.ndarray:
    """Indices of the points within `radius` (horizontally, metres) of a task point or of the TCP (3,)."""
    from scipy.spatial import cKDTree

    anchors = np.concatenate([scene.points[task_indices, :2], tcp[None, :2]]).astype(np.float64)
    dist, _ = cKDTree(anchors).query(scene.points[:, :2].astype(np.float64))
    return np.flatnonzero(dist <= radius)


def prepare(env, task: Task, voxel: float = PLAN_VOXEL, radius: float | None = PLAN_RADIUS) -> Prepared:
    """Thin the env's start capture (to the points near the task when `radius` is set) and resolve the task."""
    scene, ids = env.start_scene if getattr(env, "start_scene", None) is not None else env.capture()
    views = env.start_capture.views if getattr(env, "start_capture", None) is not None else None
    region = None
    if radius is not None:
        full_idx, _ = resolve_task(task, scene, ids, env.object_names, views)
        region = near_task(scene, full_idx, env.tcp_pose()[:3, 3], radius)
    sub, sub_ids, keep = thin_scene(scene, ids, voxel, region)
    idx, targets = resolve_task(task, sub, sub_ids, env.object_names, views)
    return Prepared(sub, sub_ids, TaskPoints(idx, targets, sub.points[idx].astype(np.float64)), keep)


def build_dynamics(name: str, env, cfg: MPPIConfig, world_model=None, threads: int | None = None) -> Dynamics:
    """The named dynamics for planning in `env` (the model needs a WorldModel; `threads`: its forwarding threads,
    default pointworld.parallel.default_threads)."""
    if name == "oracle":
        from pointworld.plan.oracle import OracleDynamics

        return OracleDynamics(env)
    if name == "model":
        if world_model is None:
            raise ValueError("--dynamics model: needs a checkpoint (--checkpoint, default: the shipped one)")
        from pointworld.model.official.model import OfficialPointWorld

        if isinstance(world_model, OfficialPointWorld):  # a converted release checkpoint (issue 12)
            from pointworld.plan.official_dynamics import official_dynamics

            capture = getattr(env, "start_capture", None) or getattr(env, "last_capture", None)
            return official_dynamics(world_model, capture.views if capture is not None else [], cfg.batch_size)
        if world_model.horizon != cfg.window:
            cfg = dataclasses.replace(cfg, window=world_model.horizon)
        return model_dynamics(world_model, batch_size=cfg.batch_size, threads=threads)
    if name == "zero_motion":
        return zero_motion_dynamics(cfg.window, cfg.batch_size)
    if name == "gripper_follow":
        return gripper_follow_dynamics(GRIPPER_FOLLOW_RADIUS, cfg.window, cfg.batch_size)
    raise ValueError(f"--dynamics: expected one of {list(DYNAMICS)}, got {name!r}")


def arm_reachability(env) -> Callable[[np.ndarray], np.ndarray]:
    """IK residual (K,) of candidate TCP paths (K, L+1, 4, 4) from the env's current joints (frame 0 is the
    current pose, so it is skipped)."""
    q = env.arm_q()
    return lambda poses: env.ik.residual(poses[:, 1:], q)


def tracked_observer(env, prepared: Prepared) -> Callable[[Any], tuple[SceneState, TaskPoints]]:
    """observe(env) -> (scene, task points): the prepared points followed to their current positions."""
    assignment = env.attachments_for(prepared.scene.points.astype(np.float64))

    def observe(e) -> tuple[SceneState, TaskPoints]:
        now = e.point_positions(assignment).astype(np.float32)
        scene = dataclasses.replace(prepared.scene, points=now, source_points=now)
        t = prepared.task
        return scene, TaskPoints(t.indices, t.targets, now[t.indices].astype(np.float64))

    return observe


def run_task(
    env,
    task: Task,
    dynamics_name: str,
    cfg: MPPIConfig,
    world_model=None,
    replan_every: int | None = None,
    progress: Callable[[str], None] | None = None,
    threads: int | None = None,
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Plan and execute `task` in `env` (at its start state) with the named dynamics (the model's forwards on
    `threads` threads; see build_dynamics).

    Returns (report, arrays): report is JSON-ready (cost terms of every plan, success and the measured
    values, executed task-point error, timings, model calls); arrays hold what the picture needs (start
    points, task indices, targets, predicted and executed positions, planned and executed TCP paths).
    """
    tic = time.perf_counter()
    prepared = prepare(env, task)
    dynamics = build_dynamics(dynamics_name, env, cfg, world_model, threads)
    observe = tracked_observer(env, prepared)
    openness = task.gripper.openness if task.gripper.pregrasp is None else env.openness()
    prepare_s = time.perf_counter() - tic
    episode: EpisodeResult = run_episode(
        env, prepared.scene, prepared.task, dynamics, cfg, openness=openness, reachability=arm_reachability,
        replan_every=replan_every, observe=observe, progress=progress,
    )  # fmt: skip
    executed_scene, _ = observe(env)
    t = prepared.task
    err = np.linalg.norm(executed_scene.points[t.indices] - t.targets, axis=-1)
    predicted_err = np.linalg.norm(episode.plans[0].predicted[-1, t.indices] - t.targets, axis=-1)
    start_err = np.linalg.norm(prepared.scene.points[t.indices] - t.targets, axis=-1)
    success, measured = _judge(env, task, err)
    report = {
        "task": task.name,
        "family": task.scene.family,
        "dynamics": dynamics_name,
        "mode": "open_loop" if len(episode.plans) == 1 else "replan",
        "replan_every": replan_every,
        "success": bool(success),
        "measured": measured,
        "num_scene_points": prepared.scene.num_points,
        "num_task_points": int(len(t.indices)),
        "start_error_m": float(start_err.mean()),
        "predicted_error_m": float(predicted_err.mean()),
        "final_error_m": float(err.mean()),
        "plans": [
            {
                "costs": p.costs,
                "timings_s": p.timings,
                "dynamics_calls": p.dynamics_calls,
                "candidates_evaluated": p.candidates_evaluated,
                "iterations": p.log,
            }
            for p in episode.plans
        ],  # fmt: skip
        "planning_s": episode.planning_s,
        "planning_s_per_plan": episode.planning_s / len(episode.plans),
        "dynamics_calls": episode.dynamics_calls,
        "dynamics_calls_per_plan": episode.dynamics_calls / len(episode.plans),
        "execution": [_execution_summary(x) for x in episode.executed],
        "prepare_s": prepare_s,
        "wall_s": time.perf_counter() - tic,
    }
    arrays = {
        "start": prepared.scene.points,
        "colors": prepared.scene.colors,
        "task_indices": t.indices,
        "targets": t.targets,
        "predicted": episode.plans[0].predicted[-1],
        "executed": executed_scene.points,
        "planned_tcp": episode.plans[0].plan.poses[0, :, :3, 3],
        "executed_tcp": np.concatenate([_reached(x) for x in episode.executed]) if episode.executed else None,
    }
    return report, arrays


def _judge(env, task: Task, err: np.ndarray) -> tuple[bool, dict[str, Any]]:
    """families.judge_success for a benchmark env (one made by families.make_env), else the task's
    points_within test on the executed errors `err` (M,)."""
    if getattr(env, "start_capture", None) is not None:
        from pointworld.plan.families import judge_success

        ok, measured = judge_success(env, task)
        return ok, {k: (float(v) if isinstance(v, (np.floating, float)) else v) for k, v in measured.items()}
    s = task.success
    if s.kind != "points_within":
        raise ValueError(f"success.kind: {s.kind!r} needs a benchmark env (pointworld.plan.families.make_env)")
    frac = float((err <= s.threshold_m).mean())
    return frac >= s.fraction, {"fraction_within": frac, "mean_error": float(err.mean())}


def _reached(execution: dict) -> np.ndarray:
    """(L, 3) reached TCP positions from an execution report (whatever key the executor uses)."""
    for key in ("reached_poses", "reached", "poses"):
        if key in execution:
            return np.asarray(execution[key])[:, :3, 3]
    return np.zeros((0, 3))


def _execution_summary(execution: dict) -> dict[str, Any]:
    """JSON-ready scalars of an execution report (arrays summarised by their max)."""
    out = {}
    for k, v in execution.items():
        if isinstance(v, (bool, int, float, str)) or v is None:
            out[k] = v
        elif isinstance(v, np.ndarray) and v.dtype.kind == "f" and v.ndim <= 1 and v.size:
            out[f"{k}_max"] = float(v.max())
    return out
