"""A.5.4 clip filtering: 16-frame windows kept when the gripper changes state or the end effector moves.

Windows of `window` frames at stride `stride` over the aligned (downsampled) episode. The gripper is
'closed' in a frame when its position (DROID: 0 = open, 1 = closed) exceeds 0.5; a window is predominantly
closed when most of its frames are. End-effector motion is the largest position change and the largest
rotation angle of the gripper mount relative to the window's first frame. Thresholds: (0.005 m, 0.10 rad)
when predominantly open, (0.002 m, 0.05 rad) when predominantly closed; either one exceeded keeps the
window, and so does any change of gripper state inside it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ClipFilterConfig:
    """A.5.4 clip filter."""

    window: int = 16
    """Frames per candidate window (F)."""
    stride: int = 1
    """Frames between window starts (s)."""
    open_thresholds: tuple[float, float] = (0.005, 0.10)
    """(m, rad) motion thresholds when the gripper is predominantly open."""
    closed_thresholds: tuple[float, float] = (0.002, 0.05)
    """(m, rad) motion thresholds when the gripper is predominantly closed."""
    closed_above: float = 0.5
    """Gripper position above which the gripper counts as closed."""


@dataclass(frozen=True)
class ClipWindow:
    """A kept window: first frame, why it was kept ('gripper_change' or 'motion'), motion (m, rad)."""

    start: int
    reason: str
    translation: float
    rotation: float


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> (...,) angles in radians."""
    return np.arccos(np.clip((np.trace(R, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0))


def filter_windows(ee_poses: np.ndarray, gripper: np.ndarray, cfg: ClipFilterConfig | None = None) -> list[ClipWindow]:
    """Kept windows of an episode.

    ee_poses: (F, 4, 4) end-effector poses per aligned frame; gripper: (F,) DROID gripper position.
    """
    cfg = cfg or ClipFilterConfig()
    if cfg.window < 2 or cfg.stride < 1:
        raise ValueError(f"window/stride: need window >= 2 and stride >= 1, got {cfg.window}, {cfg.stride}")
    n = len(gripper)
    if ee_poses.shape != (n, 4, 4):
        raise ValueError(f"ee_poses: expected ({n}, 4, 4) to match gripper, got {ee_poses.shape}")
    closed = np.asarray(gripper) > cfg.closed_above
    kept = []
    for s in range(0, n - cfg.window + 1, cfg.stride):
        sl = slice(s, s + cfg.window)
        P = ee_poses[sl]
        trans = float(np.linalg.norm(P[:, :3, 3] - P[0, :3, 3], axis=-1).max())
        rot = float(rotation_angle(np.swapaxes(P[0, :3, :3], -1, -2)[None] @ P[:, :3, :3]).max())
        c = closed[sl]
        if c.any() and not c.all():
            kept.append(ClipWindow(s, "gripper_change", trans, rot))
            continue
        t_thr, r_thr = cfg.closed_thresholds if c.mean() > 0.5 else cfg.open_thresholds
        if trans > t_thr or rot > r_thr:
            kept.append(ClipWindow(s, "motion", trans, rot))
    return kept
