"""Oracle dynamics: the true point motion of each candidate, simulated from a copy of the env's MuJoCo state.

This is the upper bound that tests planner, costs and executor independently of the world model. Each
candidate drives the simulated ARM exactly as the executor would (`pointworld.plan.executor`: workspace clip,
interpolation in <= 5 mm / 1 deg ticks from the measured TCP pose, warm-started IK per tick, 20 Hz joint
targets), not a floating gripper: the oracle's outcome of the plan that is then executed is what execution
produces, to numerical precision. The IK of all K candidates runs batched; the physics runs through
`mujoco.rollout` (C threads, no Python per step) in chunks of candidates, from the env's full physics state
and solver warm start.

Timing: frame l of candidate k is read at the end of its last controller tick. A candidate that moves more
than 5 mm or 1 deg per tick is slowed down by the executor, and the oracle reports the scene where that
slowed execution has got to when the frame's target is reached (the same as the executed outcome).

Points: the scene points passed in must be captured points of the env (`ArmEnv.capture`, any subset):
each follows the body or flex triangle it was factorised onto (`pointworld.sim.flows`).
"""

from __future__ import annotations

import mujoco
import mujoco.rollout
import numpy as np

from pointworld.plan.candidates import Candidates
from pointworld.plan.executor import ExecutorConfig, clip_to_workspace, interpolate_path, steps_per_tick
from pointworld.robots.assets import FINGER_CLOSED
from pointworld.sim.flows import PointAssignment, rebuild_trajectories
from pointworld.types import SceneState

_FULL = mujoco.mjtState.mjSTATE_FULLPHYSICS


class OracleDynamics:
    """Dynamics(scene, candidates) -> (K, L, N, 3) true positions of the scene's points at frames 1..L.

    env: the ArmEnv whose current state is the planning state (left unchanged); config: the execution
    settings the candidates are driven with (the executor's); chunk: candidates per rollout call (bounds the
    memory of the recorded states); threads: MuJoCo rollout threads.
    """

    def __init__(self, env, config: ExecutorConfig | None = None, chunk: int = 16, threads: int = 1):
        if chunk < 1 or threads < 1:
            raise ValueError(f"chunk/threads: must be >= 1, got {chunk}, {threads}")
        self.env = env
        self.config = config or ExecutorConfig()
        self.chunk = int(chunk)
        self._datas = [mujoco.MjData(env.model) for _ in range(int(threads))]
        self.calls = 0
        self.candidates_simulated = 0

    def controls(self, candidates: Candidates) -> tuple[np.ndarray, np.ndarray]:
        """The executor's control sequence of every candidate: ctrl (K, S_max * steps, nu) and, per frame, the
        index of the physics step that ends it, (K, L) int64. Candidates shorter than S_max ticks hold their
        last targets."""
        env, cfg = self.env, self.config
        steps = steps_per_tick(env.model.opt.timestep, cfg)
        start = env.tcp_pose()
        targets = clip_to_workspace(candidates.poses[:, 1:], cfg)  # (K, L, 4, 4)
        paths = [interpolate_path(start, targets[k], cfg) for k in range(len(targets))]
        s_max = max(len(p[0]) for p in paths)
        ticks = np.empty((len(paths), s_max, 4, 4))
        opn = np.empty((len(paths), s_max))
        frame_end = np.empty((len(paths), targets.shape[1]), dtype=np.int64)
        for k, (t, ends) in enumerate(paths):
            ticks[k, : len(t)], ticks[k, len(t):] = t, t[-1]
            frame_of_tick = np.minimum(np.searchsorted(ends, np.arange(s_max)), len(ends) - 1)
            opn[k] = np.clip(candidates.openness[k, 1:][frame_of_tick], 0.0, 1.0)
            frame_end[k] = ends
        q = env.ik.solve_path(ticks, env.arm_q(), cfg.ik_iterations).q  # (K, S_max, 7)
        ctrl = np.repeat(np.broadcast_to(env.data.ctrl, (len(paths), s_max, env.model.nu)).copy(), steps, axis=1)
        ctrl[:, :, env.arm.arm_act] = np.repeat(q, steps, axis=1)
        finger = FINGER_CLOSED * (1.0 - opn)  # as sim.gripper.openness_to_ctrl, vectorised
        ctrl[:, :, env.arm.finger_act] = np.repeat(finger, steps, axis=1)
        return ctrl, (frame_end + 1) * steps - 1

    def __call__(self, scene: SceneState, candidates: Candidates) -> np.ndarray:
        env = self.env
        m, d = env.model, env.data
        assignment = env.attachments_for(scene.source_points if scene.source_points is not None else scene.points)
        # Points on bodies welded to the world (table, cabinet shells) never move: rebuild only the others.
        moving = assignment.is_flex | (m.body_weldid[np.maximum(assignment.body, 0)] != 0)
        sub = _subset(assignment, moving)
        still = env.point_positions(_subset(assignment, ~moving)).astype(np.float32)
        ctrl, frame_step = self.controls(candidates)
        state0 = np.empty(mujoco.mj_stateSize(m, _FULL))
        mujoco.mj_getState(m, d, state0, _FULL)
        warm = d.qacc_warmstart.copy()
        K, L = frame_step.shape
        out = np.empty((K, L, scene.num_points, 3), dtype=np.float32)
        out[:, :, ~moving] = still
        scratch = mujoco.MjData(m)
        for s in range(0, K, self.chunk):
            c = ctrl[s : s + self.chunk]
            states, _ = mujoco.rollout.rollout(m, self._datas, state0[None], c, initial_warmstart=warm[None])
            for k in range(len(c)):
                pos, mat, flex = [], [], []
                for step in frame_step[s + k]:
                    mujoco.mj_setState(m, scratch, states[k, step], _FULL)
                    mujoco.mj_kinematics(m, scratch)
                    mujoco.mj_flex(m, scratch)
                    pos.append(scratch.xpos.copy())
                    mat.append(scratch.xmat.reshape(-1, 3, 3).copy())
                    flex.append(scratch.flexvert_xpos.reshape(-1, 3).copy())
                out[s + k][:, moving] = rebuild_trajectories(sub, np.stack(pos), np.stack(mat), np.stack(flex))
        self.calls += 1
        self.candidates_simulated += K
        return out


def _subset(a: PointAssignment, keep: np.ndarray) -> PointAssignment:
    return PointAssignment(a.body[keep], a.local[keep], a.flex_verts[keep], a.flex_weights[keep], a.flex_offset[keep])
