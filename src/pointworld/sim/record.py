"""Simulating a scripted plan and recording what ground-truth flows and the clip filter need.

Timeline: the gripper is placed at the plan's first waypoint, the scene settles, the pre-roll (negative
plan times) runs unrecorded, then T = 11 frames are recorded 0.1 s apart. At every physics step of
the clip the contacts of the gripper are checked (palm vs finger links); at every frame the body poses,
flex vertices, gripper state and each camera's depth are stored; RGB and segmentation are rendered at
frame 0 only.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import mujoco
import numpy as np

from pointworld.sim import gripper as G
from pointworld.sim.cameras import RenderedView, SceneRenderer, camera_extrinsics, camera_intrinsics
from pointworld.sim.scene import IMAGE_HEIGHT, IMAGE_WIDTH, SimScene
from pointworld.sim.scripts import Plan
from pointworld.types import CameraIntrinsics

NUM_FRAMES = 11
FRAME_DT = 0.1
SETTLE_TIME = 0.3
"""Seconds the scene settles (objects come to rest, cloth drapes) before the pre-roll starts."""
_FAILURE_WARNINGS = (
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADQACC,
    mujoco.mjtWarning.mjWARN_CONTACTFULL,
    mujoco.mjtWarning.mjWARN_CNSTRFULL,
)


def simulator_failed(d: mujoco.MjData) -> bool:
    """Whether MuJoCo hit a failure it papers over: a NaN/huge position, velocity or acceleration (it then
    silently resets the whole simulation to the model's initial state, a scene teleport that no finite or
    speed check is sure to notice) or a full contact/constraint arena (contacts dropped)."""
    return any(d.warning[w].number > 0 for w in _FAILURE_WARNINGS)


@dataclass
class Recording:
    """Recorded states of a clip. T frames, nbody bodies, V flex vertices, V_c cameras.

    body_pos (T, nbody, 3) / body_mat (T, nbody, 3, 3) world poses of every body; flex_vert (T, V, 3);
    gripper_qpos (T, 13) free_2f85 layout; views: frame-0 RenderedView per camera; depths: (T, H, W)
    float32 per camera; intrinsics / extrinsics (4, 4) per camera; palm_contact / finger_contact: any
    gripper contact with the scene during the clip; max_penetration (m); unstable: `simulator_failed`;
    timings: seconds spent in 'physics' and 'rendering'.
    """

    body_pos: np.ndarray
    body_mat: np.ndarray
    flex_vert: np.ndarray
    gripper_qpos: np.ndarray
    views: list[RenderedView]
    depths: list[np.ndarray]
    intrinsics: list[CameraIntrinsics]
    extrinsics: list[np.ndarray]
    palm_contact: bool
    finger_contact: bool
    max_penetration: float
    unstable: bool
    timings: dict = field(default_factory=dict)


class _ContactMonitor:
    """Accumulates, over physics steps, whether palm or finger links touched anything outside the gripper."""

    def __init__(self, scene: SimScene):
        m = scene.model
        self.model = m
        is_gripper = np.zeros(m.nbody, dtype=bool)
        is_gripper[scene.gripper_bodies] = True
        # per geom, with one more entry (False) that a flex side's geom index -1 picks: one lookup per step
        self.geom_is_gripper = np.append(is_gripper[m.geom_bodyid], False)
        self.is_palm = np.zeros(m.nbody, dtype=bool)
        self.is_palm[scene.palm_bodies] = True
        self.palm = False
        self.finger = False
        self.max_penetration = 0.0
        self._force = np.zeros(6)

    def update(self, d: mujoco.MjData) -> None:
        n = d.ncon
        if n == 0:
            return
        con = d.contact
        self.max_penetration = max(self.max_penetration, float(-con.dist[:n].min()))
        geom = con.geom[:n]  # (n, 2); -1 where the side is a flex
        grip = self.geom_is_gripper[geom]  # (n, 2); a flex side is never the gripper
        mixed = np.flatnonzero(grip[:, 0] != grip[:, 1])
        for i in mixed:
            mujoco.mj_contactForce(self.model, d, int(i), self._force)
            if abs(self._force[0]) <= 1e-6:
                continue  # within the margin but not pushing: no impulse
            b = self.model.geom_bodyid[geom[i, 0] if grip[i, 0] else geom[i, 1]]
            if self.is_palm[b]:
                self.palm = True
            else:
                self.finger = True


def _step_to(scene: SimScene, plan: Plan, t_from: float, t_to: float, monitor: _ContactMonitor | None) -> None:
    m, d = scene.model, scene.data
    dt = m.opt.timestep
    n = int(round((t_to - t_from) / dt))
    for k in range(n):
        tcp, quat, openness = plan.at(t_from + (k + 1) * dt)
        G.command_gripper(scene, tcp, quat, openness)
        mujoco.mj_step(m, d)
        if monitor is not None:
            monitor.update(d)


def simulate(scene: SimScene, plan: Plan, renderer: SceneRenderer) -> Recording:
    """Run settle + pre-roll + the recorded clip; returns the Recording."""
    m, d = scene.model, scene.data
    t_phys = t_rend = 0.0
    tic = time.perf_counter()
    w0 = plan.waypoints[0]
    G.place_gripper(scene, w0.tcp, w0.quat, w0.openness)
    t_start = plan.start_time
    hold = Plan(plan.behaviour, [w0])
    _step_to(scene, hold, 0.0, SETTLE_TIME, None)
    _step_to(scene, plan, t_start, 0.0, None)
    t_phys += time.perf_counter() - tic
    monitor = _ContactMonitor(scene)
    cams = scene.cameras
    intr = [camera_intrinsics(m, c, IMAGE_WIDTH, IMAGE_HEIGHT) for c in cams]
    extr = [camera_extrinsics(d, c) for c in cams]
    body_pos, body_mat, flex, qpos = [], [], [], []
    depths: list[list[np.ndarray]] = [[] for _ in cams]
    views: list[RenderedView] = []
    for f in range(NUM_FRAMES):
        if f > 0:
            tic = time.perf_counter()
            _step_to(scene, plan, (f - 1) * FRAME_DT, f * FRAME_DT, monitor)
            t_phys += time.perf_counter() - tic
        # mj_step leaves poses computed from the previous step's qpos: refresh them so body poses, flex
        # vertices, the rendered images and the recorded qpos all describe the same instant.
        mujoco.mj_fwdPosition(m, d)
        body_pos.append(d.xpos.copy())
        body_mat.append(d.xmat.reshape(-1, 3, 3).copy())
        flex.append(d.flexvert_xpos.copy())
        qpos.append(G.gripper_qpos(scene))
        tic = time.perf_counter()
        for i, c in enumerate(cams):
            if f == 0:
                views.append(renderer.view(d, c))
                depths[i].append(views[-1].depth)
            else:
                depths[i].append(renderer.depth(d, c))
        t_rend += time.perf_counter() - tic
    unstable = simulator_failed(d)
    return Recording(
        np.stack(body_pos), np.stack(body_mat), np.stack(flex).reshape(NUM_FRAMES, -1, 3), np.stack(qpos), views,
        [np.stack(x) for x in depths], intr, extr, monitor.palm, monitor.finger, monitor.max_penetration,
        bool(unstable), dict(physics=t_phys, rendering=t_rend),
    )
