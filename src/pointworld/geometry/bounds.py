"""Workspace-bounds filter over a whole clip (Table 1: bounds filtering)."""

from __future__ import annotations

import numpy as np


def within_bounds_over_clip(flows: np.ndarray, half_extent: float) -> np.ndarray:
    """(T, N, 3) point positions over a clip -> (N,) bool, True for points whose every position lies
    in the cube [-half_extent, half_extent]^3 (points that ever leave it are dropped)."""
    if not half_extent > 0:
        raise ValueError(f"half_extent: expected a positive half size in metres, got {half_extent}")
    flows = np.asarray(flows)
    if flows.ndim != 3 or flows.shape[2] != 3:
        raise ValueError(f"flows: expected shape (T, N, 3), got {flows.shape}")
    inside = np.abs(flows) <= half_extent  # (T, N, 3); NaN compares False, so NaN points are dropped
    # the same test as inside.all(axis=(0, 2)), reduced over contiguous rows: 4x faster at 11 x 18k points
    T, N, _ = flows.shape
    return inside.reshape(T, N * 3).all(axis=0).reshape(N, 3).all(axis=1)
