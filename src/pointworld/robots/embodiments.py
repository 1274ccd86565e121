"""Named robot embodiments: their MJCF model, qpos layout, FK, gripper surface points and robot flows.

Two embodiments, both with one Robotiq 2F-85 gripper (G = 1):

    "droid_panda_2f85"  the DROID robot: Franka Panda + 2F-85 at the flange, base at the world origin.
                        qpos (13,) = [joint1..joint7, finger_joint, left_inner_finger_joint,
                        left_inner_knuckle_joint, right_outer_knuckle_joint, right_inner_finger_joint,
                        right_inner_knuckle_joint]. Trajectories may also carry only the 7 arm joints;
                        the finger joints then come from the gripper openness.
    "free_2f85"         a free-floating 2F-85 for simulation and planning. qpos (13,) = [x, y, z, qw, qx, qy,
                        qz, <the same 6 finger joints>]; the pose is that of the root body
                        `robotiq_85_adapter_link` (mount frame, fingers along +z, grasp centre at +0.145 m).
                        Trajectories may also carry only the 7 pose values.

Robot points are sampled on the gripper links only (as the paper does), 500 by default
(PreprocessConfig.max_robot_points), from the visual meshes, with a fixed seed per embodiment.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import mujoco
import numpy as np
import torch

from pointworld.robots import assets
from pointworld.robots.flows import build_robot_flows
from pointworld.robots.gripper_table import finger_qpos
from pointworld.robots.kinematics import KinematicTree
from pointworld.robots.surface import SurfaceSample, sample_link_surfaces
from pointworld.types import RobotFlows, RobotTrajectory

DEFAULT_ROBOT_POINTS = 500
"""Gripper surface points per embodiment (PreprocessConfig.max_robot_points)."""
SURFACE_SEED = 0
"""Seed of the one-off surface sample, so every run sees the same robot points."""


@dataclass
class Embodiment:
    """A robot model. Build with get_embodiment(name).

    name: registry name; qpos_layout: human-readable qpos description; joint_names: MuJoCo joints in
    qpos order; base_dims: leading qpos entries that are not finger joints (7 arm joints or a 7-D pose);
    gripper_links: bodies whose surfaces give robot points (each belongs to gripper 0).
    """

    name: str
    qpos_layout: str
    joint_names: tuple[str, ...]
    base_dims: int
    gripper_links: tuple[str, ...]
    _spec_fn: object = field(repr=False, default=None)
    num_grippers: int = 1

    @cached_property
    def model(self) -> mujoco.MjModel:
        """The compiled MjModel of the robot alone (compiled once)."""
        return self._spec_fn().compile()

    def spec(self) -> mujoco.MjSpec:
        """A fresh MjSpec of the robot alone (for attaching into scenes)."""
        return self._spec_fn()

    @cached_property
    def tree(self) -> KinematicTree:
        return KinematicTree.from_model(self.model)

    @property
    def nq(self) -> int:
        return self.tree.nq

    def surface(self, num_points: int = DEFAULT_ROBOT_POINTS, seed: int = SURFACE_SEED) -> SurfaceSample:
        """Gripper surface points in link frames; deterministic per (num_points, seed), cached."""
        key = (int(num_points), int(seed))
        cache = self.__dict__.setdefault("_surface_cache", {})
        if key not in cache:
            cache[key] = sample_link_surfaces(self.model, self.gripper_links, num_points, np.random.default_rng(seed))
        return cache[key]

    def gripper_index(self, sample: SurfaceSample) -> np.ndarray:
        """(R,) int64 gripper of each surface point (all 0: one gripper)."""
        return np.zeros(sample.num_points, dtype=np.int64)

    # -- configurations -------------------------------------------------------------------------

    def full_qpos(self, qpos: np.ndarray, openness: np.ndarray) -> np.ndarray:
        """qpos (T, nq) as is, or (T, base_dims) completed with finger joints from openness (T, G)."""
        qpos = np.asarray(qpos, dtype=np.float64)
        if qpos.ndim != 2 or qpos.shape[1] not in (self.nq, self.base_dims):
            raise ValueError(
                f"qpos: {self.name} expects shape (T, {self.nq}) or (T, {self.base_dims}), got {qpos.shape}"
            )
        if qpos.shape[1] == self.nq:
            return qpos
        return self.qpos_from_pose_and_openness(qpos, np.asarray(openness)[:, 0])

    def qpos_from_pose_and_openness(self, pose: np.ndarray, openness: np.ndarray) -> np.ndarray:
        """pose (T, 7) (free_2f85: [x, y, z, qw, qx, qy, qz]; droid_panda_2f85: the 7 arm joints) and
        openness (T,) in [0, 1] -> qpos (T, 13) float64. Quaternions are normalised."""
        pose = np.asarray(pose, dtype=np.float64)
        openness = np.asarray(openness, dtype=np.float64)
        if pose.ndim != 2 or pose.shape[1] != self.base_dims:
            raise ValueError(f"pose: {self.name} expects shape (T, {self.base_dims}), got {pose.shape}")
        if openness.shape != (pose.shape[0],):
            raise ValueError(f"openness: expected shape ({pose.shape[0]},), got {openness.shape}")
        if not np.isfinite(pose).all():
            raise ValueError("pose: non-finite values")
        pose = pose.copy()
        if self.name == "free_2f85":
            norm = np.linalg.norm(pose[:, 3:7], axis=-1, keepdims=True)
            if (norm < 1e-9).any():
                raise ValueError("pose: zero quaternion")
            pose[:, 3:7] /= norm
        return np.concatenate([pose, finger_qpos(openness)], axis=-1)

    # -- kinematics and flows -------------------------------------------------------------------

    def link_poses(self, qpos: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        """qpos (..., nq) -> (..., nbody, 4, 4) world poses of every body (torch in -> torch out)."""
        if isinstance(qpos, torch.Tensor):
            return self.tree.forward(qpos)
        return self.tree.forward(torch.as_tensor(np.asarray(qpos, dtype=np.float64))).numpy()

    def robot_flows(self, traj: RobotTrajectory, num_points: int = DEFAULT_ROBOT_POINTS) -> RobotFlows:
        """Gripper surface points over the trajectory: positions/normals (T, R, 3), openness (T, 1)."""
        if traj.embodiment != self.name:
            raise ValueError(f"traj.embodiment: {traj.embodiment!r} given to embodiment {self.name!r}")
        if traj.gripper.shape[1] != self.num_grippers:
            raise ValueError(f"robot.gripper: {self.name} has {self.num_grippers} gripper(s), got {traj.gripper.shape}")
        qpos = self.full_qpos(traj.qpos, traj.gripper)
        sample = self.surface(num_points)
        poses = self.link_poses(qpos)
        return build_robot_flows(poses, sample, traj.gripper.astype(np.float32), self.gripper_index(sample))


_GRIPPER_QPOS = ", ".join(assets.GRIPPER_JOINTS)
_REGISTRY = {
    "droid_panda_2f85": dict(
        qpos_layout=f"[{', '.join(assets.PANDA_JOINTS)}, {_GRIPPER_QPOS}]",
        joint_names=assets.PANDA_JOINTS + assets.GRIPPER_JOINTS,
        base_dims=7,
        gripper_links=assets.GRIPPER_LINKS,
        _spec_fn=assets.panda_2f85_spec,
    ),
    "free_2f85": dict(
        qpos_layout=f"[x, y, z, qw, qx, qy, qz, {_GRIPPER_QPOS}]",
        joint_names=("gripper_free",) + assets.GRIPPER_JOINTS,
        base_dims=7,
        gripper_links=assets.GRIPPER_LINKS,
        _spec_fn=assets.free_2f85_spec,
    ),
}
EMBODIMENTS: tuple[str, ...] = tuple(_REGISTRY)
_INSTANCES: dict[str, Embodiment] = {}


def get_embodiment(name: str) -> Embodiment:
    """The named embodiment (one shared instance per name, so models and samples are built once)."""
    if name not in _REGISTRY:
        raise ValueError(f"embodiment: unknown name {name!r}; known: {list(EMBODIMENTS)}")
    if name not in _INSTANCES:
        _INSTANCES[name] = Embodiment(name=name, **_REGISTRY[name])
    return _INSTANCES[name]


def compute_robot_flows(traj: RobotTrajectory, num_points: int = DEFAULT_ROBOT_POINTS) -> RobotFlows:
    """Robot flows of a trajectory by its embodiment name (see get_embodiment)."""
    return get_embodiment(traj.embodiment).robot_flows(traj, num_points)
