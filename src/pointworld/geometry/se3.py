"""Rigid transforms (SE(3)) and rotations, in numpy and torch.

Conventions: 4x4 homogeneous matrices, `T_a_b` maps points from frame b into frame a; quaternions
are (w, x, y, z), scalar first, and need not be normalised on input (they are normalised here).
Every function accepts leading batch dimensions `...` unless it says otherwise.
"""

from __future__ import annotations

import math

import numpy as np
import torch

# ----------------------------------------------------------------------------------------------
# numpy


def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """R (..., 3, 3), t (..., 3) -> (..., 4, 4) float64 homogeneous transform [R t; 0 1]."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if R.shape[-2:] != (3, 3) or t.shape[-1] != 3:
        raise ValueError(
            f"make_transform: expected R (..., 3, 3) and t (..., 3), got {R.shape} and {t.shape}"
        )
    batch = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(batch + (4, 4), dtype=np.float64)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """(..., 4, 4) rigid transform -> its inverse [Rᵀ, -Rᵀ t; 0 1] (exact for rigid T, no general inverse)."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return make_transform(Rt, -np.einsum("...ij,...j->...i", Rt, t))


def apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) transform to points (..., 3) -> (..., 3), keeping the points' float dtype."""
    points = np.asarray(points)
    out = points.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    return out.astype(points.dtype if points.dtype.kind == "f" else np.float64)


def rotate(T_or_R: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """Rotate direction vectors (..., 3) by the rotation block of a (4, 4) or (3, 3) matrix."""
    vectors = np.asarray(vectors)
    R = np.asarray(T_or_R, dtype=np.float64)[:3, :3]
    out = vectors.astype(np.float64) @ R.T
    return out.astype(vectors.dtype if vectors.dtype.kind == "f" else np.float64)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Quaternion (..., 4) wxyz -> rotation matrix (..., 3, 3) float64. Normalises q first."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1] != 4:
        raise ValueError(f"quat_to_matrix: expected (..., 4) wxyz quaternions, got {q.shape}")
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if (norm < 1e-12).any():
        raise ValueError("quat_to_matrix: zero-length quaternion")
    w, x, y, z = np.moveaxis(q / norm, -1, 0)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def quat_z_axis(q) -> np.ndarray:
    """(3,) float64 third column of the rotation of one wxyz quaternion: the same bits as
    quat_to_matrix(q)[:, 2], in scalar arithmetic, ~17x faster for the simulator's per-step gripper targets
    (where quat_to_matrix took 2.8 s of a 20 s one-process generation of 12 clips)."""
    w, x, y, z = (float(v) for v in q)
    norm = math.sqrt(w * w + x * x + y * y + z * z)  # summed in numpy's order, so the same rounding
    if norm < 1e-12:
        raise ValueError("quat_z_axis: zero-length quaternion")
    w, x, y, z = w / norm, x / norm, y / norm, z / norm
    return np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrix (..., 3, 3) -> unit quaternion (..., 4) wxyz with w >= 0.

    Uses the largest of the four diagonal combinations as pivot (Shepperd's method) so it stays
    accurate near 180-degree rotations.
    """
    R = np.asarray(R, dtype=np.float64)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"matrix_to_quat: expected (..., 3, 3), got {R.shape}")
    batch = R.shape[:-2]
    m = R.reshape(-1, 3, 3)  # (M, 3, 3)
    m00, m11, m22 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    # 4 q_k^2 for k = w, x, y, z
    cand = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    pivot = np.argmax(cand, axis=-1)
    s = 2.0 * np.sqrt(np.maximum(cand[np.arange(len(m)), pivot], 1e-300))  # 4 |q_pivot|
    q = np.empty((len(m), 4))
    d21, d02, d10 = m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]
    s21, s02, s10 = m[:, 2, 1] + m[:, 1, 2], m[:, 0, 2] + m[:, 2, 0], m[:, 1, 0] + m[:, 0, 1]
    by_pivot = [
        np.stack([s / 4, d21 / s, d02 / s, d10 / s], -1),
        np.stack([d21 / s, s / 4, s10 / s, s02 / s], -1),
        np.stack([d02 / s, s10 / s, s / 4, s21 / s], -1),
        np.stack([d10 / s, s02 / s, s21 / s, s / 4], -1),
    ]
    for k in range(4):
        sel = pivot == k
        q[sel] = by_pivot[k][sel]
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q.reshape(batch + (4,))


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b of wxyz quaternions (..., 4): the rotation b followed by a."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def rotation_z(angle: float | np.ndarray) -> np.ndarray:
    """Rotation about the z axis (yaw) by `angle` radians: scalar -> (3, 3), (...,) -> (..., 3, 3)."""
    a = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    zero, one = np.zeros_like(a), np.ones_like(a)
    return np.stack(
        [np.stack([c, -s, zero], -1), np.stack([s, c, zero], -1), np.stack([zero, zero, one], -1)], -2
    )


def axis_angle_to_matrix(axis: np.ndarray, angle: float | np.ndarray) -> np.ndarray:
    """Rodrigues: unit axis (..., 3) and angle (...) radians -> (..., 3, 3). The axis is normalised."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    a = np.asarray(angle, dtype=np.float64)[..., None, None]
    x, y, z = np.moveaxis(axis, -1, 0)
    zero = np.zeros_like(x)
    K = np.stack([np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1), np.stack([-y, x, zero], -1)], -2)
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * (K @ K)


# ----------------------------------------------------------------------------------------------
# torch (same maths; used by forward kinematics and the model's 2D encoder)


def make_transform_torch(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """R (..., 3, 3), t (..., 3) -> (..., 4, 4); differentiable, dtype/device of R."""
    batch = torch.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    top = torch.cat([R.expand(batch + (3, 3)), t.expand(batch + (3,)).unsqueeze(-1)], dim=-1)  # (..., 3, 4)
    bottom = torch.zeros(batch + (1, 4), dtype=R.dtype, device=R.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def invert_torch(T: torch.Tensor) -> torch.Tensor:
    """(..., 4, 4) rigid transform -> inverse, differentiable."""
    Rt = T[..., :3, :3].transpose(-1, -2)
    t = -(Rt @ T[..., :3, 3:4]).squeeze(-1)
    return make_transform_torch(Rt, t)


def apply_torch(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """T (..., 4, 4) applied to points (..., N, 3) -> (..., N, 3) (batch dims broadcast)."""
    return points @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]


def quat_to_matrix_torch(q: torch.Tensor) -> torch.Tensor:
    """Quaternion (..., 4) wxyz -> (..., 3, 3), differentiable. Normalises q first."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    rows = [
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ]
    return torch.stack(rows, -2)


def axis_angle_to_matrix_torch(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues in torch: axis (..., 3) (normalised here), angle (...) -> (..., 3, 3), differentiable."""
    axis = axis / axis.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    axis, angle = torch.broadcast_tensors(axis, angle.unsqueeze(-1))
    angle = angle[..., :1].unsqueeze(-1)  # (..., 1, 1)
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack(
        [torch.stack([zero, -z, y], -1), torch.stack([z, zero, -x], -1), torch.stack([-y, x, zero], -1)], -2
    )
    eye = torch.eye(3, dtype=axis.dtype, device=axis.device)
    return eye + torch.sin(angle) * K + (1 - torch.cos(angle)) * (K @ K)


def rotation_z_torch(angle: torch.Tensor) -> torch.Tensor:
    """Yaw rotation: angle (...) -> (..., 3, 3)."""
    c, s = torch.cos(angle), torch.sin(angle)
    zero, one = torch.zeros_like(angle), torch.ones_like(angle)
    return torch.stack(
        [torch.stack([c, -s, zero], -1), torch.stack([s, c, zero], -1), torch.stack([zero, zero, one], -1)],
        -2,
    )
