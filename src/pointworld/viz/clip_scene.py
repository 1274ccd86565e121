"""What the viewers draw of a stored clip: fused point flows, visibility, cameras and robot points.

Pure numpy, so it is easy to test. Points are subsampled with a fixed stride (the same points at
every step, and the same points every time a clip is opened); browsers stay responsive at a few
tens of thousands of points.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pointworld.types import CameraIntrinsics, RawClip

MAX_VIEW_POINTS = 40000
"""Scene points drawn per clip by default."""
ROBOT_VIEW_POINTS = 800
"""Robot surface points drawn per step."""
MAX_IMAGE_WIDTH = 320
"""Camera images on frusta are shrunk to at most this width (pixels)."""


@dataclass
class CameraPose:
    """One camera as a viser frustum: fov (vertical, rad), aspect (w / h), pose (wxyz, position) in the
    world frame (OpenCV camera axes, as viser expects), and its t = 0 image (h, w, 3) uint8."""

    name: str
    fov: float
    aspect: float
    wxyz: np.ndarray
    position: np.ndarray
    image: np.ndarray


@dataclass
class ClipView:
    """A clip ready to draw. T frames, N drawn scene points, R robot points per frame.

    flows: (T, N, 3) float32 world positions; colors: (N, 3) uint8 RGB; visibility: (T, N) bool (visible
    in the point's own camera at that frame); camera_index: (N,) int64 into `cameras`; robot: (T, R, 3)
    float32 or None when the embodiment's surface cannot be rebuilt (robot_error says why);
    total_points: scene points in the clip before subsampling.
    """

    clip_id: str
    domain: str
    metadata: dict[str, Any]
    flows: np.ndarray
    colors: np.ndarray
    visibility: np.ndarray
    camera_index: np.ndarray
    cameras: list[CameraPose]
    robot: np.ndarray | None
    total_points: int
    robot_error: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(self.flows.shape[0])

    @property
    def num_points(self) -> int:
        return int(self.flows.shape[1])

    def centre(self) -> np.ndarray:
        """(3,) middle of the t = 0 cloud's bounding box."""
        lo, hi = self.flows[0].min(0), self.flows[0].max(0)
        return ((lo + hi) / 2).astype(np.float64)

    def extent(self) -> float:
        """Largest side of the t = 0 cloud's bounding box, metres."""
        return float((self.flows[0].max(0) - self.flows[0].min(0)).max())

    def displacement(self) -> np.ndarray:
        """(T, N) distance of every drawn point from its t = 0 position."""
        return np.linalg.norm(self.flows - self.flows[:1], axis=-1)


def stride_indices(n: int, k: int) -> np.ndarray:
    """(min(n, k),) int64 evenly spread indices into range(n), deterministic."""
    if n <= k:
        return np.arange(n, dtype=np.int64)
    return np.linspace(0, n - 1, k).round().astype(np.int64)


def quat_wxyz(rotation: np.ndarray) -> np.ndarray:
    """(4,) unit quaternion (w, x, y, z) of a (3, 3) rotation matrix."""
    import viser.transforms as vtf

    return np.asarray(vtf.SO3.from_matrix(np.asarray(rotation, dtype=np.float64)).wxyz, dtype=np.float64)


def camera_pose(name: str, intrinsics: CameraIntrinsics, T_world_cam: np.ndarray, rgb: np.ndarray) -> CameraPose:
    """A frustum for a pinhole camera; T_world_cam (4, 4) maps camera points into the world; rgb (H, W, 3)."""
    fov = 2.0 * float(np.arctan2(intrinsics.height / 2.0, intrinsics.fy))
    step = max(1, int(np.ceil(intrinsics.width / MAX_IMAGE_WIDTH)))
    return CameraPose(
        name=name,
        fov=fov,
        aspect=intrinsics.width / intrinsics.height,
        wxyz=quat_wxyz(T_world_cam[:3, :3]),
        position=np.asarray(T_world_cam[:3, 3], dtype=np.float64),
        image=np.ascontiguousarray(rgb[::step, ::step]),
    )


def robot_points(raw: RawClip, num_points: int = ROBOT_VIEW_POINTS) -> tuple[np.ndarray | None, str | None]:
    """((T, R, 3) float32 robot surface points by forward kinematics, None) or (None, why not)."""
    from pointworld.robots import compute_robot_flows

    try:
        flows = compute_robot_flows(raw.robot, num_points=num_points)
    except (ValueError, KeyError, FileNotFoundError) as exc:
        return None, f"robot {raw.robot.embodiment!r}: {exc}"
    return flows.positions.astype(np.float32), None


def clip_view(raw: RawClip, max_points: int = MAX_VIEW_POINTS, robot_count: int = ROBOT_VIEW_POINTS) -> ClipView:
    """The drawable form of a stored clip: all cameras fused, subsampled to at most `max_points` points."""
    if max_points < 1:
        raise ValueError(f"--max-points: must be at least 1, got {max_points}")
    flows = np.concatenate([c.flows for c in raw.cameras], axis=1)  # (T, N_all, 3)
    colors = np.concatenate([c.colors for c in raw.cameras])
    visibility = np.concatenate([c.visibility for c in raw.cameras], axis=1)
    valid = np.concatenate([c.depth_valid for c in raw.cameras])
    camera_index = np.concatenate([np.full(c.flows.shape[1], i, dtype=np.int64) for i, c in enumerate(raw.cameras)])
    if flows.shape[1] == 0:
        raise ValueError(f"clip {raw.clip_id}: no scene points in any camera")
    # Untrusted depth would draw as floating specks; the model never sees those points either.
    kept = np.flatnonzero(valid) if valid.any() else np.arange(flows.shape[1])
    kept = kept[stride_indices(len(kept), max_points)]
    robot, robot_error = robot_points(raw, robot_count)
    cameras = [camera_pose(c.name, c.view.intrinsics, c.view.T_world_cam, c.view.rgb) for c in raw.cameras]
    return ClipView(
        clip_id=raw.clip_id,
        domain=raw.domain,
        metadata=dict(raw.metadata),
        flows=np.ascontiguousarray(flows[:, kept], dtype=np.float32),
        colors=np.ascontiguousarray(colors[kept], dtype=np.uint8),
        visibility=np.ascontiguousarray(visibility[:, kept]),
        camera_index=camera_index[kept],
        cameras=cameras,
        robot=robot,
        total_points=int(flows.shape[1]),
        robot_error=robot_error,
    )


def metadata_markdown(view: ClipView, max_items: int = 12) -> str:
    """A short Markdown summary of a clip for the side panel."""
    moving = (view.displacement().max(0) > 0.01).mean() if view.num_frames > 1 else 0.0
    lines = [
        f"**{view.clip_id}** ({view.domain})",
        "",
        f"- frames: {view.num_frames} (dt 0.1 s)",
        f"- points: {view.num_points} drawn of {view.total_points}",
        f"- cameras: {', '.join(c.name for c in view.cameras)}",
        f"- moving (> 1 cm): {100 * moving:.1f} % of drawn points",
    ]
    if view.robot_error:
        lines.append(f"- robot: not drawn ({view.robot_error})")
    shown = 0
    for key, value in view.metadata.items():
        if isinstance(value, (str, int, float, bool)) and shown < max_items:
            lines.append(f"- {key}: {value:.4g}" if isinstance(value, float) else f"- {key}: {value}")
            shown += 1
    return "\n".join(lines)
