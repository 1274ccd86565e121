"""Clip filtering by equation 1 of the supplementary (A.6.2), with MuJoCo contacts.

    accept  <=>  ¬C_t ∧ ((M_o ∧ M_j) ∨ (M_o ∧ C_f) ∨ (¬M_o ∧ M_g ∧ M_j))

Indicators, for the free-floating 2F-85:
- C_t: a gripper link that is not a finger (the palm / adapter body) touches anything outside the
  gripper with a nonzero contact force during the clip (the paper's trunk/arm collisions);
- C_f: a finger link (knuckles, fingers, pads) touches anything outside the gripper;
- M_o: some object body moves more than `object_translation` or turns more than `object_rotation`
  relative to frame 0, or some flex vertex moves more than `flex_translation`;
- M_g: the end effector translates/rotates beyond thresholds that depend on whether the gripper is
  mostly open or mostly closed, or the openness changes by more than `openness_change`;
- M_j: a free gripper has no arm joints; its 6-DoF free joint plays the arm's role, so M_j is "the
  gripper pose moved more than `joint_translation` / `joint_rotation`, or a finger joint moved more
  than `finger_joint_motion` rad" (the non-base joints of the paper's robot map to the pose dofs plus
  the finger joints).
Clips with simulator discontinuities (NaN/inf, excessive velocity, penetration or per-frame jumps,
MuJoCo instability warnings) are rejected before equation 1 is applied.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class FilterConfig:
    """Thresholds of the clip filter (metres, radians, seconds)."""

    object_translation: float = 0.01
    """M_o: an object's largest displacement from frame 0."""
    object_rotation: float = 0.1
    """M_o: an object's largest rotation from frame 0 (about 5.7 degrees)."""
    flex_translation: float = 0.01
    """M_o: a flex vertex's largest displacement from frame 0."""
    ee_translation_open: float = 0.03
    """M_g: end-effector path length needed while the gripper is mostly open."""
    ee_translation_closed: float = 0.015
    """M_g: the same while mostly closed (holding something: smaller motions matter)."""
    ee_rotation_open: float = 0.25
    """M_g: end-effector rotation from frame 0 while mostly open."""
    ee_rotation_closed: float = 0.12
    """M_g: the same while mostly closed."""
    openness_change: float = 0.3
    """M_g: change of openness that counts as opening or closing."""
    joint_translation: float = 0.01
    """M_j: gripper pose displacement from frame 0 (the free joint's translational dofs)."""
    joint_rotation: float = 0.08
    """M_j: gripper rotation from frame 0 (the free joint's rotational dofs)."""
    finger_joint_motion: float = 0.1
    """M_j: finger joint change from frame 0, rad."""
    max_speed: float = 4.0
    """Discontinuity: any body or flex vertex faster than this (m/s) between frames."""
    max_penetration: float = 0.015
    """Discontinuity: deepest contact penetration allowed (m)."""


@dataclass(frozen=True)
class Indicators:
    """Equation-1 indicators of one clip plus the discontinuity flag."""

    C_t: bool
    C_f: bool
    M_o: bool
    M_g: bool
    M_j: bool
    unstable: bool = False

    def as_dict(self) -> dict[str, bool]:
        return {k: bool(v) for k, v in asdict(self).items()}


def equation_1(ind: Indicators) -> bool:
    """¬C_t ∧ ((M_o ∧ M_j) ∨ (M_o ∧ C_f) ∨ (¬M_o ∧ M_g ∧ M_j)), false for unstable clips."""
    if ind.unstable:
        return False
    return (not ind.C_t) and ((ind.M_o and ind.M_j) or (ind.M_o and ind.C_f) or (not ind.M_o and ind.M_g and ind.M_j))


def reject_reason(ind: Indicators) -> str | None:
    """None if the clip is accepted, else a short reason for the manifest statistics."""
    if ind.unstable:
        return "unstable"
    if ind.C_t:
        return "palm_contact"
    if equation_1(ind):
        return None
    if ind.M_o:
        return "object_motion_without_cause"
    return "robot_static" if not (ind.M_g or ind.M_j) else "no_joint_motion"


def rotation_angle(R0: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Angle (...,) of R0ᵀ R for rotation matrices (..., 3, 3)."""
    tr = np.einsum("...ij,...ij->...", R0, R)  # trace(R0ᵀ R)
    return np.arccos(np.clip((tr - 1) / 2, -1.0, 1.0))


def compute_indicators(
    object_pos: np.ndarray,
    object_mat: np.ndarray,
    flex_vert: np.ndarray,
    ee_pos: np.ndarray,
    ee_mat: np.ndarray,
    openness: np.ndarray,
    finger_qpos: np.ndarray,
    palm_contact: bool,
    finger_contact: bool,
    max_penetration: float,
    unstable_warning: bool,
    dt: float,
    cfg: FilterConfig = FilterConfig(),
) -> Indicators:
    """Indicators from recorded frames.

    object_pos (T, B, 3) / object_mat (T, B, 3, 3): poses of the movable object bodies; flex_vert (T, V, 3);
    ee_pos (T, 3) / ee_mat (T, 3, 3): end-effector pose; openness (T,); finger_qpos (T, F);
    palm_contact / finger_contact: any such contact during the clip; max_penetration: deepest contact (m);
    unstable_warning: MuJoCo reported an instability; dt: seconds between frames.
    """
    arrays = (object_pos, object_mat, flex_vert, ee_pos, ee_mat, openness, finger_qpos)
    unstable = bool(unstable_warning) or any(not np.isfinite(a).all() for a in arrays)
    unstable |= max_penetration > cfg.max_penetration
    M_o = False
    if not unstable:
        for traj in (object_pos, flex_vert):
            if traj.shape[1]:
                speed = np.linalg.norm(np.diff(traj, axis=0), axis=-1).max() / dt
                unstable |= bool(speed > cfg.max_speed)
        if np.linalg.norm(np.diff(ee_pos, axis=0), axis=-1).max() / dt > cfg.max_speed:
            unstable = True
    if object_pos.shape[1]:
        moved = np.linalg.norm(object_pos - object_pos[:1], axis=-1).max() > cfg.object_translation
        turned = rotation_angle(object_mat[:1], object_mat).max() > cfg.object_rotation
        M_o |= bool(moved or turned)
    if flex_vert.shape[1]:
        M_o |= bool(np.linalg.norm(flex_vert - flex_vert[:1], axis=-1).max() > cfg.flex_translation)
    mostly_closed = float(np.mean(openness)) < 0.5
    path = float(np.linalg.norm(np.diff(ee_pos, axis=0), axis=-1).sum())
    ee_rot = float(rotation_angle(ee_mat[:1], ee_mat).max())
    t_thr = cfg.ee_translation_closed if mostly_closed else cfg.ee_translation_open
    r_thr = cfg.ee_rotation_closed if mostly_closed else cfg.ee_rotation_open
    M_g = path > t_thr or ee_rot > r_thr or float(np.ptp(openness)) > cfg.openness_change
    ee_shift = float(np.linalg.norm(ee_pos - ee_pos[:1], axis=-1).max())
    pose_moved = ee_shift > cfg.joint_translation or ee_rot > cfg.joint_rotation
    fingers_moved = finger_qpos.shape[1] > 0 and np.abs(finger_qpos - finger_qpos[:1]).max() > cfg.finger_joint_motion
    M_j = bool(pose_moved or fingers_moved)
    return Indicators(bool(palm_contact), bool(finger_contact), bool(M_o), bool(M_g), M_j, bool(unstable))
