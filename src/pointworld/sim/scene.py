"""Procedural MuJoCo scenes: a table, a random mix of objects, the free-floating 2F-85 and three cameras.

`build_scene(category, rng)` returns a compiled `SimScene`. The gripper's root body has a free joint (so
its qpos is the "free_2f85" layout) and is welded to a mocap body `gripper_target`: scripts move the
target, the weld drags the gripper along and contacts push back, so the gripper can push, grasp and drag.
The table top is the plane z = 0; the robot side (where cameras stand) is -x.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from pointworld.robots import assets
from pointworld.sim import objects
from pointworld.sim.objects import ObjectInfo

CATEGORIES: tuple[str, ...] = ("rigid", "articulated", "deformable", "tool", "negative")
"""Clip categories: what the scripted interaction does (negative = free-space motion, nothing touched)."""
RIGID_SHAPES: tuple[str, ...] = ("box", "cylinder", "sphere", "capsule", "mug", "book")
TIMESTEP = 0.002
"""Physics step (s)."""
IMAGE_WIDTH, IMAGE_HEIGHT = 320, 180
GRIPPER_PREFIX = "g_"
GRIPPER_ROOT = GRIPPER_PREFIX + assets.GRIPPER_ROOT_BODY
GRIPPER_FREE_JOINT = GRIPPER_PREFIX + "gripper_free"
TABLE_HALF = (0.4, 0.45, 0.02)
"""Table slab half extents; its top is z = 0."""
WORKSPACE_LOW = np.array([-0.42, -0.47, -0.05])
WORKSPACE_HIGH = np.array([0.42, 0.47, 0.6])
"""World-frame box that scene points must lie in at t = 0 (drops far background)."""


@dataclass
class SimScene:
    """A compiled scene and what scripts and recorders need to know about it.

    model/data: MuJoCo; objects: the movable things (rigid bodies, articulated parts, flexes);
    category: the clip category it was built for; cameras: camera names in the model;
    gripper_bodies: body ids of the gripper's links; palm_bodies / finger_bodies: their split for the
    contact indicators of equation 1; gripper_qpos_adr: qpos addresses of [free joint (7), 6 finger joints].
    """

    model: mujoco.MjModel
    data: mujoco.MjData
    objects: list[ObjectInfo]
    category: str
    cameras: list[str]
    gripper_bodies: np.ndarray
    palm_bodies: np.ndarray
    finger_bodies: np.ndarray
    gripper_qpos_adr: np.ndarray
    actuator: int
    mocap: int
    facts: dict = field(default_factory=dict)

    def object(self, name: str) -> ObjectInfo:
        for o in self.objects:
            if o.name == name:
                return o
        raise KeyError(name)


def _base_xml(flex_xml: str) -> str:
    return f"""<mujoco model="pointworld_scene">
  <compiler angle="radian"/>
  <option timestep="{TIMESTEP}" cone="elliptic" impratio="5"/>
  <visual><global offwidth="{IMAGE_WIDTH}" offheight="{IMAGE_HEIGHT}"/><quality shadowsize="0"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5"/></visual>
  <worldbody>
    <light name="top" pos="0 0 1.5" dir="0 0 -1" diffuse="0.5 0.5 0.5" castshadow="false"/>
    {flex_xml}
  </worldbody>
</mujoco>"""


def _sample_xy(rng: np.random.Generator, radius: float, taken: list[tuple[np.ndarray, float]],
               low=(-0.2, -0.22), high=(0.18, 0.22), tries: int = 60) -> np.ndarray | None:
    """A table position at least `radius` + the others' radii (+ 1 cm) away from every taken one."""
    for _ in range(tries):
        xy = rng.uniform(low, high)
        if all(np.linalg.norm(xy - p) > radius + r + 0.01 for p, r in taken):
            return xy
    return None


def _plan_contents(category: str, rng: np.random.Generator) -> dict:
    """Which objects a scene of `category` contains (a random mix, always including what the script needs)."""
    plan = dict(n_rigid=int(rng.integers(2, 5)), drawer=False, door=False, cloth=False, soft=False)
    if category == "articulated":
        plan["drawer" if rng.random() < 0.5 else "door"] = True
        plan["n_rigid"] = int(rng.integers(1, 3))
    elif category == "deformable":
        plan["cloth" if rng.random() < 0.6 else "soft"] = True
        plan["n_rigid"] = int(rng.integers(1, 3))
    elif category == "tool":
        plan["n_rigid"] = int(rng.integers(2, 4))
    else:
        # Rigid and negative scenes sometimes hold furniture or deformables too, for variety.
        for key, p in (("drawer", 0.15), ("door", 0.1), ("cloth", 0.15), ("soft", 0.1)):
            plan[key] = bool(rng.random() < p)
    return plan


def build_scene(category: str, rng: np.random.Generator) -> SimScene:
    """Build and compile a random scene for a clip of `category` (one of CATEGORIES)."""
    if category not in CATEGORIES:
        raise ValueError(f"category: expected one of {CATEGORIES}, got {category!r}")
    plan = _plan_contents(category, rng)
    taken: list[tuple[np.ndarray, float]] = []
    infos: list[ObjectInfo] = []
    flex_xml = []
    # Furniture stands at the back (+x) of the table, facing the robot side (-x).
    furniture: dict[str, np.ndarray] = {}
    for kind in ("drawer", "door"):
        if plan[kind]:
            xy = _sample_xy(rng, 0.15, taken, low=(0.16, -0.22), high=(0.24, 0.22))
            if xy is not None:
                furniture[kind] = xy
                taken.append((xy, 0.15))
    spec_later: list = []
    if plan["cloth"]:
        xy = _sample_xy(rng, 0.13, taken, low=(-0.12, -0.15), high=(0.08, 0.15))
        if xy is not None:
            xml, facts = objects.cloth_xml("cloth", xy, 0.004, float(rng.uniform(-0.5, 0.5)), rng)
            flex_xml.append(xml)
            taken.append((xy, facts["half_size"] * 1.4))
            infos.append(ObjectInfo("cloth", "deformable", "cloth", np.r_[xy, 0.004], 0.003, facts["half_size"] * 1.4,
                                    True, facts))
    if plan["soft"]:
        xy = _sample_xy(rng, 0.05, taken)
        if xy is not None:
            xml, facts = objects.soft_xml("soft", xy, rng)
            flex_xml.append(xml)
            taken.append((xy, 0.05))
            infos.append(ObjectInfo("soft", "deformable", "soft", np.r_[xy, facts["center_z"]], facts["half_size"],
                                    facts["half_size"] * 1.5, True, facts))
    spec = base_spec("\n".join(flex_xml))
    add_table(spec, rng)
    for kind, builder in (("drawer", objects.add_drawer), ("door", objects.add_door)):
        if kind in furniture:
            infos.append(builder(spec, kind, furniture[kind], float(rng.uniform(-0.35, 0.35)), rng))
    shapes = list(RIGID_SHAPES)
    for i in range(plan["n_rigid"]):
        shape = str(rng.choice(shapes))
        if category == "tool" and i == 0:
            shape = "capsule"  # a graspable stick used as the tool
        xy = _sample_xy(rng, 0.06, taken)
        if xy is None:
            continue
        info = objects.add_rigid(spec, f"obj{i}", shape, xy, 0.0, float(rng.uniform(-np.pi, np.pi)), rng)
        taken.append((xy, info.radius))
        infos.append(info)
        spec_later.append(info)
    # Stacking: sometimes put a small object on top of a box or book.
    flat = [o for o in spec_later if o.shape in ("box", "book")]
    if flat and rng.random() < 0.35:
        base = flat[0]
        shape = str(rng.choice(["box", "cylinder"]))
        xy = base.pos[:2] + rng.normal(0, 0.005, 2)
        top = objects.add_rigid(spec, "stacked", shape, xy, 2 * base.half_height + 0.001,
                                float(rng.uniform(-np.pi, np.pi)), rng)
        top.extra["on"] = base.name
        infos.append(top)
    return finish_scene(spec, infos, category, rng)


def base_spec(flex_xml: str = "") -> mujoco.MjSpec:
    """An empty scene spec (options, lights, offscreen buffer) holding the given flexcomp MJCF text."""
    return mujoco.MjSpec.from_string(_base_xml(flex_xml))


def finish_scene(spec: mujoco.MjSpec, infos: list[ObjectInfo], category: str, rng: np.random.Generator) -> SimScene:
    """Add the gripper and the three randomised cameras to a spec holding the objects, and compile it."""
    from pointworld.sim.cameras import add_cameras  # local: cameras is a sibling that needs no scene state

    _add_gripper(spec)
    cams = add_cameras(spec, rng)
    model = spec.compile()
    data = mujoco.MjData(model)
    return _wrap(model, data, infos, category, cams)


def add_table(spec: mujoco.MjSpec, rng: np.random.Generator) -> None:
    """The table slab (static body `table`, geom `table_top`) with its top at z = 0."""
    table = spec.worldbody.add_body(name="table", pos=[0, 0, -TABLE_HALF[2]])
    table.add_geom(name="table_top", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(TABLE_HALF),
                   rgba=[*(rng.uniform(0.45, 0.75) * np.array([1.0, 0.9, 0.75])), 1.0], friction=[0.8, 0.005, 0.0001])


def _add_gripper(spec: mujoco.MjSpec) -> None:
    """Attach the free 2F-85 (root body with free joint) and a mocap target welded to its root."""
    frame = spec.worldbody.add_frame(pos=[0, 0, 0.5])
    gripper = assets.free_2f85_spec()
    for body in gripper.bodies:
        body.gravcomp = 1.0  # the weld then only has to resist contacts, not gravity
    frame.attach_body(gripper.body(assets.GRIPPER_ROOT_BODY), GRIPPER_PREFIX, "")
    spec.worldbody.add_body(name="gripper_target", pos=[0, 0, 0.5], mocap=True)
    weld = spec.add_equality(name="gripper_weld", type=mujoco.mjtEq.mjEQ_WELD, objtype=mujoco.mjtObj.mjOBJ_BODY,
                             name1="gripper_target", name2=GRIPPER_ROOT)
    # data = [anchor (3), relative position (3), relative quaternion (4), torque scale]: frames coincide.
    data = np.zeros(len(weld.data))
    data[6], data[10] = 1.0, 1.0
    weld.data = data
    # A compliant weld: stiff enough to track the scripted pose, soft enough that contacts are not
    # overpowered (a rigid weld can press objects through the table).
    weld.solref = [0.03, 1.0]


def _wrap(model, data, infos, category, cams) -> SimScene:
    root = model.body(GRIPPER_ROOT).id
    gripper_bodies = np.array([b for b in range(model.nbody) if _has_ancestor(model, b, root)], dtype=np.int64)
    palm = np.array([root], dtype=np.int64)
    fingers = gripper_bodies[gripper_bodies != root]
    jnt = model.joint(GRIPPER_FREE_JOINT)
    adr = [int(jnt.qposadr[0]) + k for k in range(7)]
    for name in assets.GRIPPER_JOINTS:
        adr.append(int(model.joint(GRIPPER_PREFIX + name).qposadr[0]))
    # Start each articulated part at its sampled opening.
    for o in infos:
        if o.kind == "articulated":
            data.qpos[model.joint(o.extra["joint"]).qposadr[0]] = o.extra["qpos0"]
    mujoco.mj_forward(model, data)
    actuator = int(model.actuator(GRIPPER_PREFIX + assets.GRIPPER_ACTUATOR).id)
    mocap = int(model.body("gripper_target").mocapid[0])
    return SimScene(model, data, infos, category, cams, gripper_bodies, palm, fingers, np.array(adr, dtype=np.int64),
                    actuator, mocap)


def _has_ancestor(model: mujoco.MjModel, body: int, ancestor: int) -> bool:
    while body > 0:
        if body == ancestor:
            return True
        body = int(model.body_parentid[body])
    return False
