"""Robot flows: link-fixed surface points carried through time by forward kinematics (+ their derivatives)."""

from __future__ import annotations

import numpy as np
import torch

from pointworld.robots.surface import SurfaceSample
from pointworld.types import RobotFlows, check_array

DEFAULT_DT = 0.1
"""Seconds between frames of a model window (10 steps of 0.1 s)."""


def _mid_point(x, dt: float):
    """Central difference over axis 0 with zeros at both ends (the robot is at rest at the window edges)."""
    out = x * 0  # zeros of the same type, dtype and device (numpy or torch)
    if x.shape[0] >= 3:
        out[1:-1] = (x[2:] - x[:-2]) / (2.0 * dt)
    return out


def finite_differences(positions, dt: float = DEFAULT_DT):
    """Velocity and acceleration of point trajectories by mid-point finite differences (Table 2 / A.7).

    positions: (T, R, 3) numpy array or torch tensor -> (vel, acc), each (T, R, 3) of the same type:
    vel[t] = (p[t+1] - p[t-1]) / (2 dt) for 0 < t < T-1 and vel[0] = vel[T-1] = 0;
    acc is the same rule applied to vel (so also zero at both ends).
    """
    if not dt > 0:
        raise ValueError(f"dt: must be positive, got {dt}")
    if not isinstance(positions, (np.ndarray, torch.Tensor)) or positions.ndim != 3 or positions.shape[-1] != 3:
        raise ValueError(f"positions: expected a (T, R, 3) array, got {getattr(positions, 'shape', type(positions))}")
    vel = _mid_point(positions, dt)
    return vel, _mid_point(vel, dt)


def transform_surface(link_poses: np.ndarray, sample: SurfaceSample) -> tuple[np.ndarray, np.ndarray]:
    """Carry link-frame surface points into the world.

    link_poses: (T, nbody, 4, 4) world poses of every body; sample: R points on those bodies
    -> positions (T, R, 3), unit normals (T, R, 3), both float64.
    """
    per_point = link_poses[:, sample.body]  # (T, R, 4, 4)
    rot, trans = per_point[..., :3, :3], per_point[..., :3, 3]
    positions = np.einsum("trij,rj->tri", rot, sample.points) + trans
    normals = np.einsum("trij,rj->tri", rot, sample.normals)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    return positions, normals


def build_robot_flows(
    link_poses: np.ndarray, sample: SurfaceSample, openness: np.ndarray, gripper_index: np.ndarray
) -> RobotFlows:
    """RobotFlows from FK link poses (T, nbody, 4, 4), a surface sample of R points, openness (T, G)
    in [0, 1] and gripper_index (R,) int64 in [0, G)."""
    check_array("link_poses", link_poses, (None, None, 4, 4))
    check_array("openness", openness, (link_poses.shape[0], None))
    positions, normals = transform_surface(link_poses, sample)
    return RobotFlows(
        positions=positions.astype(np.float32),
        normals=normals.astype(np.float32),
        gripper_openness=np.clip(openness, 0.0, 1.0).astype(np.float32),
        gripper_index=np.asarray(gripper_index, dtype=np.int64),
    )
