"""Inverse kinematics of the Panda + 2F-85 TCP: batched damped least squares on the project's FK, in torch.

Why our own DLS rather than `mink`: the planner needs IK residuals for K x L poses per MPPI iteration
(K = 256 candidates, L = 30 steps) and the executor needs one warm-started solve per 20 Hz tick. A batched
DLS over all K candidates at once, warm-started along each candidate's path, does both with one code path
and no extra dependency; mink solves one configuration per call (a QP per step), which would be a Python
loop over K.

The chain is read from the `droid_panda_2f85` embodiment's KinematicTree (the same FK that builds robot
flows) and checked: every Panda joint is a hinge about its body's z axis through the body origin, so FK of
the base -> TCP chain is seven fixed transforms interleaved with z rotations, plus the fixed flange ->
TCP transform (right_hand -> 2F-85 mount -> GRIPPER_TCP_OFFSET along the mount's +z). Poses are world poses;
the solver maps them into the arm base frame with the base pose it was built with.

Residual (what 'reachable' means): after solving, `position_error` (m) is the TCP distance to the target
and `rotation_error` (rad) the angle of R_target R_tcpᵀ; `residual = position_error + ROTATION_WEIGHT *
rotation_error` in metres, 0 for a reached pose. A target counts as reached when position_error <= 1 mm and
rotation_error <= 0.01 rad.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from pointworld.robots import assets

ROTATION_WEIGHT = 0.1
"""Metres of residual per radian of orientation error (also the weight of orientation rows in DLS)."""
DAMPING = 0.02
"""DLS damping λ (metres): dq = Jᵀ (J Jᵀ + λ² I)⁻¹ e; keeps steps bounded near singularities."""
MAX_STEP = 0.3
"""Largest joint change (rad, max norm) per DLS iteration."""
LIMIT_MARGIN = 0.02
"""Solutions stay this far (rad) inside the joint limits."""
REACHED_POSITION = 1e-3
REACHED_ROTATION = 1e-2


@dataclass(frozen=True)
class IKResult:
    """Solutions for a batch of targets (leading dims `...`).

    q: (..., 7) float64 arm joints; position_error: (...,) metres; rotation_error: (...,) radians;
    residual: (...,) position_error + ROTATION_WEIGHT * rotation_error (metres).
    """

    q: np.ndarray
    position_error: np.ndarray
    rotation_error: np.ndarray
    residual: np.ndarray

    @property
    def reached(self) -> np.ndarray:
        """(...,) bool: within 1 mm and 0.01 rad of the target."""
        return (self.position_error <= REACHED_POSITION) & (self.rotation_error <= REACHED_ROTATION)


def _rot_z(q: torch.Tensor) -> torch.Tensor:
    """(...,) angles -> (..., 4, 4) rotations about z."""
    c, s = torch.cos(q), torch.sin(q)
    out = torch.zeros(*q.shape, 4, 4, dtype=q.dtype)
    out[..., 0, 0], out[..., 0, 1], out[..., 1, 0], out[..., 1, 1] = c, -s, s, c
    out[..., 2, 2] = out[..., 3, 3] = 1.0
    return out


def _log_rotation(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotations -> (..., 3) rotation vectors (angle in [0, π])."""
    v = 0.5 * torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    s = v.norm(dim=-1)
    c = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    angle = torch.atan2(s, c)
    scale = torch.where(s > 1e-9, angle / s.clamp_min(1e-12), torch.ones_like(s))
    out = v * scale[..., None]
    # Near π the skew part vanishes: take the axis from the symmetric part instead.
    near_pi = (s < 1e-6) & (c < 0)
    if near_pi.any():
        B = 0.5 * (R[near_pi] + torch.eye(3, dtype=R.dtype))
        k = torch.argmax(torch.diagonal(B, dim1=-2, dim2=-1), dim=-1)
        axis = B[torch.arange(len(k)), k]
        axis = axis / axis.norm(dim=-1, keepdim=True)
        out[near_pi] = axis * angle[near_pi][..., None]
    return out


class PandaIK:
    """Batched DLS inverse kinematics of the TCP for an arm whose base sits at `base_pose` (4, 4) in the world."""

    def __init__(self, base_pose: np.ndarray | None = None):
        from pointworld.robots.embodiments import get_embodiment

        tree = get_embodiment("droid_panda_2f85").tree
        base = np.eye(4) if base_pose is None else np.asarray(base_pose, dtype=np.float64)
        self.base_pose = base
        self._base = torch.as_tensor(base)
        self._base_inv = torch.as_tensor(np.linalg.inv(base))
        links = [tree.body_index(f"link{i}") for i in range(1, 8)]
        rest = tree.constants(torch.float64, torch.device("cpu"))
        fixed = []
        lower, upper = [], []
        model = get_embodiment("droid_panda_2f85").model
        for b in links:
            (joint,) = tree.joints[b]
            if joint.axis != (0.0, 0.0, 1.0) or joint.pos != (0.0, 0.0, 0.0) or joint.qpos0 != 0.0:
                raise ValueError(f"panda joint {joint.name}: expected a hinge about the body z axis at its origin")
            T = torch.eye(4, dtype=torch.float64)
            T[:3, :3], T[:3, 3] = rest["body_rot"][b], rest["body_pos"][b]
            fixed.append(T)
            lo, hi = model.jnt_range[model.joint(joint.name).id]
            lower.append(lo + LIMIT_MARGIN)
            upper.append(hi - LIMIT_MARGIN)
        # Everything above link1 is fixed to the base (base -> link0 -> link1's rest offset).
        chain = torch.eye(4, dtype=torch.float64)
        b = int(tree.parent[links[0]])
        while b > 0:
            T = torch.eye(4, dtype=torch.float64)
            T[:3, :3], T[:3, 3] = rest["body_rot"][b], rest["body_pos"][b]
            chain = T @ chain
            b = int(tree.parent[b])
        fixed[0] = chain @ fixed[0]
        # link7 -> TCP: right_hand and the 2F-85 mount are fixed bodies; the TCP is 0.145 m along the mount's z.
        flange = torch.eye(4, dtype=torch.float64)
        for name in (assets.PANDA_FLANGE_BODY, assets.GRIPPER_ROOT_BODY):
            bi = tree.body_index(name)
            T = torch.eye(4, dtype=torch.float64)
            T[:3, :3], T[:3, 3] = rest["body_rot"][bi], rest["body_pos"][bi]
            flange = flange @ T
        tcp = torch.eye(4, dtype=torch.float64)
        tcp[2, 3] = assets.GRIPPER_TCP_OFFSET
        self._fixed = torch.stack(fixed)  # (7, 4, 4)
        self._tool = flange @ tcp  # (4, 4) link7 -> TCP
        self.lower = torch.tensor(lower, dtype=torch.float64)
        self.upper = torch.tensor(upper, dtype=torch.float64)

    # -- forward kinematics ---------------------------------------------------------------------

    def _chain(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """q (..., 7) -> base-frame TCP poses (..., 4, 4) and joint frames (..., 7, 4, 4)."""
        rz = _rot_z(q)  # (..., 7, 4, 4)
        T = self._fixed[0] @ rz[..., 0, :, :]
        frames = [T]
        for i in range(1, 7):
            T = T @ self._fixed[i] @ rz[..., i, :, :]
            frames.append(T)
        return T @ self._tool, torch.stack(frames, dim=-3)

    def forward(self, q: np.ndarray | torch.Tensor) -> np.ndarray:
        """Arm joints (..., 7) -> world TCP poses (..., 4, 4) float64."""
        tcp, _ = self._chain(torch.as_tensor(np.asarray(q, dtype=np.float64)))
        return (self._base @ tcp).numpy()

    def _jacobian(self, tcp: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        """(..., 6, 7) base-frame geometric Jacobian [linear; angular] of the TCP."""
        z = frames[..., :3, 2]  # (..., 7, 3) joint axes
        p = frames[..., :3, 3]  # (..., 7, 3) joint origins
        lin = torch.linalg.cross(z, tcp[..., None, :3, 3] - p, dim=-1)  # (..., 7, 3)
        return torch.cat([lin, z], dim=-1).transpose(-1, -2)

    # -- solving --------------------------------------------------------------------------------

    def _errors(self, target: torch.Tensor, tcp: torch.Tensor) -> torch.Tensor:
        """(..., 6) [position error (m); rotation vector of R_target Rᵀ (rad)] in the base frame."""
        dp = target[..., :3, 3] - tcp[..., :3, 3]
        dr = _log_rotation(target[..., :3, :3] @ tcp[..., :3, :3].transpose(-1, -2))
        return torch.cat([dp, dr], dim=-1)

    def solve(self, poses: np.ndarray, q_init: np.ndarray, iterations: int = 50) -> IKResult:
        """Solve world TCP targets `poses` (..., 4, 4) from `q_init` (..., 7) (or (7,), broadcast)."""
        poses = np.asarray(poses, dtype=np.float64)
        if poses.shape[-2:] != (4, 4) or not np.isfinite(poses).all():
            raise ValueError(f"poses: expected finite (..., 4, 4) TCP poses, got shape {poses.shape}")
        batch = poses.shape[:-2]
        q0 = np.array(np.broadcast_to(np.asarray(q_init, dtype=np.float64), (*batch, 7)))
        target = self._base_inv @ torch.as_tensor(poses)
        q = self._clamp(torch.as_tensor(q0).clone())
        q, err = self._iterate(target, q, iterations)
        pos = err[..., :3].norm(dim=-1)
        rot = err[..., 3:].norm(dim=-1)
        res = pos + ROTATION_WEIGHT * rot
        return IKResult(q.numpy(), pos.numpy(), rot.numpy(), res.numpy())

    def _clamp(self, q: torch.Tensor) -> torch.Tensor:
        return torch.maximum(torch.minimum(q, self.upper), self.lower)

    def _iterate(self, target: torch.Tensor, q: torch.Tensor, iterations: int) -> tuple[torch.Tensor, torch.Tensor]:
        """DLS iterations; returns the best q seen per target and its error (..., 6)."""
        w = torch.tensor([1.0, 1.0, 1.0, ROTATION_WEIGHT, ROTATION_WEIGHT, ROTATION_WEIGHT], dtype=torch.float64)
        eye = torch.eye(6, dtype=torch.float64) * DAMPING**2
        best_q, best_err, best_cost = q, None, None
        for it in range(iterations + 1):
            tcp, frames = self._chain(q)
            err = self._errors(target, tcp)
            cost = (err * w).norm(dim=-1)
            if best_cost is None:
                best_q, best_err, best_cost = q, err, cost
            else:
                better = cost < best_cost
                best_q = torch.where(better[..., None], q, best_q)
                best_err = torch.where(better[..., None], err, best_err)
                best_cost = torch.minimum(cost, best_cost)
            # Converged targets stop moving, so a target's solution does not depend on the rest of the batch.
            active = (err[..., :3].norm(dim=-1) >= 1e-5) | (err[..., 3:].norm(dim=-1) >= 1e-4)
            if it == iterations or not bool(active.any()):
                break
            J = self._jacobian(tcp, frames) * w[:, None]  # (..., 6, 7)
            A = J @ J.transpose(-1, -2) + eye
            dq = (J.transpose(-1, -2) @ torch.linalg.solve(A, (err * w)[..., None]))[..., 0]
            dq = dq * (MAX_STEP / dq.abs().amax(-1, keepdim=True).clamp_min(MAX_STEP))
            q = self._clamp(q + dq * active[..., None])
        return best_q, best_err

    def solve_path(self, poses: np.ndarray, q_start: np.ndarray, iterations: int = 8) -> IKResult:
        """Solve a path of targets (..., L, 4, 4) frame by frame, each warm-started from the previous solution
        (frame 0 from `q_start` (..., 7) or (7,)); returns results of shape (..., L)."""
        poses = np.asarray(poses, dtype=np.float64)
        if poses.ndim < 3 or poses.shape[-2:] != (4, 4) or not np.isfinite(poses).all():
            raise ValueError(f"poses: expected finite (..., L, 4, 4) TCP poses, got shape {poses.shape}")
        batch, L = poses.shape[:-3], poses.shape[-3]
        target = self._base_inv @ torch.as_tensor(poses)
        q = self._clamp(torch.as_tensor(np.array(np.broadcast_to(np.asarray(q_start, dtype=np.float64), (*batch, 7)))))
        qs, errs = [], []
        for step in range(L):
            q, err = self._iterate(target[..., step, :, :], q, iterations)
            qs.append(q)
            errs.append(err)
        q_all = torch.stack(qs, dim=-2)
        err = torch.stack(errs, dim=-2)
        pos, rot = err[..., :3].norm(dim=-1), err[..., 3:].norm(dim=-1)
        return IKResult(q_all.numpy(), pos.numpy(), rot.numpy(), (pos + ROTATION_WEIGHT * rot).numpy())

    def residual(self, poses: np.ndarray, q_start: np.ndarray, iterations: int = 8) -> np.ndarray:
        """IK reachability residual of K candidate paths `poses` (K, L, 4, 4) from the current joints `q_start`
        (7,): the largest per-frame residual (metres) along each path, (K,). 0 = every pose reached."""
        poses = np.asarray(poses, dtype=np.float64)
        if poses.ndim != 4 or poses.shape[-2:] != (4, 4):
            raise ValueError(f"poses: expected (K, L, 4, 4) TCP poses, got shape {poses.shape}")
        return self.solve_path(poses, q_start, iterations).residual.max(axis=-1)
