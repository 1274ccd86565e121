"""Geometric segmentation of a scene cloud into objects, and picking points from screen gestures.

Objects are found without any learned model: the dominant plane (the table) is fitted by RANSAC and
removed with everything below it, and what is left is split into connected components of a radius
graph (two points are neighbours when closer than `radius`). Touching objects merge into one
component; that is the method's known limit (a SAM2-style 2D model would separate them).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Segmentation:
    """labels: (N,) int64, -1 for the table, anything below it and specks, else 0..K-1 by size (0 largest);
    plane: (normal (3,) unit, pointing up, offset d) with normal · x + d = 0 on the table."""

    labels: np.ndarray
    plane_normal: np.ndarray
    plane_offset: float

    @property
    def num_segments(self) -> int:
        return int(self.labels.max()) + 1 if self.labels.size else 0

    def members(self, label: int) -> np.ndarray:
        """(M,) int64 indices of the points of segment `label`."""
        return np.flatnonzero(self.labels == label)


def fit_plane(points: np.ndarray, threshold: float = 0.006, iterations: int = 256,
              rng: np.random.Generator | None = None) -> tuple[np.ndarray, float, np.ndarray]:  # fmt: skip
    """RANSAC plane of (N, 3) points: (unit normal (3,) with normal[2] >= 0, offset d, inliers (N,) bool).

    The winning plane is refined by least squares on its inliers (their principal axes).
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 3:
        raise ValueError(f"points: expected (N >= 3, 3), got {pts.shape}")
    rng = rng if rng is not None else np.random.default_rng(0)
    best_count, best = -1, None
    triples = rng.integers(0, len(pts), size=(iterations, 3))
    for i, j, k in triples:
        n = np.cross(pts[j] - pts[i], pts[k] - pts[i])
        norm = np.linalg.norm(n)
        if norm < 1e-9:
            continue
        n /= norm
        count = int((np.abs(pts @ n - n @ pts[i]) < threshold).sum())
        if count > best_count:
            best_count, best = count, (n, -float(n @ pts[i]))
    if best is None:
        raise ValueError("points: degenerate cloud (all points on a line); no plane to fit")
    n, d = best
    inliers = np.abs(pts @ n + d) < threshold
    centre = pts[inliers].mean(axis=0)
    _, _, vt = np.linalg.svd(pts[inliers] - centre, full_matrices=False)
    n = vt[-1] / np.linalg.norm(vt[-1])
    if n[2] < 0:
        n = -n
    d = -float(n @ centre)
    return n, d, np.abs(pts @ n + d) < threshold


def connected_components(points: np.ndarray, radius: float) -> np.ndarray:
    """(N,) int64 component id of each point in the graph joining points closer than `radius`."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components as components
    from scipy.spatial import cKDTree

    n = len(points)
    pairs = cKDTree(points).query_pairs(radius, output_type="ndarray")  # (E, 2)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, labels = components(graph, directed=False)
    return labels.astype(np.int64)


def segment_objects(points: np.ndarray, plane_threshold: float = 0.008, radius: float = 0.018,
                    min_points: int = 15, rng: np.random.Generator | None = None) -> Segmentation:  # fmt: skip
    """Table-plane removal + connected components of (N, 3) world points (see the module docstring).

    plane_threshold: points within this distance of the plane (or below it) are table; radius: the
    neighbour distance (a little more than the cloud's voxel size); min_points: smaller components are specks.
    """
    pts = np.asarray(points, dtype=np.float64)
    normal, offset, _ = fit_plane(pts, plane_threshold, rng=rng)
    above = pts @ normal + offset > plane_threshold
    labels = np.full(len(pts), -1, dtype=np.int64)
    idx = np.flatnonzero(above)
    if len(idx):
        comp = connected_components(pts[idx], radius)
        sizes = np.bincount(comp)
        big = np.flatnonzero(sizes >= min_points)
        big = big[np.argsort(-sizes[big], kind="stable")]  # largest first
        remap = np.full(len(sizes), -1, dtype=np.int64)
        remap[big] = np.arange(len(big))
        labels[idx] = remap[comp]
    return Segmentation(labels, normal, offset)


def pick_on_ray(points: np.ndarray, origin, direction, max_distance: float = 0.01,
                candidates: np.ndarray | None = None) -> int | None:  # fmt: skip
    """Index of the point a click ray hits first: among points within `max_distance` of the ray (in front of
    its origin), the nearest to the origin; None when the ray passes no point. candidates: restrict to these."""
    o = np.asarray(origin, dtype=np.float64)
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    idx = np.arange(len(points)) if candidates is None else np.asarray(candidates)
    rel = points[idx].astype(np.float64) - o  # (M, 3)
    along = rel @ d
    perp = np.linalg.norm(rel - along[:, None] * d, axis=1)
    hit = (perp < max_distance) & (along > 0)
    if not hit.any():
        return None
    return int(idx[np.flatnonzero(hit)[np.argmin(along[hit])]])


def project_to_screen(points: np.ndarray, wxyz, position, fov: float, aspect: float) -> tuple[np.ndarray, np.ndarray]:
    """Screen coordinates (N, 2) in [0, 1] (OpenCV: x right, y down) of world points seen by a viser client camera
    (wxyz, position: camera-to-world pose, OpenCV axes; fov vertical), and (N,) bool in front of the camera."""
    import viser.transforms as vtf

    R = vtf.SO3(np.asarray(wxyz, dtype=np.float64)).as_matrix()
    cam = (np.asarray(points, dtype=np.float64) - np.asarray(position, dtype=np.float64)) @ R  # (N, 3) camera frame
    z = cam[:, 2]
    front = z > 1e-6
    f = 0.5 / np.tan(fov / 2)  # focal length in units of the screen height
    safe = np.where(front, z, 1.0)
    u = 0.5 + f * cam[:, 0] / safe / aspect
    v = 0.5 + f * cam[:, 1] / safe
    return np.stack([u, v], axis=1), front


def points_in_rect(points: np.ndarray, wxyz, position, fov: float, aspect: float, rect_min, rect_max) -> np.ndarray:
    """(N,) bool: points whose projection lies in the screen rectangle [rect_min, rect_max] (both (2,) in [0, 1])."""
    uv, front = project_to_screen(points, wxyz, position, fov, aspect)
    lo, hi = np.minimum(rect_min, rect_max), np.maximum(rect_min, rect_max)
    return front & np.all((uv >= lo) & (uv <= hi), axis=1)
