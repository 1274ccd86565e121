"""Exact ground-truth point flows from simulation, in factorized form (supplementary A.6.3).

At the clip start every back-projected pixel is assigned to what it shows:
- a body (rigid object, articulated part, or static scene such as the table): the point is stored in
  that body's local frame and follows the body's recorded pose, x_t = R_t p_local + o_t;
- a flex (cloth, soft body): the point is stored as barycentric weights on the nearest surface
  triangle's three vertices plus a signed offset along the triangle normal (the flex's rendered
  thickness), x_t = sum_k w_k v_k(t) + offset * n(t).
Recording only body poses and flex vertices for the T frames is enough to rebuild every trajectory.
Visibility per frame comes from a depth test against that frame's rendered depth.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from pointworld.geometry.cameras import in_image, nearest_pixel, project_points
from pointworld.types import CameraIntrinsics

OBJ_GEOM = int(mujoco.mjtObj.mjOBJ_GEOM)
OBJ_FLEX = int(mujoco.mjtObj.mjOBJ_FLEX)


@dataclass
class PointAssignment:
    """Factorized points of one camera. Nc points.

    body: (Nc,) int64 body id, -1 for flex points; local: (Nc, 3) float64 body-frame coordinates
    (rows of flex points unused); flex_verts: (Nc, 3) int64 global flex vertex ids (-1 for body points);
    flex_weights: (Nc, 3) float64 barycentric weights (sum 1); flex_offset: (Nc,) float64 metres along
    the triangle normal.
    """

    body: np.ndarray
    local: np.ndarray
    flex_verts: np.ndarray
    flex_weights: np.ndarray
    flex_offset: np.ndarray

    @property
    def is_flex(self) -> np.ndarray:
        return self.body < 0

    def __len__(self) -> int:
        return int(self.body.shape[0])


def flex_surface_triangles(model: mujoco.MjModel, flex_id: int) -> np.ndarray:
    """(M, 3) int64 global vertex ids of a flex's surface triangles.

    2D flexes: their elements. 3D flexes: tetrahedron faces that belong to exactly one element.
    """
    dim = int(model.flex_dim[flex_id])
    n = int(model.flex_elemnum[flex_id])
    adr = int(model.flex_elemdataadr[flex_id])
    elems = model.flex_elem[adr : adr + n * (dim + 1)].reshape(n, dim + 1).astype(np.int64)  # (n, dim+1)
    elems = elems + int(model.flex_vertadr[flex_id])
    if dim == 2:
        return elems
    if dim != 3:
        raise ValueError(f"flex {flex_id}: dim {dim} flexes have no surface to render")
    faces = np.concatenate([elems[:, [0, 1, 2]], elems[:, [0, 1, 3]], elems[:, [0, 2, 3]], elems[:, [1, 2, 3]]])
    key = np.sort(faces, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return faces[counts[inverse.reshape(-1)] == 1]


def _barycentric(points: np.ndarray, tri: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points (N, 3) against triangles (M, 3, 3): clamped barycentric weights (N, M, 3), signed plane
    offsets (N, M) and distances (N, M) from each point to its reconstruction."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]  # (M, 3)
    e0, e1 = b - a, c - a
    n = np.cross(e0, e1)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    d = points[:, None, :] - a[None]  # (N, M, 3)
    offset = np.einsum("nmk,mk->nm", d, n)
    proj = d - offset[..., None] * n[None]  # in-plane part
    d00, d01, d11 = (e0 * e0).sum(1), (e0 * e1).sum(1), (e1 * e1).sum(1)
    d20, d21 = np.einsum("nmk,mk->nm", proj, e0), np.einsum("nmk,mk->nm", proj, e1)
    den = np.maximum(d00 * d11 - d01 * d01, 1e-18)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    bary = np.stack([1 - v - w, v, w], -1)  # (N, M, 3)
    # Points off the triangle snap to its boundary (approximately): clip and renormalise.
    bary = np.clip(bary, 0.0, None)
    bary /= np.maximum(bary.sum(-1, keepdims=True), 1e-12)
    recon = np.einsum("nmk,mkj->nmj", bary, tri) + offset[..., None] * n[None]
    return bary, offset, np.linalg.norm(recon - points[:, None, :], axis=-1)


def assign_flex_points(points: np.ndarray, triangles: np.ndarray, vert_pos: np.ndarray, chunk: int = 2048):
    """Nearest surface triangle of each point.

    points: (N, 3); triangles: (M, 3) global vertex ids; vert_pos: (V, 3) all flex vertices at t = 0.
    Returns vertex ids (N, 3), weights (N, 3), normal offsets (N,).
    """
    tri = vert_pos[triangles]  # (M, 3, 3)
    ids = np.empty((len(points), 3), dtype=np.int64)
    weights = np.empty((len(points), 3))
    offsets = np.empty(len(points))
    for s in range(0, len(points), chunk):
        p = points[s : s + chunk]
        bary, off, dist = _barycentric(p, tri)
        best = dist.argmin(1)
        rows = np.arange(len(p))
        ids[s : s + chunk] = triangles[best]
        weights[s : s + chunk] = bary[rows, best]
        offsets[s : s + chunk] = off[rows, best]
    return ids, weights, offsets


def assign_points(
    points: np.ndarray,
    obj_type: np.ndarray,
    obj_id: np.ndarray,
    model: mujoco.MjModel,
    body_pos: np.ndarray,
    body_mat: np.ndarray,
    flex_vert: np.ndarray,
) -> PointAssignment:
    """Factorize t = 0 points by what they show.

    points: (N, 3) world; obj_type / obj_id: (N,) int segmentation (only mjOBJ_GEOM and mjOBJ_FLEX
    allowed); body_pos (nbody, 3), body_mat (nbody, 3, 3): body poses at t = 0; flex_vert: (V, 3).
    """
    n = len(points)
    body = np.full(n, -1, dtype=np.int64)
    local = np.zeros((n, 3))
    is_geom = obj_type == OBJ_GEOM
    if not np.all(is_geom | (obj_type == OBJ_FLEX)):
        raise ValueError("obj_type: points must show a geom or a flex")
    body[is_geom] = model.geom_bodyid[obj_id[is_geom]]
    b = body[is_geom]
    # local = Rᵀ (p - o), row-wise
    local[is_geom] = np.einsum("nji,nj->ni", body_mat[b], points[is_geom] - body_pos[b])
    verts = np.full((n, 3), -1, dtype=np.int64)
    weights = np.zeros((n, 3))
    offset = np.zeros(n)
    for f in np.unique(obj_id[~is_geom]):
        sel = (~is_geom) & (obj_id == f)
        ids, w, off = assign_flex_points(points[sel], flex_surface_triangles(model, int(f)), flex_vert)
        verts[sel], weights[sel], offset[sel] = ids, w, off
    return PointAssignment(body, local, verts, weights, offset)


def rebuild_trajectories(
    assign: PointAssignment, body_pos: np.ndarray, body_mat: np.ndarray, flex_vert: np.ndarray
) -> np.ndarray:
    """World trajectories (T, Nc, 3) float64 from the factorized points and the recorded states.

    body_pos: (T, nbody, 3); body_mat: (T, nbody, 3, 3); flex_vert: (T, V, 3) (V may be 0).
    """
    T = body_pos.shape[0]
    out = np.zeros((T, len(assign), 3))
    rb = ~assign.is_flex
    b = assign.body[rb]
    out[:, rb] = np.einsum("tnij,nj->tni", body_mat[:, b], assign.local[rb]) + body_pos[:, b]
    fl = assign.is_flex
    if fl.any():
        tri = flex_vert[:, assign.flex_verts[fl]]  # (T, Nf, 3, 3)
        normal = np.cross(tri[:, :, 1] - tri[:, :, 0], tri[:, :, 2] - tri[:, :, 0])
        normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-12)
        out[:, fl] = np.einsum("nk,tnkj->tnj", assign.flex_weights[fl], tri) + assign.flex_offset[fl, None] * normal
    return out


def depth_visibility(
    points: np.ndarray, depth: np.ndarray, intrinsics: CameraIntrinsics, T_world_cam: np.ndarray,
    tol: float = 0.005, rel_tol: float = 0.01,
) -> np.ndarray:
    """(N,) bool: the point projects into the image and is not behind the surface rendered at its pixel.

    points: (N, 3) world; depth: (H, W) rendered depth of the same frame (0 = nothing). A point counts as
    visible when its camera depth z <= depth[nearest pixel] + tol + rel_tol * z; the relative part absorbs
    the depth change across half a pixel on steep surfaces (points of static surfaces sit exactly on
    pixel centres, moving ones anywhere inside their pixel).
    """
    uv, z = project_points(points, intrinsics, T_world_cam)
    inside = in_image(uv, z, intrinsics)
    col, row = nearest_pixel(uv, intrinsics)
    d = depth[row, col]
    return inside & (d > 0) & (z <= d + tol + rel_tol * z)


def depth_image_normals(points: np.ndarray, valid: np.ndarray, seg: np.ndarray, camera_center: np.ndarray,
                        max_jump: float = 0.05) -> np.ndarray:
    """Per-pixel unit normals (H, W, 3) float32 from a back-projected depth image.

    points: (H, W, 3) world positions; valid: (H, W) bool; seg: (H, W) int id per pixel (differences are
    taken only between pixels of the same id closer than `max_jump` times their distance to the camera).
    Normals face the camera;
    pixels without usable neighbours get the direction towards the camera.
    """

    limit = max_jump * np.linalg.norm(points - camera_center, axis=-1)  # (H, W)

    def diff(axis: int) -> tuple[np.ndarray, np.ndarray]:
        fwd = np.roll(points, -1, axis) - points
        bwd = points - np.roll(points, 1, axis)
        ok_f = valid & np.roll(valid, -1, axis) & (np.roll(seg, -1, axis) == seg)
        ok_b = valid & np.roll(valid, 1, axis) & (np.roll(seg, 1, axis) == seg)
        ok_f &= np.linalg.norm(fwd, axis=-1) < limit
        ok_b &= np.linalg.norm(bwd, axis=-1) < limit
        # np.roll wraps around the image border: those neighbours are not neighbours.
        idx = np.arange(valid.shape[axis])
        shape = [1, 1]
        shape[axis] = -1
        ok_f &= (idx < valid.shape[axis] - 1).reshape(shape)
        ok_b &= (idx > 0).reshape(shape)
        # Prefer the shorter (smoother) side.
        use_f = ok_f & (~ok_b | (np.linalg.norm(fwd, axis=-1) <= np.linalg.norm(bwd, axis=-1)))
        out = np.where(use_f[..., None], fwd, np.where(ok_b[..., None], bwd, 0.0))
        return out, (ok_f | ok_b)

    du, ok_u = diff(1)
    dv, ok_v = diff(0)
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    to_cam = camera_center - points
    to_cam /= np.maximum(np.linalg.norm(to_cam, axis=-1, keepdims=True), 1e-12)
    good = (ok_u & ok_v)[..., None] & (norm > 1e-12)
    n = np.where(good, n / np.maximum(norm, 1e-12), to_cam)
    flip = (n * to_cam).sum(-1, keepdims=True) < 0
    return np.where(flip, -n, n).astype(np.float32)
