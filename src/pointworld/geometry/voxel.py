"""Voxel-grid downsampling: one point per occupied voxel.

Voxels are the axis-aligned cubes [k * s, (k + 1) * s) for integer k per axis (s = voxel size),
anchored at the world origin so the same point set always gives the same grid.
"""

from __future__ import annotations

import numpy as np


def voxel_keys(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """(N, 3) points -> (N, 3) int64 integer voxel coordinates floor(p / voxel_size)."""
    if not voxel_size > 0:
        raise ValueError(f"voxel_size: expected a positive size in metres, got {voxel_size}")
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points: expected shape (N, 3), got {points.shape}")
    return np.floor(points.astype(np.float64) / voxel_size).astype(np.int64)


def voxel_ids(keys: np.ndarray) -> tuple[np.ndarray, int]:
    """(N, 3) int voxel keys -> ((N,) int64 dense voxel id in [0, V), number V of occupied voxels).

    Ids follow the lexicographic order of the keys, so they are deterministic.
    """
    if len(keys) == 0:
        return np.zeros(0, dtype=np.int64), 0
    shifted = keys - keys.min(axis=0)  # (N, 3) non-negative
    span = shifted.max(axis=0).astype(np.float64) + 1
    if span.prod() < 2.0**62:
        # Mixed-radix linear index: same order as the keys' lexicographic order, and a 1-D unique is
        # ~40x faster than np.unique(axis=0) on (N, 3) rows.
        linear = (shifted[:, 0] * int(span[1]) + shifted[:, 1]) * int(span[2]) + shifted[:, 2]
        _, ids = np.unique(linear, return_inverse=True)
    else:  # coordinates too far apart for one int64
        _, ids = np.unique(keys, axis=0, return_inverse=True)
    ids = ids.reshape(-1).astype(np.int64)
    return ids, int(ids.max()) + 1


def voxel_sample_indices(
    points: np.ndarray, voxel_size: float, rng: np.random.Generator | None = None
) -> np.ndarray:
    """Pick one point per occupied voxel.

    points: (N, 3). With rng None the pick is deterministic: the point nearest its voxel's centre
    (ties go to the lowest index); with rng a uniformly random point of each voxel.
    Returns sorted (V,) int64 indices into points, one per occupied voxel.
    """
    keys = voxel_keys(points, voxel_size)
    ids, num_voxels = voxel_ids(keys)
    if len(ids) == 0:
        return np.zeros(0, dtype=np.int64)
    if rng is None:
        centres = (keys + 0.5) * voxel_size
        priority = np.linalg.norm(points.astype(np.float64) - centres, axis=1)
    else:
        priority = rng.random(len(ids))
    # Each voxel's lowest priority, then its first point at that priority: the same picks as a sort by
    # (voxel, priority, index), in about half the time of that three-key sort. NaN priorities (NaN points) sort
    # last there: fmin skips them, and a voxel of NaNs alone keeps best = NaN and picks its first point.
    best = np.full(num_voxels, np.nan)
    np.fmin.at(best, ids, priority)
    voxel_best = best[ids]  # (N,)
    candidates = np.flatnonzero((priority == voxel_best) | np.isnan(voxel_best))  # ascending point index
    _, first = np.unique(ids[candidates], return_index=True)  # the lowest index of each voxel
    return np.sort(candidates[first]).astype(np.int64)
