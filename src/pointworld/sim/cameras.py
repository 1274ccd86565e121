"""Three randomised RGB-D cameras per scene (left/right shoulder, head) and headless rendering.

MuJoCo cameras look down their -z axis with +y up; pointworld uses OpenCV (x right, y down, z forward),
so T_world_cam = [R_mj @ diag(1, -1, -1) | p]. Intrinsics follow from MuJoCo's vertical field of view
with square pixels and the principal point at the image centre ((W - 1) / 2, (H - 1) / 2 in the
pixel-centre convention of pointworld.geometry.cameras).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import mujoco
import numpy as np

from pointworld.types import CameraIntrinsics

CAMERA_NAMES: tuple[str, ...] = ("left_shoulder", "right_shoulder", "head")
# Nominal positions (robot stands at -x) and the per-axis jitter of position and look-at target.
_NOMINAL = {
    "left_shoulder": np.array([-0.42, 0.32, 0.36]),
    "right_shoulder": np.array([-0.42, -0.32, 0.36]),
    "head": np.array([-0.38, 0.0, 0.58]),
}
_POS_JITTER = np.array([0.06, 0.06, 0.06])
_TARGET_JITTER = np.array([0.05, 0.06, 0.03])
# Seen regardless of segmentation: depth beyond this (m) counts as background.
MAX_DEPTH = 2.5

_FLIP = np.diag([1.0, -1.0, -1.0])  # MuJoCo camera axes -> OpenCV camera axes


def look_at_xyaxes(pos: np.ndarray, target: np.ndarray) -> np.ndarray:
    """MuJoCo `xyaxes` (6,) of a camera at `pos` looking at `target` with world +z up."""
    f = target - pos
    f = f / np.linalg.norm(f)
    right = np.cross(f, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, f)
    return np.r_[right, up]


def add_cameras(spec: mujoco.MjSpec, rng: np.random.Generator) -> list[str]:
    """Add the three cameras at randomised poses looking at the workspace; returns their names."""
    for name in CAMERA_NAMES:
        pos = _NOMINAL[name] + rng.uniform(-1, 1, 3) * _POS_JITTER
        target = np.array([0.0, 0.0, 0.03]) + rng.uniform(-1, 1, 3) * _TARGET_JITTER
        spec.worldbody.add_camera(name=name, pos=pos.tolist(), fovy=float(rng.uniform(58, 70)))
        cam = spec.camera(name)
        cam.alt.type = mujoco.mjtOrientation.mjORIENTATION_XYAXES
        cam.alt.xyaxes = look_at_xyaxes(pos, target).tolist()
    return list(CAMERA_NAMES)


def camera_intrinsics(model: mujoco.MjModel, camera: str, width: int, height: int) -> CameraIntrinsics:
    """OpenCV intrinsics of a MuJoCo camera rendered at width x height."""
    fovy = np.deg2rad(model.cam_fovy[model.camera(camera).id])
    f = 0.5 * height / np.tan(0.5 * fovy)
    return CameraIntrinsics(float(f), float(f), (width - 1) / 2.0, (height - 1) / 2.0, width, height)


def camera_extrinsics(data: mujoco.MjData, camera: str) -> np.ndarray:
    """(4, 4) float64 T_world_cam in the OpenCV convention, from the camera's current pose."""
    cam = data.camera(camera)
    T = np.eye(4)
    T[:3, :3] = cam.xmat.reshape(3, 3) @ _FLIP
    T[:3, 3] = cam.xpos
    return T


@dataclass
class RenderedView:
    """One camera's images: rgb (H, W, 3) uint8; depth (H, W) float32 metres, 0 = background;
    obj_type / obj_id (H, W) int32 from MuJoCo's segmentation (mjtObj type and id, -1 = nothing)."""

    rgb: np.ndarray
    depth: np.ndarray
    obj_type: np.ndarray
    obj_id: np.ndarray


class SceneRenderer:
    """Offscreen renderer for one model (EGL by default; set MUJOCO_GL before importing mujoco to change)."""

    def __init__(self, model: mujoco.MjModel, width: int, height: int):
        os.environ.setdefault("MUJOCO_GL", "egl")
        self.model = model
        self.renderer = mujoco.Renderer(model, height=height, width=width)
        # Sites are markers, not surfaces: never render them.
        self.option = mujoco.MjvOption()
        self.option.sitegroup[:] = 0

    def close(self) -> None:
        self.renderer.close()

    def depth(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        """(H, W) float32 depth along the optical axis; background (nothing hit or too far) is 0."""
        r = self.renderer
        r.enable_depth_rendering()
        r.update_scene(data, camera=camera, scene_option=self.option)
        depth = r.render().astype(np.float32)
        r.disable_depth_rendering()
        depth[depth > MAX_DEPTH] = 0.0
        return depth

    def segmentation(self, data: mujoco.MjData, camera: str) -> tuple[np.ndarray, np.ndarray]:
        """(obj_type, obj_id), each (H, W) int32."""
        r = self.renderer
        r.enable_segmentation_rendering()
        r.update_scene(data, camera=camera, scene_option=self.option)
        seg = r.render()
        r.disable_segmentation_rendering()
        return seg[..., 1].astype(np.int32), seg[..., 0].astype(np.int32)

    def rgb(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        r = self.renderer
        r.update_scene(data, camera=camera, scene_option=self.option)
        return r.render().copy()

    def view(self, data: mujoco.MjData, camera: str) -> RenderedView:
        """RGB, depth and segmentation of one camera; pixels showing nothing get depth 0."""
        rgb = self.rgb(data, camera)
        depth = self.depth(data, camera)
        obj_type, obj_id = self.segmentation(data, camera)
        depth[obj_id < 0] = 0.0
        return RenderedView(rgb, depth, obj_type, obj_id)
