"""Driving and reading the free-floating 2F-85 of a SimScene.

Scripts speak in terms of the grasp centre (TCP, between the fingertips, GRIPPER_TCP_OFFSET along the
root body's +z), an orientation (wxyz quaternion of the root body) and an openness in [0, 1]. The
fingers point along the root's +z and close along its y axis. A "top-down" pose with yaw points straight
down, with the closing axis (sin yaw, -cos yaw, 0).
"""

from __future__ import annotations

import mujoco
import numpy as np

from pointworld.geometry.se3 import matrix_to_quat, quat_multiply, quat_z_axis
from pointworld.robots import assets
from pointworld.sim.objects import yaw_quat
from pointworld.sim.scene import SimScene

_DOWN = np.array([0.0, 1.0, 0.0, 0.0])  # wxyz: 180 degrees about x, so the root's +z points down


def top_down_quat(yaw: float) -> np.ndarray:
    """(4,) wxyz root orientation pointing the fingers down, rotated by `yaw` about world z."""
    return quat_multiply(np.array(yaw_quat(yaw)), _DOWN)


def quat_from_axes(pointing: np.ndarray, closing: np.ndarray) -> np.ndarray:
    """(4,) wxyz root orientation whose +z (towards the fingers) is `pointing` and whose y axis (the
    fingers' closing axis) is `closing` made orthogonal to it."""
    z = np.asarray(pointing, dtype=float)
    z = z / np.linalg.norm(z)
    y = np.asarray(closing, dtype=float)
    y = y - np.dot(y, z) * z
    y /= np.linalg.norm(y)
    R = np.stack([np.cross(y, z), y, z], axis=1)  # columns: root x, y, z in the world
    return matrix_to_quat(R)


def yaw_for_closing_axis(direction: np.ndarray) -> float:
    """A yaw whose closing axis is parallel to the horizontal `direction`."""
    return float(np.arctan2(direction[0], -direction[1]))


def root_from_tcp(tcp: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """Root body position for a grasp-centre position `tcp` (3,) and orientation `quat` (wxyz)."""
    return np.asarray(tcp, dtype=float) - assets.GRIPPER_TCP_OFFSET * quat_z_axis(quat)


def openness_to_ctrl(openness: float) -> float:
    return assets.FINGER_CLOSED * (1.0 - min(max(float(openness), 0.0), 1.0))  # scalar maths: every physics step


def place_gripper(scene: SimScene, tcp: np.ndarray, quat: np.ndarray, openness: float) -> None:
    """Teleport the gripper (free joint, fingers and mocap target) to a pose (quat wxyz), at rest."""
    m, d = scene.model, scene.data
    root = root_from_tcp(tcp, quat)
    adr = scene.gripper_qpos_adr
    d.qpos[adr[:3]] = root
    d.qpos[adr[3:7]] = quat
    d.qpos[adr[7]] = openness_to_ctrl(openness)
    d.qvel[:] = np.where(_gripper_dof_mask(m, scene), 0.0, d.qvel)
    command_gripper(scene, tcp, quat, openness)
    mujoco.mj_forward(m, d)


def _gripper_dof_mask(m: mujoco.MjModel, scene: SimScene) -> np.ndarray:
    mask = np.zeros(m.nv, dtype=bool)
    bodies = set(scene.gripper_bodies.tolist())
    for j in range(m.njnt):
        if int(m.jnt_bodyid[j]) in bodies:
            start = int(m.jnt_dofadr[j])
            n = 6 if m.jnt_type[j] == int(mujoco.mjtJoint.mjJNT_FREE) else 1
            mask[start:start + n] = True
    return mask


def command_gripper(scene: SimScene, tcp: np.ndarray, quat: np.ndarray, openness: float) -> None:
    """Set the pose target (mocap, grasp centre `tcp` and orientation `quat` wxyz) and the finger servo."""
    scene.data.mocap_pos[scene.mocap] = root_from_tcp(tcp, quat)
    scene.data.mocap_quat[scene.mocap] = quat
    scene.data.ctrl[scene.actuator] = openness_to_ctrl(openness)


def gripper_qpos(scene: SimScene) -> np.ndarray:
    """(13,) float64 simulated state in the free_2f85 layout: root pose [x,y,z,qw,qx,qy,qz] + 6 finger joints."""
    return scene.data.qpos[scene.gripper_qpos_adr].copy()


def gripper_openness(qpos: np.ndarray) -> np.ndarray:
    """(..., 13) free_2f85 qpos -> (..., 1) openness in [0, 1] from finger_joint (0 rad = open)."""
    return np.clip(1.0 - qpos[..., 7:8] / assets.FINGER_CLOSED, 0.0, 1.0)
