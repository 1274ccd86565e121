"""Candidate gripper motions: the one action type the planner, dynamics, costs and executor share.

A candidate is a gripper TCP (grasp-centre) pose trajectory plus gripper openness over L steps of
0.1 s; frame 0 is the current state. The learned dynamics sees a candidate as robot flows, i.e. the
gripper surface points carried by forward kinematics of the free-floating 2F-85 (robot points are
gripper-only, as in training, so FK of the TCP pose gives the same points as FK of the whole arm).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from pointworld.robots.assets import GRIPPER_TCP_OFFSET
from pointworld.types import check_array


@dataclass(frozen=True)
class Candidates:
    """K candidate gripper motions over L steps of 0.1 s (frames 0..L, frame 0 = the current state).

    poses: (K, L+1, 4, 4) float64 world poses T_world_tcp of the gripper TCP (grasp centre);
    openness: (K, L+1) float in [0, 1], 1 = fully open (the embodiments' openness convention).
    """

    poses: np.ndarray
    openness: np.ndarray

    def __post_init__(self) -> None:
        check_array("candidates.poses", self.poses, (None, None, 4, 4))
        K, T = self.poses.shape[:2]
        if K == 0:
            raise ValueError("candidates.poses: no candidates (K = 0)")
        if T < 2:
            raise ValueError(f"candidates.poses: need at least 2 frames (L >= 1), got {T}")
        check_array("candidates.openness", self.openness, (K, T))
        if (self.openness < -1e-6).any() or (self.openness > 1 + 1e-6).any():
            raise ValueError("candidates.openness: openness must lie in [0, 1] (1 = fully open)")

    @property
    def num_candidates(self) -> int:
        return int(self.poses.shape[0])

    @property
    def num_steps(self) -> int:
        """L, the number of 0.1 s steps after the current frame."""
        return int(self.poses.shape[1] - 1)

    def select(self, index: np.ndarray | slice | int) -> Candidates:
        """The candidates at `index` (kept as a K' batch, also for an int)."""
        if isinstance(index, (int, np.integer)):
            index = slice(int(index), int(index) + 1)
        return Candidates(poses=self.poses[index], openness=self.openness[index])

    def window(self, start: int, stop: int) -> Candidates:
        """Frames start..stop inclusive of both ends: (K, stop - start + 1, ...)."""
        if not 0 <= start < stop <= self.num_steps:
            raise ValueError(f"window: need 0 <= start < stop <= L = {self.num_steps}, got {start}..{stop}")
        return Candidates(poses=self.poses[:, start : stop + 1], openness=self.openness[:, start : stop + 1])


# ------------------------------------------------------------------------------------------------
# robot flows of candidates (batched FK of the free-floating 2F-85)


def tcp_to_mount(poses_tcp: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
    """T_world_tcp (..., 4, 4) -> T_world_mount of the 2F-85 root body `robotiq_85_adapter_link`
    (the TCP sits GRIPPER_TCP_OFFSET along the mount's +z, same orientation)."""
    out = poses_tcp.clone() if isinstance(poses_tcp, torch.Tensor) else np.array(poses_tcp, copy=True)
    out[..., :3, 3] = poses_tcp[..., :3, 3] - GRIPPER_TCP_OFFSET * poses_tcp[..., :3, 2]
    return out


def _matrix_to_quat_wxyz(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotations -> (..., 4) unit quaternions [w, x, y, z] (Shepperd's branch by largest term)."""
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    trace = m00 + m11 + m22
    cands = torch.stack(
        [
            torch.stack([1 + trace, R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1),
            torch.stack([R[..., 2, 1] - R[..., 1, 2], 1 + m00 - m11 - m22, R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0]], -1),
            torch.stack([R[..., 0, 2] - R[..., 2, 0], R[..., 0, 1] + R[..., 1, 0], 1 - m00 + m11 - m22, R[..., 1, 2] + R[..., 2, 1]], -1),
            torch.stack([R[..., 1, 0] - R[..., 0, 1], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1], 1 - m00 - m11 + m22], -1),
        ],
        dim=-2,
    )  # (..., 4, 4): row b is 4 q_b q (up to scale) for the branch with the largest diagonal term
    diag = torch.stack([trace, m00, m11, m22], -1)  # (..., 4)
    best = diag.argmax(-1, keepdim=True)
    q = torch.take_along_dim(cands, best[..., None].expand(*best.shape, 4), dim=-2).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


@dataclass(frozen=True)
class CandidateFlows:
    """Robot flows of K candidates over frames start..stop as batched tensors.

    positions / normals: (K, T, R, 3) float32; openness: (K, T) float32; gripper_index: (R,) int64.
    """

    positions: torch.Tensor
    normals: torch.Tensor
    openness: torch.Tensor
    gripper_index: torch.Tensor

    def to_robot_flows(self) -> list:
        """The K candidates as pointworld.types.RobotFlows (what WorldModel.predict takes)."""
        from pointworld.types import RobotFlows

        pos, nrm, opn = self.positions.numpy(), self.normals.numpy(), self.openness.numpy()
        gi = self.gripper_index.numpy()
        return [
            RobotFlows(positions=pos[k], normals=nrm[k], gripper_openness=opn[k][:, None], gripper_index=gi)
            for k in range(pos.shape[0])
        ]


def robot_flows_for(
    candidates: Candidates, start: int = 0, stop: int | None = None, num_points: int | None = None
) -> CandidateFlows:
    """Gripper surface points of every candidate over frames start..stop (inclusive), by one batched FK
    call of the free_2f85 embodiment: positions/normals (K, T, R, 3) with T = stop - start + 1."""
    from pointworld.robots.embodiments import DEFAULT_ROBOT_POINTS, get_embodiment
    from pointworld.robots.gripper_table import finger_qpos

    stop = candidates.num_steps if stop is None else stop
    win = candidates.window(start, stop)
    emb = get_embodiment("free_2f85")
    sample = emb.surface(DEFAULT_ROBOT_POINTS if num_points is None else num_points)
    K, T = win.poses.shape[:2]
    mount = torch.as_tensor(tcp_to_mount(win.poses), dtype=torch.float64)  # (K, T, 4, 4)
    quat = _matrix_to_quat_wxyz(mount[..., :3, :3])  # (K, T, 4)
    opn = np.clip(win.openness, 0.0, 1.0)
    fingers = torch.as_tensor(finger_qpos(opn.reshape(-1)), dtype=torch.float64).view(K, T, -1)
    qpos = torch.cat([mount[..., :3, 3], quat, fingers], dim=-1)  # (K, T, 13)
    link = emb.link_poses(qpos)  # (K, T, nbody, 4, 4)
    per_point = link[:, :, torch.as_tensor(sample.body)]  # (K, T, R, 4, 4)
    rot, trans = per_point[..., :3, :3], per_point[..., :3, 3]
    pts = torch.as_tensor(sample.points, dtype=torch.float64)
    nrm = torch.as_tensor(sample.normals, dtype=torch.float64)
    positions = torch.einsum("ktrij,rj->ktri", rot, pts) + trans  # (K, T, R, 3)
    normals = torch.einsum("ktrij,rj->ktri", rot, nrm)
    normals = normals / normals.norm(dim=-1, keepdim=True)
    return CandidateFlows(
        positions=positions.float(),
        normals=normals.float(),
        openness=torch.as_tensor(opn, dtype=torch.float32),
        gripper_index=torch.as_tensor(emb.gripper_index(sample)),
    )
