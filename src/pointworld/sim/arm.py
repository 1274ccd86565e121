"""The Franka Panda + Robotiq 2F-85 attached into a MuJoCo scene spec, with a joint-position controller.

`add_panda(spec, base_pos)` attaches `pointworld.robots.assets.panda_2f85_spec()` under a frame at `base_pos`
(names get the prefix ARM_PREFIX) and adds seven position servos on the arm joints. The robot bodies get
gravity compensation (as the real Panda's controller provides), the arm joints the rotor armature and
joint damping of a Panda-class arm (so stiff servos stay stable at the scenes' 2 ms step), and the servo
gains follow the Panda's joint-impedance defaults: stiff proximal joints, softer wrist joints, torques
clipped to the Panda's limits (87 N m for joints 1-4, 12 N m for 5-7).

The TCP (grasp centre) is the 2F-85 root body's frame moved GRIPPER_TCP_OFFSET along its +z, with the root's
orientation: +z points along the fingers, the fingers close along its y axis (the free_2f85 convention of
`pointworld.sim.gripper`).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from pointworld.robots import assets

ARM_PREFIX = "r_"
"""Prefix of every robot name (bodies, joints, actuators) inside a scene."""
ARM_BASE_BODY = "base"
"""Root body of the Panda MJCF."""
KP = np.array([4500.0, 4500.0, 3500.0, 3500.0, 2000.0, 2000.0, 2000.0])
"""Servo stiffness (N m / rad) of joints 1..7."""
KV = np.array([120.0, 120.0, 100.0, 100.0, 40.0, 40.0, 30.0])
"""Servo damping (N m s / rad) of joints 1..7 (as joint damping, see add_panda)."""
TORQUE_LIMIT = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])
"""Torque limits (N m) of joints 1..7 (Franka datasheet)."""
ARMATURE = 0.1
"""Reflected rotor inertia (kg m^2) added to each arm joint."""
HOME_Q = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 1.9, np.pi / 4])
"""A comfortable configuration with the fingers pointing down in front of the base."""


@dataclass(frozen=True)
class ArmIndex:
    """Addresses of the attached arm inside a compiled scene model.

    arm_qpos / arm_dof: (7,) qpos / dof addresses of joint1..7; finger_qpos: (6,) qpos addresses of the
    2F-85 joints (assets.GRIPPER_JOINTS order); arm_act: (7,) actuator ids of the joint servos;
    finger_act: actuator id of the finger servo; root_body: the 2F-85 root body id; robot_bodies: ids of
    every robot body (arm and gripper); gripper_bodies: ids of the 2F-85 bodies; base_pose: (4, 4) world
    pose of the Panda base.
    """

    arm_qpos: np.ndarray
    arm_dof: np.ndarray
    finger_qpos: np.ndarray
    arm_act: np.ndarray
    finger_act: int
    root_body: int
    robot_bodies: np.ndarray
    gripper_bodies: np.ndarray
    base_pose: np.ndarray


def add_panda(spec: mujoco.MjSpec, base_pos: np.ndarray, base_yaw: float = 0.0) -> None:
    """Attach the Panda + 2F-85 with its base at `base_pos` (3,) rotated by `base_yaw` about z, and its servos."""
    c, s = np.cos(base_yaw / 2), np.sin(base_yaw / 2)
    frame = spec.worldbody.add_frame(pos=[float(v) for v in base_pos], quat=[float(c), 0.0, 0.0, float(s)])
    robot = assets.panda_2f85_spec()
    for body in robot.bodies:
        body.gravcomp = 1.0
    for i, name in enumerate(assets.PANDA_JOINTS):
        joint = robot.joint(name)
        joint.armature = ARMATURE
        # The servo's damping lives in the joint (kv = 0 in the actuator): MuJoCo integrates joint damping
        # implicitly with every integrator, so the stiff servo is stable with the default Euler at 2 ms (which
        # the scenes need: flex elasticity is not supported by the implicit integrators).
        joint.damping = [float(KV[i]), 0.0, 0.0]
    frame.attach_body(robot.body(ARM_BASE_BODY), ARM_PREFIX, "")
    # The 2F-85's links touch each other by design (the four-bar linkage, the closed fingertips); those contacts
    # cost a third of the physics time and only fight the equality constraints, so they are excluded.
    links = [ARM_PREFIX + name for name in assets.GRIPPER_LINKS]
    for i, a in enumerate(links):
        for b in links[i + 1:]:
            spec.add_exclude(bodyname1=a, bodyname2=b)
    for i, name in enumerate(assets.PANDA_JOINTS):
        act = spec.add_actuator(name=f"{ARM_PREFIX}servo{i + 1}", target=ARM_PREFIX + name,
                                trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=float(KP[i]), kv=0.0)
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = [-float(TORQUE_LIMIT[i]), float(TORQUE_LIMIT[i])]
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE


def arm_index(model: mujoco.MjModel) -> ArmIndex:
    """Addresses of the arm attached by add_panda in a compiled model."""
    arm_qpos = np.array([model.joint(ARM_PREFIX + n).qposadr[0] for n in assets.PANDA_JOINTS], dtype=np.int64)
    arm_dof = np.array([model.joint(ARM_PREFIX + n).dofadr[0] for n in assets.PANDA_JOINTS], dtype=np.int64)
    finger_qpos = np.array([model.joint(ARM_PREFIX + n).qposadr[0] for n in assets.GRIPPER_JOINTS], dtype=np.int64)
    arm_act = np.array([model.actuator(f"{ARM_PREFIX}servo{i + 1}").id for i in range(7)], dtype=np.int64)
    finger_act = int(model.actuator(ARM_PREFIX + assets.GRIPPER_ACTUATOR).id)
    base = int(model.body(ARM_PREFIX + ARM_BASE_BODY).id)
    root = int(model.body(ARM_PREFIX + assets.GRIPPER_ROOT_BODY).id)
    robot = np.array([b for b in range(model.nbody) if _below(model, b, base)], dtype=np.int64)
    gripper = np.array([b for b in range(model.nbody) if _below(model, b, root)], dtype=np.int64)
    base_pose = np.eye(4)
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    base_pose[:3, :3] = data.xmat[base].reshape(3, 3)
    base_pose[:3, 3] = data.xpos[base]
    return ArmIndex(arm_qpos, arm_dof, finger_qpos, arm_act, finger_act, root, robot, gripper, base_pose)


def _below(model: mujoco.MjModel, body: int, ancestor: int) -> bool:
    while body > 0:
        if body == ancestor:
            return True
        body = int(model.body_parentid[body])
    return False


CAMERA_NAMES: tuple[str, ...] = ("left", "right", "front")
"""Cameras of the arm scenes: beside the table on both sides and facing the robot from across the table (the
training scenes' robot-side cameras would look at the arm's back)."""
_CAMERA_NOMINAL = {"left": (0.05, 0.58, 0.42), "right": (0.05, -0.58, 0.42), "front": (0.62, 0.0, 0.48)}


def add_task_cameras(spec: mujoco.MjSpec, rng: np.random.Generator) -> list[str]:
    """Three cameras at jittered poses looking at the table centre; returns their names."""
    from pointworld.sim.cameras import look_at_xyaxes

    for name in CAMERA_NAMES:
        pos = np.asarray(_CAMERA_NOMINAL[name]) + rng.uniform(-0.04, 0.04, 3)
        target = np.array([0.0, 0.0, 0.03]) + rng.uniform(-0.03, 0.03, 3)
        cam = spec.worldbody.add_camera(name=name, pos=pos.tolist(), fovy=float(rng.uniform(55, 62)))
        cam.alt.type = mujoco.mjtOrientation.mjORIENTATION_XYAXES
        cam.alt.xyaxes = look_at_xyaxes(pos, target).tolist()
    return list(CAMERA_NAMES)
