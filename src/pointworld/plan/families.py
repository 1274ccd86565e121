"""The A.9.3 benchmark task families rebuilt in MuJoCo, with the Panda + 2F-85 (`pointworld.plan.env.ArmEnv`).

    family        scene                                        start                 success (judged by the simulator)
    push_box      one box on the table                         gripper closed, 1.5   >= 80 % of the box's points within
                                                               cm behind the box     3 cm of their targets (8-12 cm)
    push_book     one book lying flat                          same                  same, for the book
    close_drawer  a cabinet whose drawer is 55-85 % open       closed, 7 cm in       drawer slide within 1 cm of closed
                                                               front of the drawer   (where the front meets the cabinet)
    open_door     a door panel on a hinge post, ajar by        closed, 5 cm in       hinge angle within 0.15 rad of the
                  0.1-0.25 rad, swinging away from the robot   front of the panel    target (start + 0.6 rad)
    fold_cloth    a 5 x 5 cloth, one corner pre-grasped        holding the corner    >= 80 % of the points by the corner
                                                                                     within 3 cm of the folded positions
    place_soft    a soft cube, pre-grasped and lifted 5 cm     holding the cube      >= 80 % of the cube's points within
                                                                                     3 cm of the placed targets
    sweep_tool    a T-shaped stick held with its 20 cm head    holding the stick,    >= 80 % of the puck's points within
                  near the table, a puck in front of it        2 cm behind the puck  3 cm of their targets (8-12 cm)

Pre-grasped starts (A.9.2: deformable and tool tasks) are modelled as perfect grasps: the stick is a rigid
child body of the 2F-85 (fingers closed on it, contacts between them excluded), the cloth corner and the
cube's top nodes are tied to the TCP by `connect` equality constraints, and the gripper does not collide with
the held deformable. Held objects stay held for the whole episode (no task releases).

Initial configurations: configuration `index` of (family, seed) is drawn from a generator seeded by
SeedSequence([seed, family number, index, attempt]) before any planning; an attempt is kept only when the
IK reaches the start pose and the poses the task needs (`Layout.needed`: goal, fold or place poses) within
1 mm / 0.01 rad, otherwise the next attempt is drawn ("checked kinematically feasible", A.9.3). Ten per
family (CONFIGURATIONS), the same every run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from pointworld.geometry.se3 import quat_to_matrix
from pointworld.plan.env import ArmEnv
from pointworld.plan.ik import PandaIK
from pointworld.plan.task import Task, resolve_task, task_from_dict
from pointworld.sim import objects
from pointworld.sim.arm import ARM_PREFIX, HOME_Q, add_panda, add_task_cameras
from pointworld.sim.flows import PointAssignment
from pointworld.sim.gripper import top_down_quat
from pointworld.sim.objects import ObjectInfo, random_rgba
from pointworld.sim.scene import add_table, base_spec

FAMILIES: tuple[str, ...] = ("push_box", "push_book", "close_drawer", "open_door", "fold_cloth", "place_soft",
                             "sweep_tool")
"""Benchmark task families (A.9.3: rigid push x2, articulated x2, deformable x2, tool use)."""
CONFIGURATIONS = 10
"""Initial configurations per family (A.9.3)."""
ARM_BASE = np.array([-0.52, 0.0, 0.0])
"""World position of the Panda base (robot side of the table, -x)."""
SETTLE_SECONDS = 0.5
"""Simulated time the start configuration settles before the task begins."""
MAX_ATTEMPTS = 30
"""Configurations drawn per index before giving up on finding a feasible one."""
OVERSHOOT = 0.01
DRAWER_CLOSED = 0.012
"""close_drawer: slide value (m) at which the drawer front meets the cabinet (sim.objects.add_drawer's front
panel is wider than the opening and stops 2 x its 6 mm wall thickness short of the slide's zero)."""
"""close_drawer: task-point targets lie this far (metres) past closed (the cabinet stops the drawer there)."""


@dataclass
class Layout:
    """What a family builder produced before compiling: the spec, objects, start TCP pose and openness, the
    task's JSON parts, and the grasp to create once the arm is in place."""

    spec: mujoco.MjSpec
    infos: list[ObjectInfo]
    start: np.ndarray
    openness: float
    task: dict
    facts: dict = field(default_factory=dict)
    grasp: dict | None = None
    needed: list[np.ndarray] = field(default_factory=list)


def _pose(pos, quat) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(np.asarray(quat, dtype=float))
    T[:3, 3] = pos
    return T


def _top_down(pos, yaw: float) -> np.ndarray:
    """TCP pose at `pos` with the fingers pointing down and the closing axis at `yaw` (sim.gripper convention)."""
    return _pose(pos, top_down_quat(yaw))


CLOTH_GRID = 5
"""fold_cloth: vertices per cloth side. The cloth's in-plane stiffness is a membrane elasticity rather than
edge equality constraints: 5 x 5 with elasticity costs about half of 6 x 6 with edge equalities per step."""
RIGID_TIMESTEP = 0.005
"""Physics step (s) of the scenes without deformables (10 steps per 20 Hz tick). The arm servos and contacts are
stable there, and the oracle (1500 steps per candidate at the sim scenes' 2 ms) gets 2.5x fewer steps; scenes
with flexes keep the 2 ms step their explicit elasticity needs. Oracle and executor share the model, so they
agree exactly either way."""
FLEX_BIT = 2
"""Collision bit of deformables and of the invisible floor plane they rest on (see _spec)."""
HELD_BIT = 2
"""Collision bit of a held rigid tool (collides with bit-1 things: table, free objects; not with the robot)."""
ROBOT_BIT = 4
"""Collision bit of the robot's geoms in scenes with a held tool."""


def _spec(rng: np.random.Generator, flex_xml: str = "") -> mujoco.MjSpec:
    """Scene spec with the table; with deformables also an invisible plane on the table top that only they
    collide with (flex-plane contacts cost a fifth of flex-box ones), and the CG solver."""
    spec = base_spec(flex_xml)
    add_table(spec, rng)
    if not flex_xml:
        spec.option.timestep = RIGID_TIMESTEP
    if flex_xml:
        # CG instead of Newton: with the flex's ~100 extra dofs Newton's dense factorisation costs twice as much.
        spec.option.solver = mujoco.mjtSolver.mjSOL_CG
        spec.worldbody.add_geom(name="flex_floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0.4, 0.45, 0.01],
                                contype=FLEX_BIT, conaffinity=FLEX_BIT, group=3, rgba=[0, 0, 0, 0])
    return spec


def _push_dir(rng: np.random.Generator) -> np.ndarray:
    """A horizontal push direction pointing mostly away from the robot or sideways (never into the robot)."""
    a = rng.uniform(-0.6 * math.pi, 0.6 * math.pi)
    return np.array([math.cos(a), math.sin(a), 0.0])


def _support(info: ObjectInfo, direction: np.ndarray) -> float:
    """Distance from a box-like object's centre to its footprint's edge along a horizontal direction."""
    hx, hy = max(g[0] for g in info.extra["geom_sizes"]), max(g[1] for g in info.extra["geom_sizes"])
    yaw = info.extra["yaw_body"]
    ex, ey = np.array([math.cos(yaw), math.sin(yaw)]), np.array([-math.sin(yaw), math.cos(yaw)])
    return float(abs(direction[:2] @ ex) * hx + abs(direction[:2] @ ey) * hy)


def _rigid_push(rng: np.random.Generator, shape: str, name: str) -> Layout:
    spec = _spec(rng)
    xy = rng.uniform([-0.10, -0.12], [0.05, 0.12])
    info = objects.add_rigid(spec, name, shape, xy, 0.0, float(rng.uniform(-math.pi, math.pi)), rng)
    d = _push_dir(rng)
    dist = float(rng.uniform(0.08, 0.12))
    # The fingertips sit at the TCP's height: push at mid-height, but no lower than the executor's 12 mm floor
    # (a thin book's top is at 1.6 cm; fingertips at 1.8 cm ride over it).
    height = float(np.clip(info.half_height, 0.012, 0.03))
    # Start 1.5 cm (plus the fingers' half thickness) behind the face the push direction meets.
    reach = _support(info, -d) + 0.025
    start = _top_down(np.r_[xy, 0.0] - reach * d + [0, 0, height], math.atan2(d[1], d[0]))
    goal = _top_down(np.r_[xy, 0.0] + (dist - reach + 0.03) * d + [0, 0, height], math.atan2(d[1], d[0]))
    task = {"select": {"object": name},
            "target": {"transform": {"translation": (dist * d).tolist(), "rotation_rpy": [0, 0, 0],
                                     "about": "centroid"}},
            "gripper": {"openness": 0.0, "pregrasp": None},
            "success": {"kind": "points_within", "threshold_m": 0.03, "fraction": 0.8}}
    return Layout(spec, [info], start, 0.0, task, dict(push_dir=d.tolist(), distance=dist), needed=[goal])


def _close_drawer(rng: np.random.Generator) -> Layout:
    spec = _spec(rng)
    xy = np.array([rng.uniform(0.18, 0.24), rng.uniform(-0.08, 0.08)])
    yaw = float(rng.uniform(-0.3, 0.3))
    info = objects.add_drawer(spec, "drawer", xy, yaw, rng)
    travel = info.extra["travel"]
    # add_drawer's front panel overlaps the shell's walls: it stops 2 x 6 mm short of the slide's zero.
    closed = DRAWER_CLOSED
    opening = float(closed + rng.uniform(0.55, 0.85) * (travel - closed))
    info.extra["qpos0"] = opening
    open_dir = np.asarray(info.extra["open_dir"])
    # The handle's world position at this opening (add_drawer's handle is for its own sampled opening).
    R = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    front = np.r_[xy + R @ np.array([info.extra["front_x"] - opening, 0.0]), info.extra["handle"][2]]
    start = _top_down(front + 0.07 * open_dir, yaw + math.pi / 2)
    goal = _top_down(front - (opening - closed) * open_dir + 0.01 * open_dir, yaw + math.pi / 2)
    # The targets lie OVERSHOOT past closed, so the task cost keeps pulling until the drawer meets its stop.
    task = {"select": {"object": "drawer"},
            "target": {"transform": {"translation": (-(opening - closed + OVERSHOOT) * open_dir).tolist(),
                                     "rotation_rpy": [0, 0, 0],
                                     "about": "centroid"}},
            "gripper": {"openness": 0.0, "pregrasp": None},
            "success": {"kind": "joint_within", "joint": "drawer_slide", "target": closed, "threshold": 0.01}}
    return Layout(spec, [info], start, 0.0, task, dict(opening=opening, closed=closed), needed=[goal])


def _add_swing_door(spec: mujoco.MjSpec, xy: np.ndarray, yaw: float, width: float, height: float,
                    start_angle: float, rng: np.random.Generator) -> ObjectInfo:
    """A door panel on a vertical hinge at a post (no lintel or far post, so the gripper can follow the door
    through), opening away from the robot (towards +x of the frame) as pushed; angle 0 = closed in the frame."""
    t = 0.008
    frame = spec.worldbody.add_body(name="door_frame", pos=[float(xy[0]), float(xy[1]), 0.0],
                                    quat=objects.yaw_quat(yaw))
    shell = random_rgba(rng)
    frame.add_geom(name="door_post", type=mujoco.mjtGeom.mjGEOM_BOX, size=[t, t, height / 2 + t],
                   pos=[0, width / 2 + t + 0.003, height / 2 + t], rgba=shell)
    door = frame.add_body(name="door", pos=[0, width / 2, 0.004])
    # Hinge axis +z at the +y edge: positive angles swing the free (-y) edge towards +x, away from the robot.
    door.add_joint(name="door_hinge", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1], range=[0, 1.6],
                   damping=[float(rng.uniform(0.01, 0.04)), 0, 0], frictionloss=float(rng.uniform(0.002, 0.01)))
    spec.add_exclude(bodyname1="door_frame", bodyname2="door")  # the panel's edge brushes its hinge post
    door.add_geom(name="door_panel", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.005, width / 2, height / 2],
                  pos=[0, -width / 2, height / 2], rgba=random_rgba(rng), density=400)
    info = ObjectInfo("door", "articulated", "swing_door", np.r_[xy, height / 2], height / 2, width, False)
    info.extra.update(joint="door_hinge", qpos0=float(start_angle), yaw=float(yaw), width=float(width),
                      height=float(height))
    return info


def _door_point(xy, yaw, width, angle, along, out) -> np.ndarray:
    """World xy of a point `along` metres from the hinge along the panel and `out` metres off its robot side."""
    hinge = np.asarray(xy) + np.array([-math.sin(yaw), math.cos(yaw)]) * width / 2
    # Closed, the panel runs from the hinge along the frame's -y; opening rotates it by -angle about z.
    a = yaw - math.pi / 2 + angle
    along_dir = np.array([math.cos(a), math.sin(a)])
    normal = np.array([math.cos(a - math.pi / 2), math.sin(a - math.pi / 2)])  # robot-side face normal
    return hinge + along * along_dir + out * normal


def _open_door(rng: np.random.Generator) -> Layout:
    spec = _spec(rng)
    xy = np.array([rng.uniform(0.12, 0.2), rng.uniform(-0.06, 0.06)])
    yaw = float(rng.uniform(-0.25, 0.25))
    width, height = float(rng.uniform(0.12, 0.15)), float(rng.uniform(0.10, 0.13))
    angle0 = float(rng.uniform(0.1, 0.25))
    info = _add_swing_door(spec, xy, yaw, width, height, angle0, rng)
    z = min(0.05, height / 2)
    # Push near the free edge from the robot side; the goal is where that spot is once opened by 0.6 rad.
    along = 0.6 * width
    start = _top_down(np.r_[_door_point(xy, yaw, width, angle0, along, 0.05), z], yaw + angle0)
    goal = _top_down(np.r_[_door_point(xy, yaw, width, angle0 + 0.6, along, 0.02), z], yaw + angle0 + 0.6)
    hinge = np.r_[np.asarray(xy) + np.array([-math.sin(yaw), math.cos(yaw)]) * width / 2, 0.0]
    task = {"select": {"object": "door"},
            "target": {"transform": {"translation": [0, 0, 0], "rotation_rpy": [0, 0, 0.6], "about": hinge.tolist()}},
            "gripper": {"openness": 0.0, "pregrasp": None},
            "success": {"kind": "joint_within", "joint": "door_hinge", "target": angle0 + 0.6, "threshold": 0.15}}
    return Layout(spec, [info], start, 0.0, task, dict(start_angle=angle0), needed=[goal])


def _fold_cloth(rng: np.random.Generator) -> Layout:
    n, spacing = CLOTH_GRID, float(rng.uniform(0.04, 0.045))
    half = (n - 1) * spacing / 2
    centre = rng.uniform([-0.06, -0.08], [0.04, 0.08])
    yaw = float(rng.uniform(-0.4, 0.4))
    xml = (f'<flexcomp name="cloth" type="grid" count="{n} {n} 1" spacing="{spacing} {spacing} {spacing}" '
           f'pos="{centre[0]} {centre[1]} 0.004" euler="0 0 {yaw}" radius="0.003" dim="2" mass="0.05" '
           f'rgba="{" ".join(map(str, random_rgba(rng)))}">'
           f'<edge equality="false" damping="0.01"/>'
           f'<elasticity young="3e4" poisson="0.2" thickness="0.002" elastic2d="stretch"/>'
           f'<contact selfcollide="none" condim="3" solref="0.01 1" contype="{FLEX_BIT}" '
           f'conaffinity="{FLEX_BIT}"/></flexcomp>')
    spec = _spec(rng, xml)
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, -s], [s, c]])
    # Grasp the corner nearest the robot-left; fold it onto the opposite corner (a diagonal fold).
    grasp_local, far_local = np.array([-half, half]), np.array([half, -half])
    corner = centre + R @ grasp_local
    far = centre + R @ far_local
    info = ObjectInfo("cloth", "deformable", "cloth", np.r_[centre, 0.004], 0.003, half * 1.4, True,
                      dict(count=n, spacing=spacing, half_size=half))
    start = _top_down(np.r_[corner, 0.02], yaw)
    goal = _top_down(np.r_[far + 0.02 * (corner - far) / np.linalg.norm(corner - far), 0.03], yaw)
    mid = _top_down(np.r_[centre, 0.12], yaw)
    axis = R @ np.array([1.0, 1.0]) / math.sqrt(2)  # the fold line (other diagonal) direction
    # Rotation by pi about the fold line, as roll/pitch/yaw (R = Rz Ry Rx).
    from scipy.spatial.transform import Rotation

    rpy = Rotation.from_rotvec(math.pi * np.r_[axis, 0.0]).as_euler("xyz")
    # Task points: the cloth near the grasped corner (z > 3 mm leaves out the table under it).
    r = 1.2 * spacing
    lo, hi = np.r_[corner - r, 0.003], np.r_[corner + r, 0.1]
    task = {"select": {"box": {"min": lo.tolist(), "max": hi.tolist()}},
            "target": {"transform": {"translation": [0, 0, 0.006], "rotation_rpy": rpy.tolist(),
                                     "about": np.r_[centre, 0.004].tolist()}},
            "gripper": {"openness": 0.0, "pregrasp": "cloth"},
            "success": {"kind": "points_within", "threshold_m": 0.03, "fraction": 0.8}}
    # The corner vertex of the flexcomp grid: vertices run over x (slow) then y (fast) in the local grid.
    # flexcomp numbers grid vertices x-major: vertex (ix, iy) is cloth_{ix * n + iy}; the corner is (0, n - 1).
    vertex = n - 1
    return Layout(spec, [info], start, 0.0, task, dict(corner_vertex=vertex), needed=[goal, mid],
                  grasp=dict(kind="connect", bodies=[f"cloth_{vertex}"]))


def _place_soft(rng: np.random.Generator) -> Layout:
    edge = float(rng.uniform(0.022, 0.026))
    xy = rng.uniform([-0.10, -0.10], [0.02, 0.10])
    z = 0.05
    xml = (f'<flexcomp name="soft" type="grid" count="3 3 3" spacing="{edge} {edge} {edge}" '
           f'pos="{xy[0]} {xy[1]} {z + edge}" radius="0.002" dim="3" dof="trilinear" mass="0.08" '
           f'rgba="{" ".join(map(str, random_rgba(rng)))}">'
           f'<edge equality="false" damping="0.05"/>'
           f'<elasticity young="{rng.uniform(8e3, 1.5e4)}" poisson="0.2" damping="0.01"/>'
           f'<contact selfcollide="none" condim="3" solref="0.01 1" contype="{FLEX_BIT}" '
           f'conaffinity="{FLEX_BIT}"/></flexcomp>')
    spec = _spec(rng, xml)
    info = ObjectInfo("soft", "deformable", "soft", np.r_[xy, z + edge], edge, edge * 1.5, True,
                      dict(half_size=edge))
    d = _push_dir(rng)
    dist = float(rng.uniform(0.08, 0.12))
    top = z + 2 * edge
    start = _top_down(np.r_[xy, top + 0.005], 0.0)
    drop = z - 0.002  # cube bottom from z down to the table
    goal = _top_down(np.r_[xy + dist * d[:2], top + 0.005 - drop], 0.0)
    task = {"select": {"object": "soft"},
            "target": {"transform": {"translation": (dist * d - [0, 0, drop]).tolist(), "rotation_rpy": [0, 0, 0],
                                     "about": "centroid"}},
            "gripper": {"openness": 0.0, "pregrasp": "soft"},
            "success": {"kind": "points_within", "threshold_m": 0.03, "fraction": 0.8}}
    return Layout(spec, [info], start, 0.0, task, dict(direction=d.tolist(), distance=dist), needed=[goal],
                  grasp=dict(kind="connect", bodies=["soft_0_0_1", "soft_0_1_1", "soft_1_0_1", "soft_1_1_1"]))


def _sweep_tool(rng: np.random.Generator) -> Layout:
    spec = _spec(rng)
    xy = rng.uniform([-0.05, -0.10], [0.06, 0.10])
    puck = objects.add_rigid(spec, "puck", "cylinder", xy, 0.0, 0.0, rng)
    d = _push_dir(rng)
    d = d if d[0] > 0.3 else np.array([1.0, 0.0, 0.0])
    dist = float(rng.uniform(0.08, 0.12))
    yaw = math.atan2(d[1], d[0])
    stick_z = 0.012
    grip_h = 0.06  # the shaft runs this far from the grasp point (TCP) down to the head
    # The stick's head (1 cm radius) starts 2 cm behind the puck.
    start_pos = np.r_[xy, 0.0] - (puck.radius + 0.03) * d + [0, 0, stick_z + grip_h]
    start = _top_down(start_pos, yaw)
    goal = _top_down(np.r_[xy, 0.0] + (dist - puck.radius - 0.02) * d + [0, 0, stick_z + grip_h], yaw)
    stick = ObjectInfo("stick", "rigid", "stick", np.r_[start_pos[:2], stick_z], 0.01, 0.1, True,
                       dict(length=0.2, grip_height=grip_h))
    task = {"select": {"object": "puck"},
            "target": {"transform": {"translation": (dist * d).tolist(), "rotation_rpy": [0, 0, 0],
                                     "about": "centroid"}},
            "gripper": {"openness": 0.0, "pregrasp": "stick"},
            "success": {"kind": "points_within", "threshold_m": 0.03, "fraction": 0.8}}
    return Layout(spec, [puck, stick], start, 0.35, task, dict(direction=d.tolist(), distance=dist),
                  needed=[goal], grasp=dict(kind="child", body="stick"))


_BUILDERS = {
    "push_box": lambda rng: _rigid_push(rng, "box", "box"),
    "push_book": lambda rng: _rigid_push(rng, "book", "book"),
    "close_drawer": _close_drawer,
    "open_door": _open_door,
    "fold_cloth": _fold_cloth,
    "place_soft": _place_soft,
    "sweep_tool": _sweep_tool,
}


def _add_held_stick(spec: mujoco.MjSpec, info: ObjectInfo) -> None:
    """The T-shaped stick as a rigid child of the 2F-85 root: a shaft held at the TCP pointing down along the
    fingers, and a `length` head bar `grip_height` below the TCP across the sweep direction (along the closing
    axis), which sweeps along the table."""
    from pointworld.robots.assets import GRIPPER_ROOT_BODY, GRIPPER_TCP_OFFSET

    root = spec.body(ARM_PREFIX + GRIPPER_ROOT_BODY)
    length, h = info.extra["length"], info.extra["grip_height"]
    body = root.add_body(name="stick", pos=[0, 0, GRIPPER_TCP_OFFSET])
    # Shaft: from the grasp point straight down along the fingers' axis (+z of the root) to the head.
    body.add_geom(name="stick_shaft", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.007, h / 2, 0],
                  pos=[0, 0, h / 2], rgba=[0.55, 0.35, 0.2, 1], density=300)
    # Head: a bar across the sweep direction (the root's y axis is the closing axis, perpendicular to it).
    body.add_geom(name="stick_head", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.01, length / 2, 0],
                  pos=[0, 0, h], quat=[0.7071068, 0.7071068, 0, 0], rgba=[0.3, 0.3, 0.35, 1], density=300)


def _compile(layout: Layout, rng: np.random.Generator, family: str) -> ArmEnv:
    spec = layout.spec
    add_panda(spec, ARM_BASE)
    if layout.grasp is not None and layout.grasp["kind"] == "child":
        _add_held_stick(spec, layout.infos[-1])
    cams = add_task_cameras(spec, rng)
    model = spec.compile()
    data = mujoco.MjData(model)
    env = ArmEnv(model, data, layout.infos, cams, family, layout.facts)
    if layout.grasp is not None and layout.grasp["kind"] == "child":
        _exclude_gripper_contacts(env, "stick")
    for o in layout.infos:
        if o.kind == "articulated":
            data.qpos[model.joint(o.extra["joint"]).qposadr[0]] = o.extra["qpos0"]
    return env


def _exclude_gripper_contacts(env: ArmEnv, body: str) -> None:
    """No contacts between the held body and the robot (it is held by a perfect grasp): the held body's geoms
    get contype HELD_BIT and the robot's ROBOT_BIT, both still colliding with the table and free objects (bit 1)."""
    m = env.model
    b = m.body(body).id
    robot = set(env.arm.robot_bodies.tolist())
    for g in range(m.ngeom):
        owner = int(m.geom_bodyid[g])
        if owner == b:
            m.geom_contype[g], m.geom_conaffinity[g] = HELD_BIT, 1
        elif owner in robot and m.geom_contype[g]:
            m.geom_contype[g], m.geom_conaffinity[g] = ROBOT_BIT, 1


def rng_for(family: str, seed: int, index: int, attempt: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), FAMILIES.index(family), int(index), int(attempt)]))


def _check_family(family: str) -> None:
    if family not in FAMILIES:
        raise ValueError(f"scene.family: unknown family {family!r}; known: {list(FAMILIES)}")


def _layout(family: str, seed: int, index: int) -> tuple[Layout, np.random.Generator, int]:
    """The first feasible layout of configuration `index` (its generator and attempt number)."""
    ik = PandaIK(_base_pose())
    for attempt in range(MAX_ATTEMPTS):
        rng = rng_for(family, seed, index, attempt)
        layout = _BUILDERS[family](rng)
        poses = np.stack([layout.start] + layout.needed)
        res = ik.solve(poses, HOME_Q, 200)
        if res.reached.all():
            return layout, rng, attempt
    raise ValueError(f"scene: no kinematically feasible configuration of {family} (seed {seed}, index {index}) "
                     f"in {MAX_ATTEMPTS} attempts")


def _base_pose() -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = ARM_BASE
    return T


def make_env(family: str, seed: int = 0, index: int = 0) -> ArmEnv:
    """The task scene of configuration `index` of `family` (seed `seed`), settled at its start state."""
    _check_family(family)
    if not 0 <= int(index):
        raise ValueError(f"scene.index: must be >= 0, got {index}")
    layout, rng, attempt = _layout(family, seed, index)
    env = _compile_with_grasp(layout, rng, family)
    env.facts.update(attempt=attempt, seed=int(seed), index=int(index))
    q = env.ik.solve(layout.start, HOME_Q, 200).q
    env.set_configuration(q, layout.openness)
    if layout.grasp is not None and layout.grasp["kind"] == "connect":
        _activate_connects(env, layout)
    env.settle(SETTLE_SECONDS)
    env.start_scene = env.capture()
    env.start_capture = env.last_capture
    env.task_dict = _task_dict(family, seed, index, layout)
    return env


def _compile_with_grasp(layout: Layout, rng: np.random.Generator, family: str) -> ArmEnv:
    """Compile, with `connect` equality slots for held flex nodes (inactive until _activate_connects)."""
    if layout.grasp is not None and layout.grasp["kind"] == "connect":
        from pointworld.robots.assets import GRIPPER_ROOT_BODY

        for b in layout.grasp["bodies"]:
            eq = layout.spec.add_equality(name=f"hold_{b}", type=mujoco.mjtEq.mjEQ_CONNECT,
                                          objtype=mujoco.mjtObj.mjOBJ_BODY, name1=ARM_PREFIX + GRIPPER_ROOT_BODY,
                                          name2=b)
            eq.active = False
            eq.solref = [0.02, 1.0]
    return _compile(layout, rng, family)


def _activate_connects(env: ArmEnv, layout: Layout) -> None:
    """Anchor each held node where it should hang under the TCP: its current offset from the TCP, kept."""
    m, d = env.model, env.data
    mujoco.mj_forward(m, d)
    root = env.arm.root_body
    R, p = d.xmat[root].reshape(3, 3), d.xpos[root]
    tcp = env.tcp_pose()
    nodes = [m.body(b).id for b in layout.grasp["bodies"]]
    node_pos = np.stack([d.xpos[b] for b in nodes])
    # Hang the nodes' centroid at the TCP (the grasp point), keeping their spread.
    shift = tcp[:3, 3] - node_pos.mean(axis=0)
    for b, x in zip(layout.grasp["bodies"], node_pos):
        eid = m.equality(f"hold_{b}").id
        m.eq_data[eid, 0:3] = R.T @ (x + shift - p)  # anchor in the gripper root frame
        m.eq_data[eid, 3:6] = 0.0  # the node body's origin
        d.eq_active[eid] = 1
    m.eq_active0[[m.equality(f"hold_{b}").id for b in layout.grasp["bodies"]]] = 1


def _task_dict(family: str, seed: int, index: int, layout: Layout) -> dict:
    out = {"name": f"{family}_{seed}_{index}", "scene": {"family": family, "seed": int(seed), "index": int(index)}}
    out.update(layout.task)
    return out


def default_task(family: str, seed: int = 0, index: int = 0) -> Task:
    """The benchmark task of configuration `index` of `family` (without building the MuJoCo scene)."""
    _check_family(family)
    layout, _, _ = _layout(family, seed, index)
    return task_from_dict(_task_dict(family, seed, index, layout))


def judge_success(env: ArmEnv, task: Task) -> tuple[bool, dict]:
    """Whether the task is done in the env's current state, judged by the simulator, and what was measured.

    points_within: the task points (selected on the env's start capture) are followed to where they are now
    (their body / flex attachments); success when at least `fraction` of them lie within `threshold_m` of
    their targets. joint_within: |joint value - target| <= threshold.
    """
    s = task.success
    if s.kind == "joint_within":
        value = env.joint_value(s.joint)
        err = abs(value - s.target)
        return bool(err <= s.threshold), {"joint": s.joint, "value": value, "target": s.target, "error": err}
    scene, ids = env.start_scene
    idx, targets = resolve_task(task, scene, ids, env.object_names, env.start_capture.views)
    a = env.start_capture.assignment
    sub = PointAssignment(a.body[idx], a.local[idx], a.flex_verts[idx], a.flex_weights[idx], a.flex_offset[idx])
    now = env.point_positions(sub)
    err = np.linalg.norm(now - targets, axis=-1)
    frac = float((err <= s.threshold_m).mean())
    return bool(frac >= s.fraction), {"fraction_within": frac, "mean_error": float(err.mean()),
                                      "median_error": float(np.median(err)), "num_points": int(len(idx))}
