"""MuJoCo scenes for synthetic DROID episodes: a Panda + 2F-85 on the robot side of a textured table,
textured objects (rigid, articulated or deformable), two external stereo cameras and a wrist stereo camera.

World frame: the table top is z = 0 as in pointworld.sim.scene, and the robot base stands at
BASE_POS (on the -x side). Everything an episode stores is in the robot base frame (DROID's convention).
Stereo pairs are rectified by construction: the right camera has the left one's orientation and
intrinsics and sits `baseline` metres along the left camera's x axis (ZED 2: 0.12 m; ZED Mini: 0.063 m).
Surfaces carry a multi-scale noise texture so that stereo matching and tracking have something to match
(the real Panda is white; FoundationStereo copes with that, semi-global matching does not).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import mujoco
import numpy as np

from pointworld.robots import assets
from pointworld.sim import objects
from pointworld.sim.cameras import look_at_xyaxes
from pointworld.sim.objects import ObjectInfo
from pointworld.sim.scene import _sample_xy, add_table, base_spec

EPISODE_CATEGORIES: tuple[str, ...] = ("rigid", "articulated", "deformable")
BASE_POS = np.array([-0.62, 0.0, 0.0])
"""Robot base position in the MuJoCo world (m); T_world_base is a pure translation."""
ROBOT_PREFIX = "r_"
EXTERNAL_BASELINE = 0.12
"""ZED 2 stereo baseline (m), DROID's external cameras."""
WRIST_BASELINE = 0.063
"""ZED Mini stereo baseline (m), DROID's wrist camera."""
EXTERNAL_CAMERAS = ("ext1", "ext2")
WRIST_CAMERA = "wrist"
WRIST_MOUNT_BODY = assets.GRIPPER_ROOT_BODY
# Wrist camera on the gripper mount: beside the fingers, looking along the mount's +z (towards the fingers).
_WRIST_POS = np.array([0.0, -0.075, 0.03])
_WRIST_XYAXES = np.array([1.0, 0.0, 0.0, 0.0, -1.0, 0.0])
# External cameras on tripods left/right of the robot, looking at the table (world frame).
_EXT_NOMINAL = {"ext1": np.array([-0.25, 0.62, 0.5]), "ext2": np.array([-0.25, -0.62, 0.5])}
ARM_KP = 2000.0
ARM_KV = 200.0


@dataclass
class EpisodeScene:
    """A compiled episode scene. objects: movable things; arm_qpos_adr / arm_dof_adr / arm_actuators: the
    Panda's 7 joints; finger_qpos_adr: finger_joint; robot_bodies: body ids of the robot (arm + gripper)."""

    model: mujoco.MjModel
    data: mujoco.MjData
    category: str
    objects: list[ObjectInfo]
    arm_qpos_adr: np.ndarray
    arm_dof_adr: np.ndarray
    arm_actuators: np.ndarray
    finger_actuator: int
    finger_qpos_adr: int
    robot_bodies: np.ndarray
    tcp_body: int
    width: int
    height: int


def noise_texture(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """(size, size, 3) uint8 multi-scale smooth noise: features from a few pixels to a quarter texture."""
    img = np.zeros((size, size, 3))
    for cell, weight in ((2, 0.6), (8, 1.0), (32, 0.8)):
        coarse = rng.random((size // cell + 2, size // cell + 2, 3))
        img += weight * cv2.resize(coarse, (size + 2 * cell, size + 2 * cell), interpolation=cv2.INTER_CUBIC)[
            cell : cell + size, cell : cell + size]
    img -= img.min()
    return (255 * img / max(img.max(), 1e-9)).astype(np.uint8)


def _add_textures(spec: mujoco.MjSpec, rng: np.random.Generator, count: int = 3) -> list[str]:
    names = []
    for i in range(count):
        tex = noise_texture(rng)
        spec.add_texture(name=f"noise{i}", type=mujoco.mjtTexture.mjTEXTURE_2D, width=tex.shape[1],
                         height=tex.shape[0], nchannel=3, data=tex.reshape(-1).tolist())
        mat = spec.add_material(name=f"noise_mat{i}")
        textures = [""] * 10
        textures[int(mujoco.mjtTextureRole.mjTEXROLE_RGB)] = f"noise{i}"
        mat.textures = textures
        mat.texuniform = True
        # texuniform: repeats per metre. Features of 0.5-3 cm stay a few pixels wide at 1 m in a 320 x 180 view
        mat.texrepeat = [6.0, 6.0] if i == 0 else [5.0, 5.0]
        names.append(f"noise_mat{i}")
    return names


def _plan_objects(spec: mujoco.MjSpec, category: str, rng: np.random.Generator,
                  taken: list[tuple[np.ndarray, float]]) -> list[ObjectInfo]:
    """Rigid objects (and the drawer) of a `category` episode in front of the robot, avoiding `taken` discs."""
    infos: list[ObjectInfo] = []
    if category == "articulated":
        xy = np.array([0.2, rng.uniform(-0.12, 0.12)])
        infos.append(objects.add_drawer(spec, "drawer", xy, float(rng.uniform(-0.2, 0.2)), rng))
        taken.append((xy, 0.16))
    n_rigid = {"rigid": int(rng.integers(3, 5)), "articulated": 2, "deformable": 2}[category]
    for i in range(n_rigid):
        shape = str(rng.choice(["box", "cylinder", "book", "mug", "box"]))
        xy = _sample_xy(rng, 0.07, taken, low=(-0.22, -0.22), high=(0.12, 0.22))
        if xy is None:
            continue
        info = objects.add_rigid(spec, f"obj{i}", shape, xy, 0.0, float(rng.uniform(-np.pi, np.pi)), rng)
        taken.append((xy, info.radius))
        infos.append(info)
    return infos


def build_episode_scene(category: str, rng: np.random.Generator, width: int = 320, height: int = 180) -> EpisodeScene:
    """Compile a random episode scene of `category` (one of EPISODE_CATEGORIES)."""
    if category not in EPISODE_CATEGORIES:
        raise ValueError(f"category: expected one of {EPISODE_CATEGORIES}, got {category!r}")
    flex = ""
    cloth = None
    if category == "deformable":
        xy = np.array([rng.uniform(-0.12, -0.04), rng.uniform(-0.1, 0.1)])
        flex, facts = objects.cloth_xml("cloth", xy, 0.004, float(rng.uniform(-0.4, 0.4)), rng)
        cloth = ObjectInfo("cloth", "deformable", "cloth", np.r_[xy, 0.004], 0.003, facts["half_size"] * 1.4, True,
                           facts)
    spec = base_spec(flex)
    spec.visual.global_.offwidth = max(width, 320)
    spec.visual.global_.offheight = max(height, 180)
    add_table(spec, rng)
    taken = [] if cloth is None else [(cloth.pos[:2], cloth.radius)]
    infos = _plan_objects(spec, category, rng, taken) + ([] if cloth is None else [cloth])
    mats = _add_textures(spec, rng)
    for k, g in enumerate(spec.geoms):
        g.material = mats[0] if g.name == "table_top" else mats[1 + k % (len(mats) - 1)]
    _add_robot(spec)
    for g in spec.geoms:
        if g.group == assets.VISUAL_GROUP:  # the robot's visual meshes (scene geoms are group 0)
            g.material = mats[1 + int(rng.integers(len(mats) - 1))]
            g.rgba = [1.0, 1.0, 1.0, 1.0]
    _add_cameras(spec, rng)
    model = spec.compile()
    data = mujoco.MjData(model)
    for o in infos:
        if o.kind == "articulated":
            data.qpos[model.joint(o.extra["joint"]).qposadr[0]] = o.extra["qpos0"]
    return _wrap(model, data, category, infos, width, height)


def _add_robot(spec: mujoco.MjSpec) -> None:
    robot = assets.panda_2f85_spec()
    for b in robot.bodies:
        b.gravcomp = 1.0
    mount = robot.body(WRIST_MOUNT_BODY)
    mount.add_camera(name=WRIST_CAMERA + "_left", pos=_WRIST_POS.tolist(), fovy=75.0)
    mount.add_camera(name=WRIST_CAMERA + "_right", pos=(_WRIST_POS + [WRIST_BASELINE, 0, 0]).tolist(), fovy=75.0)
    for side in ("left", "right"):
        cam = robot.camera(f"{WRIST_CAMERA}_{side}")
        cam.alt.type = mujoco.mjtOrientation.mjORIENTATION_XYAXES
        cam.alt.xyaxes = _WRIST_XYAXES.tolist()
    frame = spec.worldbody.add_frame(pos=BASE_POS.tolist())
    frame.attach_body(robot.worldbody.first_body(), ROBOT_PREFIX, "")
    for j in assets.PANDA_JOINTS:
        act = spec.add_actuator(name=f"{ROBOT_PREFIX}{j}_pos", target=f"{ROBOT_PREFIX}{j}",
                                trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=ARM_KP, kv=ARM_KV)
        act.forcelimited = True
        act.forcerange = [-200.0, 200.0]


def _add_cameras(spec: mujoco.MjSpec, rng: np.random.Generator) -> None:
    for name in EXTERNAL_CAMERAS:
        pos = _EXT_NOMINAL[name] + rng.uniform(-1, 1, 3) * np.array([0.06, 0.06, 0.06])
        target = np.array([-0.08, 0.0, 0.05]) + rng.uniform(-1, 1, 3) * np.array([0.05, 0.05, 0.03])
        xyaxes = look_at_xyaxes(pos, target)
        fovy = float(rng.uniform(52, 58))
        for side, shift in (("left", 0.0), ("right", EXTERNAL_BASELINE)):
            p = pos + shift * xyaxes[:3]  # along the camera's x axis (OpenCV right = MuJoCo x)
            spec.worldbody.add_camera(name=f"{name}_{side}", pos=p.tolist(), fovy=fovy)
            cam = spec.camera(f"{name}_{side}")
            cam.alt.type = mujoco.mjtOrientation.mjORIENTATION_XYAXES
            cam.alt.xyaxes = xyaxes.tolist()


def _wrap(model, data, category, infos, width, height) -> EpisodeScene:
    joints = [model.joint(ROBOT_PREFIX + j) for j in assets.PANDA_JOINTS]
    root = model.body(ROBOT_PREFIX + "base").id
    robot_bodies = [b for b in range(model.nbody) if _descends(model, b, root)]
    return EpisodeScene(
        model, data, category, infos,
        np.array([int(j.qposadr[0]) for j in joints]), np.array([int(j.dofadr[0]) for j in joints]),
        np.array([model.actuator(f"{ROBOT_PREFIX}{j}_pos").id for j in assets.PANDA_JOINTS]),
        int(model.actuator(ROBOT_PREFIX + assets.GRIPPER_ACTUATOR).id),
        int(model.joint(ROBOT_PREFIX + "finger_joint").qposadr[0]), np.array(robot_bodies, dtype=np.int64),
        int(model.body(ROBOT_PREFIX + "eef").id), width, height,
    )


def _descends(model: mujoco.MjModel, body: int, ancestor: int) -> bool:
    while body > 0:
        if body == ancestor:
            return True
        body = int(model.body_parentid[body])
    return False
