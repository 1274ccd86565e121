"""2D point tracking under workspace and non-robot masks (A.5.4), with per-point visibility.

Default backend: pyramidal Lucas-Kanade (OpenCV), frame to frame, with a forward-backward check: a point
is tracked from t-1 to t, tracked back, and dropped when it does not return within `fb_threshold` pixels,
when LK reports failure, when it leaves the image or the allowed mask of frame t (the robot covers it),
or when the patch residual is large. A dropped point stays invisible (LK cannot re-find it; CoTracker3,
through pointworld.annotate.adapters, can). Query points are a pixel grid on the first frame inside its
allowed mask.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class TrackConfig:
    """Lucas-Kanade tracking settings."""

    grid_stride: int = 2
    """Query every n-th pixel row and column of the first frame."""
    win_size: int = 15
    """LK window (pixels)."""
    max_level: int = 3
    """Pyramid levels above the base image."""
    fb_threshold: float = 0.5
    """Largest forward-backward error (pixels) of a kept point."""
    max_residual: float = 20.0
    """Largest mean absolute patch difference (grey levels) of a kept point."""


@dataclass
class Tracks:
    """uv: (T, N, 2) float32 pixel positions (column, row; held at the last good value once lost);
    visible: (T, N) bool; query: (N, 2) int64 (row, col) of each point's first-frame pixel."""

    uv: np.ndarray
    visible: np.ndarray
    query: np.ndarray


def grid_queries(allowed: np.ndarray, stride: int) -> np.ndarray:
    """(N, 2) int64 (row, col) of every stride-th pixel where `allowed` (H, W) is True."""
    if stride < 1:
        raise ValueError(f"grid_stride: must be >= 1, got {stride}")
    grid = np.zeros_like(allowed, dtype=bool)
    grid[::stride, ::stride] = True
    return np.argwhere(grid & allowed).astype(np.int64)


def _lk(prev: np.ndarray, nxt: np.ndarray, pts: np.ndarray, cfg: TrackConfig):
    p, st, err = cv2.calcOpticalFlowPyrLK(
        prev, nxt, pts.reshape(-1, 1, 2), None, winSize=(cfg.win_size, cfg.win_size), maxLevel=cfg.max_level,
        criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01),
    )
    return p.reshape(-1, 2), st.reshape(-1).astype(bool), err.reshape(-1)


def track_lk(gray: np.ndarray, allowed: np.ndarray, cfg: TrackConfig | None = None,
             query: np.ndarray | None = None) -> Tracks:
    """Track a grid of first-frame points through a short clip.

    gray: (T, H, W) uint8 frames; allowed: (T, H, W) bool, where points may be (workspace, not robot);
    query: optional (N, 2) (row, col) starting pixels (default: the grid on allowed[0]).
    """
    cfg = cfg or TrackConfig()
    if gray.ndim != 3 or gray.dtype != np.uint8:
        raise ValueError(f"gray: expected (T, H, W) uint8 frames, got {gray.shape} {gray.dtype}")
    if allowed.shape != gray.shape:
        raise ValueError(f"allowed: expected {gray.shape} like gray, got {allowed.shape}")
    T, H, W = gray.shape
    q = grid_queries(allowed[0], cfg.grid_stride) if query is None else np.asarray(query, dtype=np.int64)
    uv = np.zeros((T, len(q), 2), np.float32)
    uv[0] = q[:, ::-1]
    vis = np.zeros((T, len(q)), bool)
    vis[0] = True
    for t in range(1, T):
        uv[t] = uv[t - 1]
        alive = np.nonzero(vis[t - 1])[0]
        if len(alive) == 0:
            continue
        p0 = uv[t - 1, alive].astype(np.float32)
        p1, st, err = _lk(gray[t - 1], gray[t], p0, cfg)
        back, st_b, _ = _lk(gray[t], gray[t - 1], p1.astype(np.float32), cfg)
        fb = np.linalg.norm(back - p0, axis=1)
        col, row = np.rint(p1[:, 0]).astype(int), np.rint(p1[:, 1]).astype(int)
        inside = (col >= 0) & (col < W) & (row >= 0) & (row < H)
        ok = st & st_b & inside & (fb < cfg.fb_threshold) & (err < cfg.max_residual)
        ok[ok] &= allowed[t, row[ok], col[ok]]
        uv[t, alive[ok]] = p1[ok]
        vis[t, alive[ok]] = True
    return Tracks(uv, vis, q)
