"""Robot pixel masks by ray casting."""

from __future__ import annotations

import mujoco
import numpy as np
from scipy.ndimage import binary_dilation

from pointworld.geometry.cameras import project_points
from pointworld.robots import get_embodiment
from pointworld.robots.masks import robot_mask, robot_ray_depth
from pointworld.robots.surface import sample_link_surfaces
from pointworld.types import CameraIntrinsics


def _side_camera() -> tuple[CameraIntrinsics, np.ndarray]:
    """A camera 0.4 m along +x from the gripper, looking back at it (OpenCV axes)."""
    intr = CameraIntrinsics(fx=200, fy=200, cx=79.5, cy=59.5, width=160, height=120)
    T = np.eye(4)
    T[:3, :3] = np.stack([[0, 1, 0], [0, 0, -1], [-1, 0, 0]], axis=1)  # columns: camera x, y, z in world
    T[:3, 3] = [0.4, 0.0, 0.07]
    return intr, T


def test_mask_covers_the_gripper_and_nothing_else():
    emb = get_embodiment("free_2f85")
    qpos = emb.qpos_from_pose_and_openness(np.array([[0, 0, 0, 1, 0, 0, 0.0]]), np.array([1.0]))[0]
    intr, T = _side_camera()
    mask = robot_mask(emb, qpos, intr, T)
    assert 0.01 < mask.mean() < 0.5
    # Dense surface points, projected: they land on mask pixels, and every mask pixel is near one.
    sample = sample_link_surfaces(emb.model, emb.gripper_links, 20_000, np.random.default_rng(0))
    poses = emb.link_poses(qpos[None])[0]
    pts = np.einsum("rij,rj->ri", poses[sample.body, :3, :3], sample.points) + poses[sample.body, :3, 3]
    uv, _ = project_points(pts, intr, T)
    col, row = np.round(uv).astype(int).T
    assert (binary_dilation(mask)[row, col]).mean() > 0.99
    hit = np.zeros_like(mask)
    hit[row, col] = True
    assert (mask & ~binary_dilation(hit, iterations=2)).sum() == 0
    # Moving the gripper out of view empties the mask.
    away = qpos.copy()
    away[1] = 5.0  # far to the side, outside the field of view
    assert not robot_mask(emb, away, intr, T).any()


def test_mask_respects_occluding_scene_depth():
    emb = get_embodiment("free_2f85")
    qpos = emb.qpos_from_pose_and_openness(np.array([[0, 0, 0, 1, 0, 0, 0.0]]), np.array([1.0]))[0]
    intr, T = _side_camera()
    full = robot_mask(emb, qpos, intr, T)
    wall = np.full(
        (intr.height, intr.width), 0.2
    )  # something 0.2 m in front of the camera, before the gripper
    assert not robot_mask(emb, qpos, intr, T, depth=wall).any()
    far = np.full((intr.height, intr.width), 5.0)
    assert (robot_mask(emb, qpos, intr, T, depth=far) == full).all()


def test_mask_matches_segmentation_render():
    """The ray-cast mask agrees with MuJoCo's own segmentation rendering of the robot."""
    emb = get_embodiment("free_2f85")
    qpos = emb.qpos_from_pose_and_openness(np.array([[0, 0, 0, 1, 0, 0, 0.0]]), np.array([0.4]))[0]
    intr, T = _side_camera()
    spec = emb.spec()
    spec.visual.global_.offwidth, spec.visual.global_.offheight = intr.width, intr.height
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, (T[:3, :3] @ np.diag([1.0, -1.0, -1.0])).reshape(-1))  # OpenCV -> MuJoCo camera
    fovy = float(np.rad2deg(2 * np.arctan(0.5 * intr.height / intr.fy)))
    spec.worldbody.add_camera(name="cam", pos=list(T[:3, 3]), quat=list(quat), fovy=fovy)
    model = spec.compile()
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_forward(model, data)
    with mujoco.Renderer(model, intr.height, intr.width) as renderer:
        renderer.enable_segmentation_rendering()
        renderer.update_scene(data, camera="cam")
        seg = renderer.render()
        renderer.disable_segmentation_rendering()
        renderer.enable_depth_rendering()
        renderer.update_scene(data, camera="cam")
        depth = renderer.render()  # metres along the optical axis
    rendered = seg[..., 0] >= 0
    mask = robot_mask(emb, qpos, intr, T)
    assert rendered.sum() > 100
    assert (mask != rendered).sum() <= 0.01 * rendered.sum()
    # The ray-cast depth is optical-axis depth (what depth images hold), not the length along the ray.
    ray_depth = robot_ray_depth(emb, qpos, intr, T)
    both = mask & rendered
    off_axis = both & (np.hypot(*np.meshgrid(np.arange(intr.width) - intr.cx, np.arange(intr.height) - intr.cy)) > 30)
    assert off_axis.sum() > 50  # pixels where ray length and depth differ by > 1 %
    assert np.median(np.abs(ray_depth[both] - depth[both])) < 5e-4
