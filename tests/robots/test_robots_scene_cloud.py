"""End to end on a rendered scene: back-projected robot pixels lie on the FK-posed robot surface, and the
ray-cast robot mask removes them from the scene cloud while the table stays."""

from __future__ import annotations

import mujoco
import numpy as np
from scipy.spatial import cKDTree

from pointworld.geometry.cameras import unproject_depth
from pointworld.robots import get_embodiment
from pointworld.robots.masks import robot_mask
from pointworld.types import CameraIntrinsics

WIDTH, HEIGHT, FOVY = 160, 120, 60.0


def _render_scene():
    """The free 2F-85 (fingers down) over a table, seen obliquely; returns what the camera saw."""
    emb = get_embodiment("free_2f85")
    spec = emb.spec()
    spec.visual.global_.offwidth, spec.visual.global_.offheight = WIDTH, HEIGHT
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.4, 0.4, 0.01], pos=[0, 0, -0.01])
    cam_pos = np.array([0.3, -0.25, 0.35])
    forward = np.array([0.0, 0.0, 0.08]) - cam_pos
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    R = np.stack([right, np.cross(forward, right), forward], axis=1)  # OpenCV camera axes in the world
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, (R @ np.diag([1.0, -1.0, -1.0])).reshape(-1))  # MuJoCo cameras look along -z
    spec.worldbody.add_camera(name="cam", pos=cam_pos.tolist(), quat=quat.tolist(), fovy=FOVY)
    model = spec.compile()
    # Root at 0.2 m, rotated 180 degrees about x so the fingers point down at the table; half open.
    qpos = emb.qpos_from_pose_and_openness(np.array([[0.0, 0.0, 0.2, 0.0, 1.0, 0.0, 0.0]]), np.array([0.5]))[0]
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_forward(model, data)
    with mujoco.Renderer(model, HEIGHT, WIDTH) as renderer:
        renderer.enable_depth_rendering()
        renderer.update_scene(data, camera="cam")
        depth = renderer.render().astype(np.float32)
    f = 0.5 * HEIGHT / np.tan(np.deg2rad(FOVY) / 2)
    intr = CameraIntrinsics(f, f, (WIDTH - 1) / 2, (HEIGHT - 1) / 2, WIDTH, HEIGHT)
    T_world_cam = np.eye(4)
    T_world_cam[:3, :3], T_world_cam[:3, 3] = R, cam_pos
    valid = (depth > 0) & (depth < 0.99 * model.vis.map.zfar * model.stat.extent)
    return emb, qpos, intr, T_world_cam, np.where(valid, depth, 0.0)


def test_masked_cloud_has_no_robot_points_and_keeps_the_table():
    emb, qpos, intr, T, depth = _render_scene()
    points = unproject_depth(depth, intr, T)  # (H, W, 3)
    mask = robot_mask(emb, qpos, intr, T, depth=depth)
    valid = depth > 0
    assert 0.02 < mask.mean() < 0.5
    # Robot surface, posed by FK, sampled densely (about 1 mm apart).
    sample = emb.surface(20_000, seed=1)
    poses = emb.link_poses(qpos[None])[0]
    surface = np.einsum("rij,rj->ri", poses[sample.body, :3, :3], sample.points) + poses[sample.body, :3, 3]
    dist = cKDTree(surface).query(points.reshape(-1, 3))[0].reshape(depth.shape)
    # Back-projected robot pixels land on the robot's surface: unprojection, intrinsics, FK and the
    # surface sample agree.
    assert np.median(dist[mask & valid]) < 0.0012
    # After masking, what is left is the table (z ~ 0), with at most a few silhouette-edge pixels.
    kept = valid & ~mask
    assert kept.sum() > 0.4 * valid.size
    assert (dist[kept] < 0.003).sum() <= 0.01 * mask.sum()
    assert np.abs(points[kept][:, 2]).max() < 0.001  # a half-pixel principal point error shows here
