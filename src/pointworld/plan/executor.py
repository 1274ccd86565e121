"""The A.9 execution path: workspace clip -> interpolation in steps of <= 5 mm / 1 deg -> IK -> 20 Hz joint targets.

For a plan of L target TCP poses (one per 0.1 s frame):

1. each target's position is clipped to the workspace box (ExecutorConfig.workspace_low/high);
2. the TCP path is interpolated linearly (positions) and along the geodesic (rotations), starting from the
   TCP's measured pose, frame by frame: frame l takes n_l = max(ticks per frame, ceil(Δp / 5 mm),
   ceil(Δθ / 1°)) controller ticks, so no tick moves the target more than 5 mm or 1° and a plan that stays
   within those limits keeps its 0.1 s timing (2 ticks per frame at 20 Hz); faster plans are slowed down;
3. every interpolated pose goes through the damped-least-squares IK (`pointworld.plan.ik`), each tick
   warm-started from the previous tick's solution (the first from the measured joints);
4. the joint targets are sent to the simulated servos at 20 Hz (one tick = 25 physics steps of 2 ms) with the
   frame's gripper openness command.

`interpolate_path` is shared with the oracle dynamics, so an oracle candidate and an executed plan drive the
simulated arm with identical joint targets.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

FRAME_DT = 0.1
"""Seconds per plan frame (the world model's step)."""


@dataclass(frozen=True)
class ExecutorConfig:
    """Settings of the execution path (A.9 values as defaults)."""

    max_translation: float = 0.005
    """Largest TCP target translation per controller tick (metres; A.9: 5 mm)."""
    max_rotation: float = math.radians(1.0)
    """Largest TCP target rotation per controller tick (radians; A.9: 1 degree)."""
    control_hz: int = 20
    """Controller rate (A.9: 20 Hz)."""
    workspace_low: tuple[float, float, float] = (-0.35, -0.40, 0.012)
    """Lower corner (metres, world) of the box TCP targets are clipped to (z keeps the fingertips off the table)."""
    workspace_high: tuple[float, float, float] = (0.35, 0.40, 0.55)
    """Upper corner (metres, world) of the clipping box."""
    ik_iterations: int = 8
    """DLS iterations per interpolated pose (warm-started, so a few suffice)."""

    def __post_init__(self) -> None:
        for name in ("max_translation", "max_rotation"):
            if not getattr(self, name) > 0:
                raise ValueError(f"executor.{name}: must be positive, got {getattr(self, name)}")
        if self.control_hz < 1 or round(FRAME_DT * self.control_hz) < 1:
            raise ValueError(f"executor.control_hz: need at least one tick per {FRAME_DT} s frame, got "
                             f"{self.control_hz}")
        if not np.all(np.asarray(self.workspace_low) < np.asarray(self.workspace_high)):
            raise ValueError(f"executor.workspace_low: must lie below workspace_high, got {self.workspace_low} "
                             f"and {self.workspace_high}")
        if self.ik_iterations < 1:
            raise ValueError(f"executor.ik_iterations: must be >= 1, got {self.ik_iterations}")

    @property
    def ticks_per_frame(self) -> int:
        return int(round(FRAME_DT * self.control_hz))


def clip_to_workspace(poses: np.ndarray, config: ExecutorConfig) -> np.ndarray:
    """(..., 4, 4) TCP poses with positions clipped into the workspace box (orientations unchanged)."""
    out = np.array(poses, dtype=np.float64, copy=True)
    out[..., :3, 3] = np.clip(out[..., :3, 3], config.workspace_low, config.workspace_high)
    return out


def interpolate_path(start: np.ndarray, targets: np.ndarray, config: ExecutorConfig) -> tuple[np.ndarray, np.ndarray]:
    """Interpolated tick poses from the pose `start` (4, 4) through the (already clipped) `targets` (L, 4, 4).

    Returns tick poses (S, 4, 4) (the pose each tick commands; the last tick of frame l reaches targets[l]) and
    frame_end (L,) int64, the index of each frame's last tick.
    """
    targets = np.asarray(targets, dtype=np.float64)
    prev = np.concatenate([np.asarray(start, dtype=np.float64)[None], targets[:-1]])  # (L, 4, 4) frame starts
    dp = targets[:, :3, 3] - prev[:, :3, 3]  # (L, 3)
    rel = Rotation.from_matrix(np.einsum("lji,ljk->lik", prev[:, :3, :3], targets[:, :3, :3])).as_rotvec()  # (L, 3)
    n = np.maximum.reduce([
        np.full(len(targets), config.ticks_per_frame),
        np.ceil(np.linalg.norm(dp, axis=-1) / config.max_translation - 1e-9).astype(np.int64),
        np.ceil(np.linalg.norm(rel, axis=-1) / config.max_rotation - 1e-9).astype(np.int64),
    ])  # (L,) ticks per frame
    ends = np.cumsum(n) - 1
    frame = np.repeat(np.arange(len(targets)), n)  # (S,) frame of each tick
    s = (np.arange(len(frame)) - (ends - n + 1)[frame] + 1) / n[frame]  # (S,) fraction of the frame's motion
    ticks = np.tile(np.eye(4), (len(frame), 1, 1))
    ticks[:, :3, 3] = prev[frame, :3, 3] + s[:, None] * dp[frame]
    ticks[:, :3, :3] = prev[frame, :3, :3] @ Rotation.from_rotvec(s[:, None] * rel[frame]).as_matrix()
    ticks[ends] = targets  # exact at the frame ends
    return ticks, ends.astype(np.int64)


def steps_per_tick(timestep: float, config: ExecutorConfig) -> int:
    """Physics steps per controller tick; the tick must be a whole number of steps."""
    steps = round(1.0 / (config.control_hz * timestep))
    if steps < 1 or abs(steps * timestep * config.control_hz - 1.0) > 1e-6:
        raise ValueError(f"executor.control_hz: a {config.control_hz} Hz tick is not a whole number of "
                         f"{timestep} s physics steps")
    return int(steps)


def joint_targets(env, tick_poses: np.ndarray, q_start: np.ndarray, config: ExecutorConfig):
    """IK of tick poses (..., S, 4, 4), warm-started tick by tick from q_start (..., 7): an IKResult (..., S)."""
    return env.ik.solve_path(tick_poses, q_start, config.ik_iterations)


def execute(env, poses: np.ndarray, openness: np.ndarray, config: ExecutorConfig | None = None) -> dict:
    """Drive `env` (an ArmEnv) along TCP targets `poses` (L, 4, 4) with gripper `openness` (L,).

    Returns a dict of numpy arrays: targets (L, 4, 4) the clipped targets; reached (L, 4, 4) the measured TCP
    pose at the end of each frame; position_error (L,) metres between them; ik_residual (L,) the largest IK
    residual (metres) over each frame's ticks; ticks (S, 4, 4) the interpolated tick poses; q_targets (S, 7);
    frame_end (L,) tick index of each frame's end.
    """
    config = config or ExecutorConfig()
    poses = np.asarray(poses, dtype=np.float64)
    openness = np.asarray(openness, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or not np.isfinite(poses).all():
        raise ValueError(f"poses: expected finite (L, 4, 4) TCP poses, got shape {poses.shape}")
    if openness.shape != (len(poses),) or not np.isfinite(openness).all():
        raise ValueError(f"openness: expected finite shape ({len(poses)},), got {openness.shape}")
    steps = steps_per_tick(env.model.opt.timestep, config)
    targets = clip_to_workspace(poses, config)
    ticks, frame_end = interpolate_path(env.tcp_pose(), targets, config)
    ik = joint_targets(env, ticks, env.arm_q(), config)
    frame_of_tick = np.searchsorted(frame_end, np.arange(len(ticks)))
    reached = np.empty_like(targets)
    for s in range(len(ticks)):
        env.set_targets(ik.q[s], float(np.clip(openness[frame_of_tick[s]], 0.0, 1.0)))
        env.step_tick(steps)
        if s in frame_end:
            reached[int(np.searchsorted(frame_end, s))] = env.tcp_pose()
    residual = np.maximum.reduceat(ik.residual, np.r_[0, frame_end[:-1] + 1])
    return dict(
        targets=targets,
        reached=reached,
        position_error=np.linalg.norm(reached[:, :3, 3] - targets[:, :3, 3], axis=-1),
        ik_residual=residual,
        ticks=ticks,
        q_targets=ik.q,
        frame_end=frame_end,
    )
