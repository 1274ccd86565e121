"""Embodiment-agnostic kinematic tree and batched, differentiable forward kinematics in torch.

The tree is read from a compiled `mujoco.MjModel` (so any MJCF, or a URDF loaded by MuJoCo, works):
per body its parent, its rest offset (body_pos, body_quat) in the parent frame, and its joints
(hinge, slide, ball, free; none = fixed body). `KinematicTree.forward` reproduces MuJoCo's
`mj_kinematics` body frames (data.xpos / data.xmat) exactly, batched over any leading dimensions.
Mocap bodies are treated as fixed at their model offset.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np
import torch

from pointworld.geometry.se3 import axis_angle_to_matrix_torch, quat_to_matrix_torch

FREE = int(mujoco.mjtJoint.mjJNT_FREE)
BALL = int(mujoco.mjtJoint.mjJNT_BALL)
SLIDE = int(mujoco.mjtJoint.mjJNT_SLIDE)
HINGE = int(mujoco.mjtJoint.mjJNT_HINGE)
_JOINT_WIDTH = {FREE: 7, BALL: 4, SLIDE: 1, HINGE: 1}


@dataclass(frozen=True)
class Joint:
    """One joint: MuJoCo type (FREE/BALL/SLIDE/HINGE ints), qpos address, axis and anchor in the body frame,
    and the reference qpos0 for hinges and slides (angle/offset measured from it)."""

    name: str
    type: int
    qpos_adr: int
    axis: tuple[float, float, float]
    pos: tuple[float, float, float]
    qpos0: float


@dataclass(frozen=True, eq=False)
class KinematicTree:
    """Bodies in MuJoCo order (body 0 = world; parents always precede children).

    parent: (nbody,) int64, -1 for the world; body_pos: (nbody, 3) float64; body_quat: (nbody, 4) float64
    [w, x, y, z]; joints[b]: the joints of body b in order (empty = rigidly fixed to its parent);
    nq: qpos size.
    """

    body_names: tuple[str, ...]
    parent: np.ndarray
    body_pos: np.ndarray
    body_quat: np.ndarray
    joints: tuple[tuple[Joint, ...], ...]
    nq: int
    _constants: dict = field(default_factory=dict, repr=False)

    def constants(self, dtype: torch.dtype, device: torch.device) -> dict:
        """Tensors of the rest offsets and joint axes/anchors in one dtype/device, built once."""
        key = (dtype, str(device))
        if key not in self._constants:
            kw = {"dtype": dtype, "device": device}
            self._constants[key] = {
                "body_pos": torch.as_tensor(self.body_pos, **kw),
                "body_rot": quat_to_matrix_torch(torch.as_tensor(self.body_quat, **kw)),  # (nbody, 3, 3)
                "axis": {j.qpos_adr: torch.tensor(j.axis, **kw) for js in self.joints for j in js},
                "anchor": {j.qpos_adr: torch.tensor(j.pos, **kw) for js in self.joints for j in js},
            }
        return self._constants[key]

    @classmethod
    def from_model(cls, model: mujoco.MjModel) -> KinematicTree:
        joints = []
        for b in range(model.nbody):
            adr, num = int(model.body_jntadr[b]), int(model.body_jntnum[b])
            body_joints = []
            for j in range(adr, adr + num) if num > 0 else ():
                jtype = int(model.jnt_type[j])
                if jtype == FREE and int(model.body_parentid[b]) != 0:
                    raise ValueError(f"model: free joint on body {model.body(b).name!r} whose parent is not the world")
                qadr = int(model.jnt_qposadr[j])
                body_joints.append(
                    Joint(
                        name=model.joint(j).name,
                        type=jtype,
                        qpos_adr=qadr,
                        axis=tuple(float(v) for v in model.jnt_axis[j]),
                        pos=tuple(float(v) for v in model.jnt_pos[j]),
                        qpos0=float(model.qpos0[qadr]) if jtype in (HINGE, SLIDE) else 0.0,
                    )
                )
            joints.append(tuple(body_joints))
        parent = model.body_parentid.astype(np.int64).copy()
        parent[0] = -1
        return cls(
            body_names=tuple(model.body(b).name for b in range(model.nbody)),
            parent=parent,
            body_pos=model.body_pos.astype(np.float64).copy(),
            body_quat=model.body_quat.astype(np.float64).copy(),
            joints=tuple(joints),
            nq=int(model.nq),
        )

    @property
    def num_bodies(self) -> int:
        return len(self.body_names)

    def body_index(self, name: str) -> int:
        try:
            return self.body_names.index(name)
        except ValueError:
            raise ValueError(f"body: no body named {name!r}; known: {list(self.body_names)}") from None

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        """Forward kinematics. q: (..., nq) -> (..., nbody, 4, 4) world poses of every body (index 0 = world).

        Differentiable in q; computed in q's dtype and device (use float64 for exact agreement with MuJoCo).
        """
        if q.shape[-1] != self.nq:
            raise ValueError(f"q: expected last dimension nq={self.nq}, got shape {tuple(q.shape)}")
        batch = q.shape[:-1]
        kw = {"dtype": q.dtype, "device": q.device}
        const = self.constants(q.dtype, q.device)
        body_pos, body_rot = const["body_pos"], const["body_rot"]
        eye = torch.eye(3, **kw).expand(*batch, 3, 3)
        rots = [eye]
        poss = [q.new_zeros(*batch, 3)]
        for b in range(1, self.num_bodies):
            p_par, r_par = poss[self.parent[b]], rots[self.parent[b]]
            pos = p_par + _rotate(r_par, body_pos[b])
            rot = r_par @ body_rot[b]
            for jnt in self.joints[b]:
                pos, rot = _apply_joint(jnt, q, pos, rot, const["axis"][jnt.qpos_adr], const["anchor"][jnt.qpos_adr])
            poss.append(pos)
            rots.append(rot)
        rot_all = torch.stack(rots, dim=-3)  # (..., nbody, 3, 3)
        pos_all = torch.stack(poss, dim=-2)  # (..., nbody, 3)
        top = torch.cat([rot_all, pos_all.unsqueeze(-1)], dim=-1)  # (..., nbody, 3, 4)
        bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], **kw).expand(*top.shape[:-2], 1, 4)
        return torch.cat([top, bottom], dim=-2)


def _rotate(rot: torch.Tensor, vec: torch.Tensor) -> torch.Tensor:
    """rot (..., 3, 3) applied to vec (3,) or (..., 3) -> (..., 3)."""
    return (rot @ vec.unsqueeze(-1)).squeeze(-1)


def _apply_joint(
    jnt: Joint, q: torch.Tensor, pos: torch.Tensor, rot: torch.Tensor, axis: torch.Tensor, anchor_local: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Move a body frame (pos (..., 3), rot (..., 3, 3)) by one joint, as MuJoCo's mj_kinematics does.
    axis, anchor_local: (3,) the joint's axis and anchor in the body frame."""
    a = jnt.qpos_adr
    if jnt.type == FREE:
        # The free joint's qpos is the body pose in the world frame; the rest offset is ignored.
        return q[..., a : a + 3], quat_to_matrix_torch(q[..., a + 3 : a + 7])
    anchor = pos + _rotate(rot, anchor_local)
    if jnt.type == SLIDE:
        return pos + _rotate(rot, axis) * (q[..., a] - jnt.qpos0).unsqueeze(-1), rot
    if jnt.type == HINGE:
        local = axis_angle_to_matrix_torch(axis, q[..., a] - jnt.qpos0)
    elif jnt.type == BALL:
        local = quat_to_matrix_torch(q[..., a : a + 4])
    else:
        raise ValueError(f"joint {jnt.name!r}: unsupported joint type {jnt.type}")
    rot = rot @ local
    # Rotation about the anchor, not the body origin.
    return anchor - _rotate(rot, anchor_local), rot
