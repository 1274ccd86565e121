"""Robot descriptions (MJCF) of the Franka Panda and the Robotiq 2F-85, from robosuite's asset folder.

robosuite 1.5.2 (MIT licence) ships real meshes for both robots inside its wheel; it is installed with
`--no-deps` and used purely as a file source: we never `import robosuite` (its dependencies are absent).
Files used, relative to `<robosuite>/models/assets/`:

    grippers/robotiq_gripper_85.xml   + grippers/meshes/robotiq_85_gripper/*.stl
    robots/panda/robot.xml            + robots/panda/meshes/*.stl, robots/panda/obj_meshes/*/*.obj

Fix-ups applied when loading (so the specs compile from any working directory and attach cleanly):

- every mesh `file` becomes an absolute path; the 2F-85 gets `<compiler angle="radian"/>` (robosuite
  merges it into a radian model; alone, MuJoCo would read its joint ranges as degrees);
- the 2F-85 file declares the mesh name `robotiq_arg2f_base_link` twice; the second declaration points
  at `robotiq_arg2f_base_link_vis.stl`, which the wheel does not ship (only a .dae), so it is dropped and
  both base geoms (`hand_visual`, `hand_collision`) use the first, `robotiq_arg2f_base_link.stl`;
- the 2F-85's two soft coupling tendons (which do not close the four-bar linkage) are replaced by
  equality constraints that do: a `connect` per finger joins the inner knuckle's tip to the inner
  finger's pivot, and a joint equality mirrors the right outer knuckle onto `finger_joint`;
- collision geoms (group 0) and marker sites move to group 3, which MuJoCo does not draw by default,
  so renders and segmentation show the visual meshes only (group 1); contacts are unchanged;
- each finger joint gets armature 0.005 (reflected inertia of the geared drive), which keeps the stiff
  position servo stable at a 2 ms step with the default Euler integrator;
- its two position actuators become one, `fingers`, driving `finger_joint`; the force/torque sensors
  and the Panda's torque motors are dropped (simulation code adds its own control).

The 2F-85 as loaded here (`gripper_2f85_spec`):

    root body   `robotiq_85_adapter_link` (its frame is the flange mount; +z points towards the fingers;
                the grasp centre, body `eef` / site `grip_site`, sits at +0.145 m along z)
    joints      (MJCF order = qpos order) finger_joint, left_inner_finger_joint, left_inner_knuckle_joint,
                right_outer_knuckle_joint, right_inner_finger_joint, right_inner_knuckle_joint
                (all hinges; finger_joint in [0, 0.8] rad, 0 = open, 0.8 = closed)
    actuator    `fingers`: position servo on finger_joint, ctrlrange [0, 0.8]
    openness    1 = fully open, 0 = fully closed; ctrl = FINGER_CLOSED * (1 - openness), and
                `pointworld.robots.embodiments` tabulates the full joint vector against openness.

Attaching the free-floating gripper into another scene (what simulation code does)::

    scene = mujoco.MjSpec()                      # your scene
    mount = scene.worldbody.add_body(name="gripper_mount", pos=[0, 0, 0.5], mocap=True)
    frame = mount.add_frame()
    g = gripper_2f85_spec()
    frame.attach_body(g.body(GRIPPER_ROOT_BODY), "g_", "")   # names get the prefix "g_"
    model = scene.compile()   # joints g_finger_joint, ...; actuator g_fingers; equalities come along
    # the root body g_robotiq_85_adapter_link is welded to the mocap body: move it by data.mocap_pos/quat.
    # For a dynamic free-floating gripper use free_2f85_spec() instead and attach its root body the same
    # way under a non-mocap frame of the worldbody; qpos of its free joint `g_gripper_free` is then the pose.

`free_2f85_spec()` is the same gripper with a free joint on its root body, so its qpos is
[x, y, z, qw, qx, qy, qz, <6 finger joints>]. `panda_2f85_spec()` is the Panda (base at the world
origin, 7 hinge joints joint1..joint7) with the gripper attached at the flange body `right_hand`,
so its qpos is [joint1..joint7, <6 finger joints>].
"""

from __future__ import annotations

import importlib.util
import xml.etree.ElementTree as ET
from functools import cache
from pathlib import Path

import mujoco

GRIPPER_ROOT_BODY = "robotiq_85_adapter_link"
"""Root body of the 2F-85 (flange mount frame)."""
GRIPPER_JOINTS: tuple[str, ...] = (
    "finger_joint",
    "left_inner_finger_joint",
    "left_inner_knuckle_joint",
    "right_outer_knuckle_joint",
    "right_inner_finger_joint",
    "right_inner_knuckle_joint",
)
"""2F-85 hinge joints in MJCF (= qpos) order."""
GRIPPER_ACTUATOR = "fingers"
"""Position actuator on finger_joint; ctrl 0 = open, FINGER_CLOSED = closed."""
FINGER_CLOSED = 0.8
"""finger_joint angle (rad) of the fully closed gripper; 0 is fully open."""
GRIPPER_TCP_OFFSET = 0.145
"""Distance (m) along the root body's +z from the mount to the grasp centre between the fingertips."""
GRIPPER_LINKS: tuple[str, ...] = (
    "robotiq_85_adapter_link",
    "left_outer_knuckle",
    "left_inner_finger",
    "left_inner_knuckle",
    "right_outer_knuckle",
    "right_inner_finger",
    "right_inner_knuckle",
)
"""Bodies of the 2F-85 that carry geometry (its links)."""
VISUAL_GROUP = 1
"""Geom group of the robots' visual meshes (what cameras see; robot points and masks use these)."""
COLLISION_GROUP = 3
"""Geom group of the robots' collision geoms and sites after loading (hidden in default renders)."""
PANDA_JOINTS: tuple[str, ...] = tuple(f"joint{i}" for i in range(1, 8))
"""Panda arm hinge joints, base to flange."""
PANDA_FLANGE_BODY = "right_hand"
"""Panda body at the flange, where the gripper's root body is attached."""

# In the inner knuckle's frame, the point where it meets the inner finger's pivot: the inner knuckle is
# parallel to the outer knuckle, whose inner-finger pivot sits at (0, 0.0376, 0.043) in its own frame.
_INNER_KNUCKLE_TIP = (0.0, 0.0376, 0.043)
# The same point in the inner finger's frame: outer->inner knuckle pivot offset, expressed in the knuckle
# frame (the knuckles are 180 deg about z from the adapter on the left side, identity on the right).
_INNER_FINGER_ANCHOR = (0.0, -0.0179, 0.00652)


def robosuite_assets_dir() -> Path:
    """`<site-packages>/robosuite/models/assets`, located without importing robosuite."""
    spec = importlib.util.find_spec("robosuite")
    if spec is None or not spec.submodule_search_locations:
        raise FileNotFoundError(
            "robosuite is not installed; it is the robot asset source (pip install --no-deps robosuite==1.5.2)"
        )
    path = Path(list(spec.submodule_search_locations)[0]) / "models" / "assets"
    if not path.is_dir():
        raise FileNotFoundError(f"robosuite asset folder not found at {path}")
    return path


def gripper_2f85_xml_path() -> Path:
    return robosuite_assets_dir() / "grippers" / "robotiq_gripper_85.xml"


def panda_xml_path() -> Path:
    return robosuite_assets_dir() / "robots" / "panda" / "robot.xml"


def _absolute_mesh_files(root: ET.Element, base_dir: Path) -> None:
    for mesh in root.iter("mesh"):
        file = mesh.get("file")
        if file is not None and not Path(file).is_absolute():
            mesh.set("file", str((base_dir / file).resolve()))


def _hide_collision_geoms_and_sites(root: ET.Element) -> None:
    """Collision geoms (group 0) and marker sites go to group COLLISION_GROUP, which MuJoCo does not draw
    by default, so renders (and segmentation) show only the visual meshes; collisions are unaffected."""
    for geom in root.iter("geom"):
        if geom.get("group", "0") == "0":
            geom.set("group", str(COLLISION_GROUP))
    for site in root.iter("site"):
        site.set("group", str(COLLISION_GROUP))


def _load_robosuite_xml(path: Path) -> ET.Element:
    """Parse a robosuite MJCF with absolute mesh paths and its collision geoms and sites hidden."""
    root = ET.parse(path).getroot()
    _absolute_mesh_files(root, path.parent)
    _hide_collision_geoms_and_sites(root)
    return root


@cache
def _gripper_xml() -> str:
    """The fixed-up 2F-85 MJCF text (see the module docstring)."""
    root = _load_robosuite_xml(gripper_2f85_xml_path())
    asset = root.find("asset")
    # Drop later declarations of a repeated mesh name (the repeated one names a file that is not shipped).
    seen: set[str] = set()
    for mesh in asset.findall("mesh"):
        name = mesh.get("name")
        if name in seen:
            asset.remove(mesh)
        seen.add(name)
    # robosuite merges this file into a model that declares radians; alone it would default to degrees.
    compiler = root.find("compiler")
    if compiler is None:
        compiler = ET.Element("compiler")
        root.insert(0, compiler)
    compiler.set("angle", "radian")
    # Geared finger drive: armature keeps the stiff servo stable with any integrator at dt = 2 ms.
    for joint in root.iter("joint"):
        joint.set("armature", "0.005")
    # Replace soft tendons, twin actuators and sensors (see module docstring).
    for tag in ("tendon", "actuator", "sensor"):
        for el in root.findall(tag):
            root.remove(el)
    eq = ET.SubElement(root, "equality")
    for side in ("left", "right"):
        ET.SubElement(
            eq,
            "connect",
            name=f"{side}_four_bar",
            body1=f"{side}_inner_knuckle",
            body2=f"{side}_inner_finger",
            anchor=" ".join(map(str, _INNER_KNUCKLE_TIP)),
            solref="0.005 1",
        )
    ET.SubElement(
        eq,
        "joint",
        name="mirror_fingers",
        joint1="right_outer_knuckle_joint",
        joint2="finger_joint",
        polycoef="0 1 0 0 0",
        solref="0.005 1",
    )
    act = ET.SubElement(root, "actuator")
    ET.SubElement(
        act,
        "position",
        name=GRIPPER_ACTUATOR,
        joint="finger_joint",
        kp="20",
        kv="1",
        ctrlrange=f"0 {FINGER_CLOSED}",
        forcerange="-5 5",
    )
    return ET.tostring(root, encoding="unicode")


def gripper_2f85_spec() -> mujoco.MjSpec:
    """A fresh MjSpec of the Robotiq 2F-85 alone, root body fixed to the world (no free joint)."""
    return mujoco.MjSpec.from_string(_gripper_xml())


def free_2f85_spec() -> mujoco.MjSpec:
    """The 2F-85 with a free joint `gripper_free` on its root body: qpos [x,y,z,qw,qx,qy,qz, 6 fingers]."""
    spec = gripper_2f85_spec()
    spec.body(GRIPPER_ROOT_BODY).add_freejoint(name="gripper_free")
    return spec


@cache
def _panda_xml() -> str:
    root = _load_robosuite_xml(panda_xml_path())
    for el in root.findall("actuator"):
        root.remove(el)
    return ET.tostring(root, encoding="unicode")


def panda_2f85_spec() -> mujoco.MjSpec:
    """The DROID embodiment: Panda with the 2F-85 attached at the flange body `right_hand`.

    qpos = [joint1..joint7, finger_joint, left_inner_finger_joint, left_inner_knuckle_joint,
    right_outer_knuckle_joint, right_inner_finger_joint, right_inner_knuckle_joint]; names are unprefixed.
    The two MJCF files are merged as XML (rather than MjSpec.attach with an empty prefix, which MuJoCo warns
    may not save back to XML), so `to_xml()` of the result works.
    """
    return mujoco.MjSpec.from_string(_panda_2f85_xml())


@cache
def _panda_2f85_xml() -> str:
    panda = ET.fromstring(_panda_xml())
    gripper = ET.fromstring(_gripper_xml())
    flange = next(b for b in panda.iter("body") if b.get("name") == PANDA_FLANGE_BODY)
    flange.append(gripper.find("worldbody").find("body"))
    panda.find("asset").extend(list(gripper.find("asset")))
    for tag in ("equality", "actuator"):
        panda.append(gripper.find(tag))
    return ET.tostring(panda, encoding="unicode")
