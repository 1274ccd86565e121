"""3D trajectories from 2D tracks (A.5.4): lifting, multi-scale DBSCAN outlier removal, per-frame normals.

Lifting: a tracked pixel at frame t is back-projected with that frame's metric depth (nearest pixel),
the camera intrinsics and the (refined) extrinsics into the robot base frame. A frame without valid depth
at the point makes it invisible there; invisible frames hold the last visible position (supervision
ignores them through the visibility flags).

Outliers: at every frame, DBSCAN (scikit-learn) runs on the visible points of all external cameras
together at each radius in `eps` with `min_samples`; each (frame, radius) test where a point is noise
counts as one outlier vote, and a point whose votes exceed `max_outlier_fraction` of its tests (frames
where it is visible x radii) is discarded. (At one radius the noise set shrinks as the radius grows, so a
union or intersection over radii would reduce to a single radius; the vote keeps both scales in play:
a point must be an outlier at the fine scale in more than 40 % of its frames, or at both scales in more
than 20 %, to go.)

Normals: per frame, PCA normals (pointworld.geometry.estimate_normals: k = 30 within 0.1 m) of each
camera's visible points, oriented toward that camera; then frame by frame a normal that points against
its previous frame's normal is flipped (temporal consistency).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sklearn.cluster import DBSCAN

from pointworld.geometry.normals import estimate_normals
from pointworld.types import CameraIntrinsics


@dataclass(frozen=True)
class PostConfig:
    """A.5.4 post-processing."""

    eps: tuple[float, ...] = (0.02, 0.05)
    """DBSCAN radii (m)."""
    min_samples: int = 5
    """DBSCAN minimum core size."""
    max_outlier_fraction: float = 0.2
    """A point whose outlier votes exceed this fraction of its tests is discarded."""
    normal_k: int = 30
    """Neighbours of a normal estimate."""
    normal_radius: float = 0.1
    """Neighbourhood radius of a normal estimate (m)."""


def lift_tracks(uv: np.ndarray, visible: np.ndarray, depth: np.ndarray, valid: np.ndarray,
                intrinsics: CameraIntrinsics, T_base_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Back-project tracks into the base frame.

    uv: (T, N, 2) pixels; visible: (T, N); depth / valid: (T, H, W) metric depth and its validity;
    T_base_cam: (4, 4). Returns positions (T, N, 3) float64 and visibility (T, N) (tracked and depth valid).
    """
    T, N, _ = uv.shape
    col = np.clip(np.rint(uv[..., 0]).astype(np.int64), 0, intrinsics.width - 1)
    row = np.clip(np.rint(uv[..., 1]).astype(np.int64), 0, intrinsics.height - 1)
    t_idx = np.arange(T)[:, None]
    z = depth[t_idx, row, col].astype(np.float64)  # (T, N)
    vis = visible & valid[t_idx, row, col]
    cam = np.stack([(uv[..., 0] - intrinsics.cx) / intrinsics.fx * z, (uv[..., 1] - intrinsics.cy) / intrinsics.fy * z,
                    z], -1)  # (T, N, 3)
    pts = cam @ T_base_cam[:3, :3].T + T_base_cam[:3, 3]
    # hold the last visible position through invisible frames
    for t in range(1, T):
        pts[t] = np.where(vis[t, :, None], pts[t], pts[t - 1])
    return pts, vis


def dbscan_outliers(positions: np.ndarray, visible: np.ndarray, cfg: PostConfig | None = None) -> np.ndarray:
    """(N,) bool outlier flags of trajectories (T, N, 3) with visibility (T, N) (see module docstring)."""
    cfg = cfg or PostConfig()
    T, N, _ = positions.shape
    votes = np.zeros(N)
    tests = np.zeros(N)
    for t in range(T):
        idx = np.nonzero(visible[t])[0]
        if len(idx) == 0:
            continue
        for eps in cfg.eps:
            labels = DBSCAN(eps=eps, min_samples=cfg.min_samples).fit(positions[t, idx]).labels_
            votes[idx] += labels < 0
            tests[idx] += 1
    return votes > cfg.max_outlier_fraction * np.maximum(tests, 1)


def normals_over_time(positions: np.ndarray, visible: np.ndarray, camera_center: np.ndarray,
                      cfg: PostConfig | None = None) -> np.ndarray:
    """(T, N, 3) float32 unit normals: per frame toward the camera, then flipped to agree with the previous
    frame. Invisible points keep their previous frame's normal. camera_center: (3,) or per frame (T, 3)."""
    cfg = cfg or PostConfig()
    T, N, _ = positions.shape
    centers = np.broadcast_to(np.asarray(camera_center, dtype=np.float64), (T, 3))
    out = np.zeros((T, N, 3), np.float32)
    for t in range(T):
        idx = np.nonzero(visible[t])[0] if t > 0 else np.arange(N)
        n = np.zeros((N, 3), np.float32) if t == 0 else out[t - 1].copy()
        if len(idx):
            n[idx] = estimate_normals(positions[t, idx], cfg.normal_k, cfg.normal_radius, centers[t])
        if t > 0:
            flip = (n * out[t - 1]).sum(-1) < 0
            n[flip] *= -1
        out[t] = n
    return out
