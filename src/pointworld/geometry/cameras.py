"""OpenCV pinhole cameras: back-projection of depth images and projection of world points.

Frames follow OpenCV (x right, y down, z forward). Pixel centres sit at integer coordinates:
pixel (row v, column u) covers [u - 0.5, u + 0.5) x [v - 0.5, v + 0.5), so the nearest pixel of a
projected point is round(u), round(v). Depth is the z coordinate in the camera frame (not the ray
length). `T_world_cam` (4, 4) maps camera-frame points into the world frame.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

if TYPE_CHECKING:  # annotations only: geometry imports nothing of ours at run time
    from pointworld.types import CameraIntrinsics, RGBDView

# Points closer than this to the camera plane are treated as behind it (their uv is not meaningful).
MIN_DEPTH = 1e-6


def pixel_grid(intrinsics: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) float64 arrays u (column) and v (row) of every pixel centre."""
    v, u = np.mgrid[0 : intrinsics.height, 0 : intrinsics.width].astype(np.float64)
    return u, v


def unproject_depth(depth: np.ndarray, intrinsics: CameraIntrinsics, T_world_cam: np.ndarray) -> np.ndarray:
    """Back-project a depth image into world points.

    depth: (H, W) metres along the optical axis (any value; 0 gives the camera centre, callers mask
    invalid pixels themselves); intrinsics: image size must match depth; T_world_cam: (4, 4).
    Returns (H, W, 3) float64 world positions of every pixel centre.
    """
    depth = np.asarray(depth)
    if depth.shape != (intrinsics.height, intrinsics.width):
        raise ValueError(
            f"depth: expected ({intrinsics.height}, {intrinsics.width}) from intrinsics, got {depth.shape}"
        )
    z = depth.astype(np.float64)
    u, v = pixel_grid(intrinsics)
    cam = np.stack([(u - intrinsics.cx) / intrinsics.fx * z, (v - intrinsics.cy) / intrinsics.fy * z, z], -1)
    T = np.asarray(T_world_cam, dtype=np.float64)
    return cam @ T[:3, :3].T + T[:3, 3]  # (H, W, 3)


def world_to_camera(points_world: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
    """(N, 3) world points -> (N, 3) float64 camera-frame points."""
    T = np.asarray(T_world_cam, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    # camera = Rᵀ (world - t), written without forming the inverse.
    return (np.asarray(points_world, dtype=np.float64) - t) @ R


def project_points(
    points_world: np.ndarray, intrinsics: CameraIntrinsics, T_world_cam: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Project world points into the image.

    points_world: (N, 3). Returns uv (N, 2) float64 pixel coordinates (column, row) and z (N,)
    float64 camera depth. uv stays finite for every point, but is meaningful only where
    z > MIN_DEPTH; use `in_image` to select projectable points.
    """
    points_world = np.asarray(points_world)
    if points_world.ndim != 2 or points_world.shape[1] != 3:
        raise ValueError(f"points_world: expected shape (N, 3), got {points_world.shape}")
    cam = world_to_camera(points_world, T_world_cam)
    z = cam[:, 2]
    zs = np.where(z > MIN_DEPTH, z, MIN_DEPTH)  # finite division; masked out by in_image
    uv = np.stack(
        [intrinsics.fx * cam[:, 0] / zs + intrinsics.cx, intrinsics.fy * cam[:, 1] / zs + intrinsics.cy], -1
    )
    return uv, z


def in_image(uv: np.ndarray, z: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
    """(N,) bool: in front of the camera (z > MIN_DEPTH) and the nearest pixel lies inside the image."""
    u, v = uv[:, 0], uv[:, 1]
    return (
        (z > MIN_DEPTH)
        & (u >= -0.5)
        & (u < intrinsics.width - 0.5)
        & (v >= -0.5)
        & (v < intrinsics.height - 0.5)
    )


def nearest_pixel(uv: np.ndarray, intrinsics: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) uv -> int64 column and row of the nearest pixel, clipped into the image."""
    col = np.clip(np.floor(uv[:, 0] + 0.5), 0, intrinsics.width - 1).astype(np.int64)
    row = np.clip(np.floor(uv[:, 1] + 0.5), 0, intrinsics.height - 1).astype(np.int64)
    return col, row


def depth_consistent(points_world: np.ndarray, view: RGBDView, tol: float = 0.005) -> np.ndarray:
    """(N,) bool: the point projects into `view`, the depth at its nearest pixel is valid, and the
    point's camera depth agrees with it to within `tol` metres (i.e. the view sees this point and it
    is not occluded)."""
    if tol < 0:
        raise ValueError(f"tol: expected a non-negative tolerance in metres, got {tol}")
    uv, z = project_points(points_world, view.intrinsics, view.T_world_cam)
    inside = in_image(uv, z, view.intrinsics)
    col, row = nearest_pixel(uv, view.intrinsics)
    observed = view.depth[row, col].astype(np.float64)
    valid = view.depth_valid[row, col] & (observed > 0)
    return inside & valid & (np.abs(z - observed) < tol)


# ----------------------------------------------------------------------------------------------
# torch, batched over views (for the model's 2D encoder)


def intrinsics_matrix_torch(
    intrinsics: list[CameraIntrinsics], dtype=torch.float32, device=None
) -> torch.Tensor:
    """V intrinsics -> (V, 3, 3) camera matrices."""
    return torch.as_tensor(np.stack([k.K for k in intrinsics]), dtype=dtype, device=device)


def project_points_torch(
    points_world: torch.Tensor, K: torch.Tensor, T_world_cam: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project points into V cameras at once.

    points_world: (N, 3) shared by all views or (V, N, 3); K: (V, 3, 3); T_world_cam: (V, 4, 4).
    Returns uv (V, N, 2) pixel coordinates and z (V, N) camera depth; as in `project_points`, uv is
    finite everywhere but meaningful only where z > MIN_DEPTH.
    """
    R = T_world_cam[:, :3, :3]  # (V, 3, 3)
    t = T_world_cam[:, None, :3, 3]  # (V, 1, 3)
    cam = (points_world.to(R.dtype) - t) @ R  # (V, N, 3): Rᵀ (x - t)
    z = cam[..., 2]
    zs = z.clamp_min(MIN_DEPTH)
    fx, fy = K[:, 0, 0, None], K[:, 1, 1, None]  # (V, 1)
    cx, cy = K[:, 0, 2, None], K[:, 1, 2, None]
    uv = torch.stack([fx * cam[..., 0] / zs + cx, fy * cam[..., 1] / zs + cy], -1)  # (V, N, 2)
    return uv, z


def in_image_torch(
    uv: torch.Tensor, z: torch.Tensor, width: torch.Tensor, height: torch.Tensor
) -> torch.Tensor:
    """uv (V, N, 2), z (V, N), width/height (V,) -> (V, N) bool, same rule as `in_image`."""
    u, v = uv[..., 0], uv[..., 1]
    w, h = width[:, None].to(uv.dtype), height[:, None].to(uv.dtype)
    return (z > MIN_DEPTH) & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)
