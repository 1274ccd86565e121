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
from pointworld.types import RobotFlows, check_array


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


@dataclass(frozen=True)
class CandidateFlows:
    """Robot flows of K candidates over frames start..stop as batched tensors.

    positions / normals: (K, T, R, 3) float32; openness: (K, T) float32; gripper_index: (R,) int64.
    """

    positions: torch.Tensor
    normals: torch.Tensor
    openness: torch.Tensor
    gripper_index: torch.Tensor

    def to_robot_flows(self) -> list[RobotFlows]:
        """The K candidates as pointworld.types.RobotFlows (what WorldModel.predict takes)."""
        pos, nrm, opn = self.positions.numpy(), self.normals.numpy(), self.openness.numpy()
        gi = self.gripper_index.numpy()
        return [
            RobotFlows(positions=pos[k], normals=nrm[k], gripper_openness=opn[k][:, None], gripper_index=gi)
            for k in range(pos.shape[0])
        ]


def robot_flows_for(
    candidates: Candidates, start: int = 0, stop: int | None = None, num_points: int | None = None
) -> CandidateFlows:
    """Gripper surface points of every candidate over frames start..stop (inclusive) by FK of the free_2f85
    embodiment: positions/normals (K, T, R, 3) with T = stop - start + 1.

    The gripper's shape depends on its openness only, so FK runs once per distinct openness value with the
    mount at the identity (one batched call), and the K x T mount poses are then applied to the mount-frame
    points; with the usual fixed openness per task that is one FK evaluation for the whole batch.
    """
    from pointworld.robots.embodiments import DEFAULT_ROBOT_POINTS, get_embodiment
    from pointworld.robots.gripper_table import finger_qpos

    stop = candidates.num_steps if stop is None else stop
    win = candidates.window(start, stop)
    emb = get_embodiment("free_2f85")
    sample = emb.surface(DEFAULT_ROBOT_POINTS if num_points is None else num_points)
    K, T = win.poses.shape[:2]
    opn = np.clip(win.openness, 0.0, 1.0)
    levels, which = np.unique(opn.reshape(-1), return_inverse=True)  # (U,), (K * T,)
    identity = np.tile([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0], (len(levels), 1))  # mount at the origin
    qpos = torch.as_tensor(np.concatenate([identity, finger_qpos(levels)], axis=-1))  # (U, 13)
    link = emb.link_poses(qpos)[:, torch.as_tensor(sample.body)]  # (U, R, 4, 4) mount-frame link poses
    pts = torch.as_tensor(sample.points, dtype=torch.float64)
    nrm = torch.as_tensor(sample.normals, dtype=torch.float64)
    local_p = torch.einsum("urij,rj->uri", link[..., :3, :3], pts) + link[..., :3, 3]  # (U, R, 3)
    local_n = torch.einsum("urij,rj->uri", link[..., :3, :3], nrm)
    idx = torch.as_tensor(which).view(K, T)
    mount = torch.as_tensor(tcp_to_mount(win.poses), dtype=torch.float64)  # (K, T, 4, 4)
    rot, trans = mount[..., :3, :3], mount[..., :3, 3]
    positions = torch.einsum("ktij,ktrj->ktri", rot, local_p[idx]) + trans[:, :, None]  # (K, T, R, 3)
    normals = torch.einsum("ktij,ktrj->ktri", rot, local_n[idx])
    normals = normals / normals.norm(dim=-1, keepdim=True)
    return CandidateFlows(
        positions=positions.float(),
        normals=normals.float(),
        openness=torch.as_tensor(opn, dtype=torch.float32),
        gripper_index=torch.as_tensor(emb.gripper_index(sample)),
    )
