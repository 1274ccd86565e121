"""Surface normals from local neighbourhoods (PCA), oriented toward the camera.

For each point, its k nearest neighbours within `radius` (the point included) are fitted with a
plane; the normal is the covariance eigenvector of smallest eigenvalue, flipped to face the
viewpoint. Points with fewer than 3 such neighbours get the unit direction toward the viewpoint.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

# Neighbourhoods are processed in chunks to keep the (chunk, k, 3) gathers small.
_CHUNK = 16_384


def estimate_normals(
    points: np.ndarray,
    k: int = 30,
    radius: float = 0.1,
    viewpoint: np.ndarray | None = None,
) -> np.ndarray:
    """points (N, 3) -> (N, 3) float32 unit normals.

    viewpoint: (3,) camera centre shared by all points, or (N, 3) per point (e.g. each point's own
    camera when views are fused); None means the origin (points given in the camera frame).
    Normals satisfy n · (viewpoint - p) >= 0.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points: expected shape (N, 3), got {points.shape}")
    if k < 3 or not radius > 0:
        raise ValueError(f"k/radius: need k >= 3 and radius > 0, got k={k}, radius={radius}")
    n = len(points)
    vp = np.zeros(3) if viewpoint is None else np.asarray(viewpoint, dtype=np.float64)
    if vp.shape not in ((3,), (n, 3)):
        raise ValueError(f"viewpoint: expected shape (3,) or ({n}, 3), got {vp.shape}")
    to_view = np.broadcast_to(vp, (n, 3)) - points  # (N, 3)
    normals = np.zeros((n, 3))
    if n == 0:
        return normals.astype(np.float32)

    tree = cKDTree(points)
    kk = min(k, n)
    for start in range(0, n, _CHUNK):
        stop = min(start + _CHUNK, n)
        dist, idx = tree.query(points[start:stop], k=kk, distance_upper_bound=radius)
        dist, idx = dist.reshape(stop - start, kk), idx.reshape(stop - start, kk)
        valid = np.isfinite(dist)  # (C, k); missing neighbours have inf distance and idx == n
        count = valid.sum(1)
        nbrs = points[np.where(valid, idx, 0)]  # (C, k, 3)
        w = valid[..., None].astype(np.float64)
        mean = (nbrs * w).sum(1) / np.maximum(count, 1)[:, None]
        centred = (nbrs - mean[:, None]) * w
        cov = np.einsum("cki,ckj->cij", centred, centred)  # (C, 3, 3)
        _, vecs = np.linalg.eigh(cov)
        normals[start:stop] = vecs[:, :, 0]  # eigh sorts eigenvalues ascending
        few = count < 3
        normals[start:stop][few] = to_view[start:stop][few]

    flip = (normals * to_view).sum(1) < 0
    normals[flip] *= -1
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    # a point sitting exactly on the viewpoint has no direction: fall back to +z
    normals = np.where(length > 1e-12, normals / np.maximum(length, 1e-12), np.array([0.0, 0.0, 1.0]))
    return normals.astype(np.float32)
