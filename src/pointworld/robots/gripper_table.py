"""Robotiq 2F-85 openness -> finger joint positions, tabulated once by simulating the closure in MuJoCo.

The 2F-85 is a closed four-bar linkage per finger (equality constraints in `assets`), so its six joint
angles are not independent. We drive the `fingers` servo quasi-statically from open to closed (gravity and
contacts off, so the gripper closes freely), record the settled joint vector at each level and interpolate
it linearly in openness. Openness o in [0, 1]: 1 = open (finger_joint 0), 0 = closed (finger_joint 0.8 rad);
finger_joint = FINGER_CLOSED * (1 - o).
"""

from __future__ import annotations

from functools import lru_cache

import mujoco
import numpy as np

from pointworld.robots.assets import FINGER_CLOSED, GRIPPER_ACTUATOR, GRIPPER_JOINTS, gripper_2f85_spec

TABLE_LEVELS = 41
"""Servo set-points between open and closed."""
SETTLE_STEPS = 200
"""Simulation steps (2 ms) per set-point."""


@lru_cache(maxsize=1)
def openness_table() -> tuple[np.ndarray, np.ndarray]:
    """(openness (L,) increasing from 0 to 1, joint positions (L, 6) in GRIPPER_JOINTS order), cached."""
    spec = gripper_2f85_spec()
    spec.option.gravity = [0.0, 0.0, 0.0]
    spec.option.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    model = spec.compile()
    data = mujoco.MjData(model)
    act = model.actuator(GRIPPER_ACTUATOR).id
    adr = [int(model.jnt_qposadr[model.joint(name).id]) for name in GRIPPER_JOINTS]
    rows = [np.zeros(len(GRIPPER_JOINTS))]  # the reference pose is exactly open and satisfies the linkage
    for ctrl in np.linspace(0.0, FINGER_CLOSED, TABLE_LEVELS)[1:]:
        data.ctrl[act] = ctrl
        for _ in range(SETTLE_STEPS):
            mujoco.mj_step(model, data)
        rows.append(data.qpos[adr].copy())
    joints = np.array(rows)  # (L, 6)
    openness = np.clip(1.0 - joints[:, 0] / FINGER_CLOSED, 0.0, 1.0)
    order = np.argsort(openness, kind="stable")
    return openness[order], joints[order]


def finger_qpos(openness: np.ndarray) -> np.ndarray:
    """openness (T,) in [0, 1] -> (T, 6) joint positions in GRIPPER_JOINTS order."""
    openness = np.asarray(openness, dtype=np.float64)
    if openness.ndim != 1:
        raise ValueError(f"openness: expected shape (T,), got {openness.shape}")
    if not np.isfinite(openness).all() or (openness < -1e-6).any() or (openness > 1 + 1e-6).any():
        raise ValueError("openness: values must be finite and lie in [0, 1]")
    table_o, table_q = openness_table()
    return np.stack([np.interp(openness, table_o, table_q[:, j]) for j in range(table_q.shape[1])], axis=-1)
