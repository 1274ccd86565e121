"""ArmEnv: a MuJoCo task scene (table + the objects of a task family) with a Franka Panda + Robotiq 2F-85.

The arm is `pointworld.robots.assets.panda_2f85_spec()` attached by `pointworld.sim.arm.add_panda` (joint
position servos; the simulated controller takes new joint targets at CONTROL_HZ = 20 Hz). Scene points come
from the same three randomised RGB-D cameras and back-projection as the training clips (`pointworld.sim`),
with every robot pixel (arm and gripper) removed, the workspace box of the training scenes applied, and one
point kept per VOXEL_SIZE voxel. Each captured point is also factorised onto what it shows (a body frame or
a flex triangle, as `pointworld.sim.flows` does for ground-truth flows), so `point_positions` can say where
the same material points are in any later state: that is what the oracle dynamics and the success judges use.

Poses are T_world_tcp (4, 4): the grasp centre with the 2F-85 root's orientation (+z along the fingers,
closing along y). Openness is 1 = fully open, 0 = closed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from pointworld.geometry.cameras import unproject_depth
from pointworld.geometry.voxel import voxel_sample_indices
from pointworld.robots import assets
from pointworld.sim.arm import ArmIndex, arm_index
from pointworld.sim.cameras import SceneRenderer, camera_extrinsics, camera_intrinsics
from pointworld.sim.flows import (
    OBJ_FLEX,
    OBJ_GEOM,
    PointAssignment,
    assign_points,
    depth_image_normals,
    rebuild_trajectories,
)
from pointworld.sim.gripper import openness_to_ctrl
from pointworld.sim.objects import ObjectInfo
from pointworld.sim.scene import IMAGE_HEIGHT, IMAGE_WIDTH, WORKSPACE_HIGH, WORKSPACE_LOW
from pointworld.types import RGBDView, SceneState

CONTROL_HZ = 20
"""Rate (Hz) at which the simulated controller receives joint targets (A.9)."""
VOXEL_SIZE = 0.01
"""Captured scene points are thinned to one per voxel of this size (metres)."""
PIXEL_STRIDE = 2
"""Every n-th pixel row and column is back-projected (before voxel thinning)."""
STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION
"""What save_state/restore_state keep: the full integration state (qpos, qvel, act, ctrl, mocap, eq_active...)."""
BACKGROUND = "background"
"""object_names[0]: the table and static scenery (cabinet shells, the robot's pedestal)."""


@dataclass
class Capture:
    """What one capture() saw: the scene cloud's attachments and the calibrated views it came from."""

    points: np.ndarray
    """(N, 3) float64 world positions at capture time."""
    assignment: PointAssignment
    """Factorisation of each point onto a body frame or a flex triangle."""
    object_ids: np.ndarray
    """(N,) int64 index into ArmEnv.object_names."""
    views: list[RGBDView] = field(default_factory=list)


class ArmEnv:
    """A compiled task scene with the Panda + 2F-85 (build with pointworld.plan.families.make_env).

    model/data: MuJoCo; objects: the task's movable things; cameras: camera names; family: the task family;
    facts: family-specific facts (JSON-serialisable) the judges and default tasks use.
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, objects: list[ObjectInfo], cameras: list[str],
                 family: str = "", facts: dict | None = None):
        self.model = model
        self.data = data
        self.objects = objects
        self.cameras = list(cameras)
        self.family = family
        self.facts = dict(facts or {})
        self.arm: ArmIndex = arm_index(model)
        self.steps_per_tick = int(round(1.0 / (CONTROL_HZ * model.opt.timestep)))
        self._renderer: SceneRenderer | None = None
        self.last_capture: Capture | None = None
        # Set by families.make_env: the start state's capture (scene, object ids) and Capture, and the task JSON.
        self.start_scene: tuple[SceneState, np.ndarray] | None = None
        self.start_capture: Capture | None = None
        self.task_dict: dict | None = None
        self._names = [BACKGROUND] + [o.name for o in objects]
        self._body_object = self._body_object_table()
        self._flex_object = np.zeros(model.nflex, dtype=np.int64)
        for i, o in enumerate(objects, start=1):
            fid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_FLEX, o.name)
            if fid >= 0:
                self._flex_object[fid] = i
        from pointworld.plan.ik import PandaIK  # sibling; imported here so env.py has no import cycle

        self.ik = PandaIK(self.arm.base_pose)

    # -- bookkeeping ----------------------------------------------------------------------------

    @property
    def object_names(self) -> list[str]:
        """Names of the ids capture() returns: 0 = background, then the objects in order."""
        return list(self._names)

    def _body_object_table(self) -> np.ndarray:
        """(nbody,) object id of every body: a body belongs to the object named like it or like an ancestor."""
        m = self.model
        table = np.zeros(m.nbody, dtype=np.int64)
        by_name = {o.name: i for i, o in enumerate(self.objects, start=1)}
        for b in range(1, m.nbody):
            walk = b
            while walk > 0:
                name = m.body(walk).name
                if name in by_name:
                    table[b] = by_name[name]
                    break
                walk = int(m.body_parentid[walk])
        return table

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def renderer(self) -> SceneRenderer:
        if self._renderer is None:
            try:
                self._renderer = SceneRenderer(self.model, IMAGE_WIDTH, IMAGE_HEIGHT)
            except mujoco.FatalError as e:
                raise RuntimeError(
                    "capture: no OpenGL context for offscreen rendering; set MUJOCO_GL=egl (or osmesa) in the "
                    "environment before mujoco is first imported (the pointworld CLI does)"
                ) from e
        return self._renderer

    # -- robot state ----------------------------------------------------------------------------

    def arm_q(self) -> np.ndarray:
        """(7,) current arm joint angles."""
        return self.data.qpos[self.arm.arm_qpos].copy()

    def tcp_pose(self) -> np.ndarray:
        """(4, 4) float64 current world pose of the TCP (from the simulated 2F-85 root body)."""
        mujoco.mj_kinematics(self.model, self.data)
        return tcp_from_root(self.data.xpos[self.arm.root_body], self.data.xmat[self.arm.root_body].reshape(3, 3))

    def openness(self) -> float:
        """Current openness in [0, 1] from finger_joint (0 rad = open)."""
        q = float(self.data.qpos[self.arm.finger_qpos[0]])
        return float(np.clip(1.0 - q / assets.FINGER_CLOSED, 0.0, 1.0))

    def set_targets(self, q: np.ndarray, openness: float) -> None:
        """Joint targets (7,) for the arm servos and an openness command for the finger servo."""
        self.data.ctrl[self.arm.arm_act] = q
        self.data.ctrl[self.arm.finger_act] = openness_to_ctrl(openness)

    def set_configuration(self, q: np.ndarray, openness: float) -> None:
        """Teleport the arm to joints q (7,) at rest, fingers at `openness`, servos holding there."""
        from pointworld.robots.gripper_table import finger_qpos

        d = self.data
        d.qpos[self.arm.arm_qpos] = q
        d.qpos[self.arm.finger_qpos] = finger_qpos(np.array([openness]))[0]
        d.qvel[self.arm.arm_dof] = 0.0
        self.set_targets(q, openness)
        mujoco.mj_forward(self.model, d)

    def step_tick(self, steps: int | None = None) -> None:
        """Advance one controller tick (1 / CONTROL_HZ seconds, or `steps` physics steps) with the current targets."""
        for _ in range(self.steps_per_tick if steps is None else steps):
            mujoco.mj_step(self.model, self.data)

    def settle(self, seconds: float) -> None:
        """Simulate with the current targets held (objects come to rest, grasps close)."""
        for _ in range(int(round(seconds * CONTROL_HZ))):
            self.step_tick()

    def execute(self, poses: np.ndarray, openness: np.ndarray, config=None) -> dict:
        """Execute TCP targets (L, 4, 4) with openness (L,) through the A.9 path (pointworld.plan.executor)."""
        from pointworld.plan.executor import execute

        return execute(self, poses, openness, config)

    def ik_residual(self, poses: np.ndarray) -> np.ndarray:
        """IK reachability residual (metres) of K candidate TCP paths (K, L+1, 4, 4) from the current joints:
        frames 1..L are clipped to the executor's workspace and solved warm-started along each path; (K,) the
        largest residual per path (0 = all reachable). This is the planner's `reachability` callable."""
        from pointworld.plan.executor import ExecutorConfig, clip_to_workspace

        poses = np.asarray(poses, dtype=np.float64)
        if poses.ndim != 4 or poses.shape[1] < 2 or poses.shape[2:] != (4, 4):
            raise ValueError(f"poses: expected (K, L+1, 4, 4) TCP paths, got shape {poses.shape}")
        return self.ik.residual(clip_to_workspace(poses[:, 1:], ExecutorConfig()), self.arm_q())

    # -- state ----------------------------------------------------------------------------------

    def save_state(self) -> np.ndarray:
        """The full integration state (STATE_SPEC) plus the solver warm start, as one float64 vector."""
        size = mujoco.mj_stateSize(self.model, STATE_SPEC)
        state = np.empty(size)
        mujoco.mj_getState(self.model, self.data, state, STATE_SPEC)
        return np.concatenate([state, self.data.qacc_warmstart])

    def restore_state(self, state: np.ndarray) -> None:
        """Restore a save_state() vector (the next step is bit-identical to the one after the save)."""
        size = mujoco.mj_stateSize(self.model, STATE_SPEC)
        state = np.asarray(state, dtype=np.float64)
        if state.shape != (size + self.model.nv,):
            raise ValueError(f"state: expected a save_state() vector of length {size + self.model.nv}, "
                             f"got shape {state.shape}")
        mujoco.mj_setState(self.model, self.data, state[:size], STATE_SPEC)
        self.data.qacc_warmstart[:] = state[size:]
        mujoco.mj_forward(self.model, self.data)

    # -- perception -----------------------------------------------------------------------------

    def capture(self) -> tuple[SceneState, np.ndarray]:
        """Scene points seen by the cameras now, robot pixels excluded: (SceneState in world coordinates,
        (N,) int64 object id per point, see object_names). Also kept as `last_capture` (with the views)."""
        m, d = self.model, self.data
        mujoco.mj_forward(m, d)
        render = self.renderer()
        is_robot = np.zeros(m.nbody, dtype=bool)
        is_robot[self.arm.robot_bodies] = True
        is_robot &= self._body_object == 0  # a held tool is part of the scene, not of the robot
        pts, cols, nrms, types, ids, views = [], [], [], [], [], []
        for cam in self.cameras:
            view = render.view(d, cam)
            K = camera_intrinsics(m, cam, IMAGE_WIDTH, IMAGE_HEIGHT)
            T_wc = camera_extrinsics(d, cam)
            P = unproject_depth(view.depth, K, T_wc)  # (H, W, 3)
            geom = (view.obj_type == OBJ_GEOM) & (view.obj_id >= 0)
            flex = (view.obj_type == OBJ_FLEX) & (view.obj_id >= 0)
            key = np.full(view.depth.shape, -1, dtype=np.int64)  # body id, or nbody + flex id
            key[geom] = m.geom_bodyid[view.obj_id[geom]]
            key[flex] = m.nbody + view.obj_id[flex]
            robot = geom & is_robot[np.where(geom, key, 0)]
            valid = (view.depth > 0) & (geom | flex)
            normals = depth_image_normals(P, valid, key, T_wc[:3, 3])
            inside = np.all((P >= WORKSPACE_LOW) & (P <= WORKSPACE_HIGH), axis=-1)
            keep = valid & inside & ~robot
            grid = np.zeros_like(keep)
            grid[::PIXEL_STRIDE, ::PIXEL_STRIDE] = True
            rows, cols_ = np.nonzero(keep & grid)
            pts.append(P[rows, cols_])
            cols.append(view.rgb[rows, cols_])
            nrms.append(normals[rows, cols_])
            types.append(view.obj_type[rows, cols_])
            ids.append(view.obj_id[rows, cols_])
            views.append(RGBDView(cam, view.rgb, view.depth, K, T_wc, segmentation=key.astype(np.int32)))
        points = np.concatenate(pts)
        if len(points) == 0:
            raise ValueError("capture: the cameras see no scene points in the workspace")
        # Shifted by half a voxel so the table top (z = 0, rendered at ±1e-8) sits inside one voxel layer.
        keep = voxel_sample_indices(points + 0.5 * VOXEL_SIZE, VOXEL_SIZE)
        points = points[keep]
        obj_type, obj_id = np.concatenate(types)[keep], np.concatenate(ids)[keep]
        assignment = assign_points(points, obj_type, obj_id, m, d.xpos, d.xmat.reshape(-1, 3, 3),
                                   d.flexvert_xpos.reshape(-1, 3))
        object_ids = np.zeros(len(points), dtype=np.int64)
        is_geom = obj_type == OBJ_GEOM
        object_ids[is_geom] = self._body_object[m.geom_bodyid[obj_id[is_geom]]]
        object_ids[~is_geom] = self._flex_object[obj_id[~is_geom]]
        self.last_capture = Capture(points.astype(np.float64), assignment, object_ids, views)
        scene = SceneState(
            points=points.astype(np.float32),
            colors=(np.concatenate(cols)[keep] / 255.0).astype(np.float32),
            normals=np.concatenate(nrms)[keep].astype(np.float32),
            depth_valid=np.ones(len(points), dtype=bool),
            source_points=points.astype(np.float32),
        )
        return scene, object_ids

    def attachments_for(self, points: np.ndarray, tol: float = 1e-4) -> PointAssignment:
        """The factorisation of captured points (N, 3) (any subset of the last capture, in any order).

        Each point is matched to the nearest point of `last_capture`, either where it was captured or where the
        captured material point is now (so a scene tracked after execution still matches); a point farther
        than `tol` (metres) from both is not a captured point, and raises ValueError."""
        cap = self.last_capture
        if cap is None:
            raise ValueError("points: capture() has not run, so there are no captured points to attach")
        from scipy.spatial import cKDTree

        points = np.asarray(points, dtype=np.float64)
        dist, idx = cKDTree(cap.points).query(points)
        if (dist > tol).any():
            # Tracked points (moved since the capture): match against the captured points' current positions.
            d2, i2 = cKDTree(self.point_positions(cap.assignment)).query(points)
            better = d2 < dist
            dist, idx = np.where(better, d2, dist), np.where(better, i2, idx)
        if (dist > tol).any():
            raise ValueError(f"points: {int((dist > tol).sum())} points are not from the last capture "
                             f"(nearest captured point up to {dist.max():.4f} m away)")
        a = cap.assignment
        return PointAssignment(a.body[idx], a.local[idx], a.flex_verts[idx], a.flex_weights[idx], a.flex_offset[idx])

    def point_positions(self, assignment: PointAssignment) -> np.ndarray:
        """(N, 3) float64 world positions now of factorised points."""
        m, d = self.model, self.data
        mujoco.mj_kinematics(m, d)
        mujoco.mj_flex(m, d)
        return rebuild_trajectories(assignment, d.xpos[None], d.xmat.reshape(1, -1, 3, 3),
                                    d.flexvert_xpos.reshape(1, -1, 3))[0]

    def render_rgb(self, camera: str | None = None) -> np.ndarray:
        """(H, W, 3) uint8 RGB of a camera (default: the first) in the current state."""
        mujoco.mj_forward(self.model, self.data)
        return self.renderer().rgb(self.data, camera or self.cameras[0])

    def joint_value(self, joint: str) -> float:
        """qpos of a one-dof joint (slide or hinge) by name."""
        jid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, joint)
        if jid < 0:
            raise ValueError(f"joint: no joint named {joint!r} in the {self.family or 'task'} scene")
        return float(self.data.qpos[self.model.jnt_qposadr[jid]])


def tcp_from_root(pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """(4, 4) TCP pose of a 2F-85 root body at `pos` (3,) with rotation `rot` (3, 3)."""
    T = np.eye(4)
    T[:3, :3] = rot
    T[:3, 3] = pos + assets.GRIPPER_TCP_OFFSET * rot[:, 2]
    return T
