"""Robot pixel masks by ray casting (no GL needed): which pixels of a camera see the robot.

One ray per pixel centre is cast with `mujoco.mj_multiRay` into the embodiment's model alone (visual
geoms, group 1) posed at the given qpos. A pixel is robot when its ray hits the robot; if a depth image of
the scene is given, the hit must also be no farther than the measured depth + tol, so scene objects in
front of the robot keep their pixels. Use it to drop the robot's own pixels from a back-projected cloud.
"""

from __future__ import annotations

import mujoco
import numpy as np

from pointworld.geometry.cameras import pixel_grid
from pointworld.robots.assets import VISUAL_GROUP
from pointworld.robots.embodiments import Embodiment
from pointworld.types import CameraIntrinsics, check_array, check_rigid_transform

RAY_CUTOFF = 50.0
"""Metres; geoms farther than this from the camera are ignored."""


def robot_ray_depth(
    embodiment: Embodiment, qpos: np.ndarray, intrinsics: CameraIntrinsics, T_world_cam: np.ndarray
) -> np.ndarray:
    """(H, W) float64 depth (camera z, metres) of the robot's visual surface per pixel, 0 where no robot.

    qpos: (nq,) in the embodiment's layout; T_world_cam: (4, 4) OpenCV camera pose.
    """
    qpos = np.asarray(qpos, dtype=np.float64)
    check_array("qpos", qpos, (embodiment.nq,))
    T = check_rigid_transform("T_world_cam", np.asarray(T_world_cam, dtype=np.float64))
    model = embodiment.model
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    u, v = pixel_grid(intrinsics)
    dirs_cam = np.stack([(u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy, np.ones_like(u)], -1)
    dirs_cam /= np.linalg.norm(dirs_cam, axis=-1, keepdims=True)  # (H, W, 3) unit rays, so dist is metres
    dirs_world = dirs_cam.reshape(-1, 3) @ T[:3, :3].T  # (H*W, 3)
    n = dirs_world.shape[0]
    geomid = np.full(n, -1, dtype=np.int32)
    dist = np.full(n, -1.0)
    groups = np.zeros(6, dtype=np.uint8)
    groups[VISUAL_GROUP] = 1
    mujoco.mj_multiRay(
        model, data, T[:3, 3].copy(), np.ascontiguousarray(dirs_world).reshape(-1), groups, True, -1,
        geomid, dist, None, n, RAY_CUTOFF,
    )  # fmt: skip
    hit = geomid >= 0
    depth = np.where(hit, dist * dirs_cam.reshape(-1, 3)[:, 2], 0.0)  # ray length -> optical-axis depth
    return depth.reshape(intrinsics.height, intrinsics.width)


def robot_mask(
    embodiment: Embodiment,
    qpos: np.ndarray,
    intrinsics: CameraIntrinsics,
    T_world_cam: np.ndarray,
    depth: np.ndarray | None = None,
    tol: float = 0.02,
) -> np.ndarray:
    """(H, W) bool, True where the camera sees the robot.

    depth: optional (H, W) measured scene depth (0 = unknown); with it, a robot hit counts only if it is
    not behind the measured surface by more than tol metres (unknown-depth pixels count as robot).
    """
    robot_depth = robot_ray_depth(embodiment, qpos, intrinsics, T_world_cam)
    mask = robot_depth > 0
    if depth is not None:
        depth = check_array("depth", np.asarray(depth, dtype=np.float64), (intrinsics.height, intrinsics.width))
        mask &= (depth <= 0) | (robot_depth <= depth + tol)
    return mask
