"""Robot flows: link-fixed surface points carried through time by forward kinematics.

Their velocity and acceleration (`finite_differences`, re-exported from pointworld.geometry.differences)
are mid-point finite differences with zeros at the window ends.
"""

from __future__ import annotations

import numpy as np

from pointworld.geometry.differences import DEFAULT_DT, finite_differences
from pointworld.robots.surface import SurfaceSample
from pointworld.types import RobotFlows, check_array

__all__ = ["DEFAULT_DT", "build_robot_flows", "finite_differences", "transform_surface"]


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
