"""Procedural objects added to an MjSpec: rigid shapes, compound objects, articulated furniture, deformables.

Every builder takes the parent spec/body, a name and a `numpy.random.Generator`, and returns an
`ObjectInfo` that says what the scripted interactions need to know (where it is, how big, where its
handle is). Sizes are metres, masses kilograms. The table top is the plane z = 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from pointworld.geometry.se3 import rotation_z

GEOM = mujoco.mjtGeom


@dataclass
class ObjectInfo:
    """What a script needs to know about one object.

    name: body (or flex) name; kind: 'rigid', 'articulated' or 'deformable'; shape: builder name;
    pos: (3,) world position of the body frame at build time; half_height: half of its vertical extent;
    radius: half of its largest horizontal extent; graspable: fits between the 2F-85's fingers (width
    < 7.5 cm along extra['grasp_axis_yaw'], the horizontal direction to close along); extra:
    builder-specific facts (handle positions, joint names, axes), JSON-serialisable.
    """

    name: str
    kind: str
    shape: str
    pos: np.ndarray
    half_height: float
    radius: float
    graspable: bool
    extra: dict = field(default_factory=dict)


def yaw_quat(yaw: float) -> list[float]:
    """wxyz quaternion (as a list, for MjSpec) of a rotation by `yaw` radians about world z."""
    return [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


def random_rgba(rng: np.random.Generator) -> list[float]:
    """A saturated random colour, so objects stand out from each other and the table."""
    hue = rng.uniform(0, 1)
    k = (np.array([5.0, 3.0, 1.0]) + hue * 6) % 6
    rgb = 1 - rng.uniform(0.55, 0.9) * np.clip(np.minimum(k, 4 - k), 0, 1)
    return [float(c) for c in rgb * rng.uniform(0.6, 1.0)] + [1.0]


def _friction(rng: np.random.Generator) -> list[float]:
    return [float(rng.uniform(0.6, 1.2)), 0.005, 0.0001]


def add_rigid(
    spec: mujoco.MjSpec, name: str, shape: str, xy: np.ndarray, z0: float, yaw: float, rng: np.random.Generator
) -> ObjectInfo:
    """A free rigid body of `shape` in {'box', 'cylinder', 'sphere', 'capsule', 'mug', 'book'} whose lowest
    point rests at height z0 above (x, y)."""
    quat = yaw_quat(yaw)
    density = rng.uniform(300, 900)
    rgba = random_rgba(rng)
    geoms: list[dict] = []
    if shape == "box":
        h = rng.uniform([0.018, 0.018, 0.018], [0.04, 0.04, 0.035])
        geoms.append(dict(type=GEOM.mjGEOM_BOX, size=h))
        half_height, radius, width = h[2], float(np.hypot(h[0], h[1])), 2 * min(h[0], h[1])
        close_y = h[1] < h[0]  # close across the narrower side
    elif shape == "cylinder":
        r, hh = rng.uniform(0.018, 0.032), rng.uniform(0.02, 0.045)
        geoms.append(dict(type=GEOM.mjGEOM_CYLINDER, size=[r, hh, 0]))
        half_height, radius, width = hh, r, 2 * r
        close_y = False
    elif shape == "sphere":
        r = rng.uniform(0.02, 0.032)
        geoms.append(dict(type=GEOM.mjGEOM_SPHERE, size=[r, 0, 0]))
        half_height, radius, width = r, r, 2 * r
        close_y = False
    elif shape == "capsule":
        # Lying on its side (axis along body x) so it rolls when pushed.
        r, hl = rng.uniform(0.015, 0.025), rng.uniform(0.025, 0.05)
        geoms.append(dict(type=GEOM.mjGEOM_CAPSULE, size=[r, hl, 0], quat=[0.7071068, 0, 0.7071068, 0]))
        half_height, radius, width = r, hl + r, 2 * r
        close_y = True  # across the capsule's axis
    elif shape == "mug":
        # Compound: a cylinder body and a box handle on its side.
        r, hh = rng.uniform(0.025, 0.032), rng.uniform(0.03, 0.045)
        geoms.append(dict(type=GEOM.mjGEOM_CYLINDER, size=[r, hh, 0]))
        geoms.append(dict(type=GEOM.mjGEOM_BOX, size=[0.008, 0.004, hh * 0.6], pos=[r + 0.008, 0, 0]))
        half_height, radius, width = hh, r + 0.016, 2 * r
        close_y = True  # the handle sticks out along x
    elif shape == "book":
        # Compound: pages (light box) inside a slightly larger coloured cover (three thin boxes).
        hx, hy, hz = rng.uniform(0.05, 0.075), rng.uniform(0.035, 0.05), rng.uniform(0.008, 0.016)
        geoms.append(dict(type=GEOM.mjGEOM_BOX, size=[hx - 0.003, hy, hz - 0.002], pos=[0.003, 0, 0],
                          rgba=[0.95, 0.93, 0.85, 1]))
        geoms.append(dict(type=GEOM.mjGEOM_BOX, size=[hx, hy, 0.002], pos=[0, 0, hz - 0.002]))
        geoms.append(dict(type=GEOM.mjGEOM_BOX, size=[hx, hy, 0.002], pos=[0, 0, -hz + 0.002]))
        geoms.append(dict(type=GEOM.mjGEOM_BOX, size=[0.002, hy, hz], pos=[-hx + 0.002, 0, 0]))
        half_height, radius, width = hz, float(np.hypot(hx, hy)), 2 * hy
        close_y = True  # across the book's shorter side (it lies flat)
    else:
        raise ValueError(f"shape: unknown rigid shape {shape!r}")
    body = spec.worldbody.add_body(name=name, pos=[float(xy[0]), float(xy[1]), float(z0 + half_height)], quat=quat)
    body.add_freejoint(name=f"{name}_free")
    friction = _friction(rng)
    for i, g in enumerate(geoms):
        g.setdefault("rgba", rgba)
        g["size"] = [float(v) for v in np.resize(np.asarray(g["size"], dtype=float), 3)]
        body.add_geom(name=f"{name}_g{i}", density=float(density), friction=friction, **g)
    info = ObjectInfo(name, "rigid", shape, np.array(body.pos, dtype=float), float(half_height), float(radius),
                      bool(width < 0.075))
    info.extra["geom_sizes"] = [list(map(float, g["size"])) for g in geoms]
    info.extra["yaw_body"] = float(yaw)
    # World angle of the horizontal direction the fingers should close along, and the width there.
    info.extra["grasp_axis_yaw"] = float(yaw + (np.pi / 2 if close_y else 0.0))
    info.extra["grasp_width"] = float(width)
    return info


def _static_box(body, name: str, size, pos, rgba) -> None:
    body.add_geom(name=name, type=GEOM.mjGEOM_BOX, size=[float(s) for s in size], pos=[float(p) for p in pos],
                  rgba=rgba)


def add_drawer(spec: mujoco.MjSpec, name: str, xy: np.ndarray, yaw: float, rng: np.random.Generator) -> ObjectInfo:
    """A cabinet with one drawer on a slide joint and a bar handle; the drawer opens towards the body's -x.

    The cabinet shell is static (part of the scene); the drawer is the moving part. extra holds the
    handle position (world, at build time), the opening direction and the joint name.
    """
    w, d, h = rng.uniform(0.09, 0.12), rng.uniform(0.09, 0.12), rng.uniform(0.05, 0.07)  # half extents
    t = 0.006
    plinth = 0.03  # raises the drawer so open fingers fit around the handle above the table
    quat = yaw_quat(yaw)
    cab = spec.worldbody.add_body(name=f"{name}_cabinet", pos=[float(xy[0]), float(xy[1]), float(h + plinth)],
                                  quat=quat)
    shell = random_rgba(rng)
    _static_box(cab, f"{name}_plinth", [d * 0.9, w * 0.9, plinth / 2], [0, 0, -h - plinth / 2], shell)
    _static_box(cab, f"{name}_top", [d, w, t], [0, 0, h - t], shell)
    _static_box(cab, f"{name}_bottom", [d, w, t], [0, 0, -h + t], shell)
    _static_box(cab, f"{name}_left", [d, t, h], [0, w - t, 0], shell)
    _static_box(cab, f"{name}_right", [d, t, h], [0, -w + t, 0], shell)
    _static_box(cab, f"{name}_back", [t, w, h], [d - t, 0, 0], shell)
    drawer = cab.add_body(name=name, pos=[0, 0, 0])
    travel = 0.8 * d
    start = float(rng.uniform(0.0, 0.5) * travel)
    drawer.add_joint(name=f"{name}_slide", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[-1, 0, 0], range=[0, travel],
                     damping=float(rng.uniform(0.5, 3.0)), frictionloss=float(rng.uniform(0.05, 0.4)), ref=0.0)
    col = random_rgba(rng)
    iw, ih = w - 2 * t - 0.002, h - 2 * t - 0.004
    _static_box(drawer, f"{name}_front", [t, w - 0.002, h - 0.002], [-d + t, 0, 0], col)
    _static_box(drawer, f"{name}_floor", [d - 2 * t, iw, t / 2], [0, 0, -ih + t / 2], col)
    _static_box(drawer, f"{name}_side_l", [d - 2 * t, t / 2, ih * 0.6], [0, iw - t / 2, -ih * 0.4], col)
    _static_box(drawer, f"{name}_side_r", [d - 2 * t, t / 2, ih * 0.6], [0, -iw + t / 2, -ih * 0.4], col)
    # Bar handle held by two posts, sticking out of the front along -x.
    hx = -d - 0.035
    drawer.add_geom(name=f"{name}_handle", type=GEOM.mjGEOM_CAPSULE, size=[0.006, 0.035, 0], pos=[hx, 0, 0],
                    quat=[0.7071068, 0.7071068, 0, 0], rgba=[0.2, 0.2, 0.2, 1])
    for s in (-1, 1):
        _static_box(drawer, f"{name}_post{s + 1}", [0.016, 0.004, 0.004], [-d - 0.017, s * 0.03, 0],
                    [0.2, 0.2, 0.2, 1])
    R = rotation_z(yaw)[:2, :2]
    handle = np.r_[np.asarray(xy) + R @ np.array([hx - start, 0.0]), h + plinth]
    info = ObjectInfo(name, "articulated", "drawer", np.r_[xy, h + plinth], float(h + plinth), float(np.hypot(w, d)),
                      False)
    info.extra.update(handle=handle.tolist(), open_dir=np.r_[R @ [-1.0, 0.0], 0.0].tolist(), joint=f"{name}_slide",
                      qpos0=start, travel=float(travel), front_x=float(-d), yaw=float(yaw))
    return info


def add_door(spec: mujoco.MjSpec, name: str, xy: np.ndarray, yaw: float, rng: np.random.Generator) -> ObjectInfo:
    """A microwave-style box whose front door swings on a vertical hinge at its +y edge.

    The door starts partly open (angle in extra['qpos0']); its handle sits near the free (-y) edge.
    """
    w, d, h = rng.uniform(0.09, 0.12), rng.uniform(0.08, 0.11), rng.uniform(0.06, 0.08)
    t = 0.006
    quat = yaw_quat(yaw)
    box = spec.worldbody.add_body(name=f"{name}_box", pos=[float(xy[0]), float(xy[1]), float(h)], quat=quat)
    shell = random_rgba(rng)
    _static_box(box, f"{name}_top", [d, w, t], [0, 0, h - t], shell)
    _static_box(box, f"{name}_bottom", [d, w, t], [0, 0, -h + t], shell)
    _static_box(box, f"{name}_left", [d, t, h], [0, w - t, 0], shell)
    _static_box(box, f"{name}_right", [d, t, h], [0, -w + t, 0], shell)
    _static_box(box, f"{name}_back", [t, w, h], [d - t, 0, 0], shell)
    door = box.add_body(name=name, pos=[-d - t, w, 0])
    # Hinge at the +y edge with axis -z, so positive angles swing the free edge outward (towards -x).
    start = float(rng.uniform(0.3, 1.1))
    door.add_joint(name=f"{name}_hinge", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, -1], range=[0, 1.9],
                   damping=float(rng.uniform(0.01, 0.06)), frictionloss=float(rng.uniform(0.002, 0.02)))
    col = random_rgba(rng)
    _static_box(door, f"{name}_panel", [t, w, h - 0.004], [0, -w, 0.002], col)  # clear of the table
    door.add_geom(name=f"{name}_handle", type=GEOM.mjGEOM_CAPSULE, size=[0.006, h * 0.5, 0],
                  pos=[-0.035, -2 * w + 0.02, 0], rgba=[0.2, 0.2, 0.2, 1])
    for s in (-1, 1):
        _static_box(door, f"{name}_post{s + 1}", [0.016, 0.004, 0.004], [-0.018, -2 * w + 0.02, s * h * 0.4],
                    [0.2, 0.2, 0.2, 1])
    hinge_local = np.array([-d - t, w])
    info = ObjectInfo(name, "articulated", "door", np.r_[xy, h], float(h), float(np.hypot(w, d)), False)
    info.extra.update(joint=f"{name}_hinge", qpos0=start, yaw=float(yaw), width=float(2 * w),
                      hinge_local=hinge_local.tolist(), box_xy=np.asarray(xy, dtype=float).tolist(), height=float(h))
    return info


def door_point(info: ObjectInfo, angle: float, along: float, out: float) -> np.ndarray:
    """World point on a door at hinge `angle`: `along` metres from the hinge along the panel and `out` metres
    in front of it (negative = behind), at the door's mid height."""
    yaw = info.extra["yaw"]
    R = rotation_z(yaw)[:2, :2]
    # In the box frame the closed panel runs from the hinge along -y; opening rotates it about -z.
    c, s = np.cos(angle), np.sin(angle)
    along_dir = np.array([-s, -c])  # (0, -1) rotated by -angle
    out_dir = np.array([-c, s])  # outward normal of the panel (closed: -x), rotated by -angle
    p = np.asarray(info.extra["hinge_local"]) + along * along_dir + out * out_dir
    return np.r_[np.asarray(info.extra["box_xy"]) + R @ p, info.extra["height"]]


def cloth_xml(name: str, xy: np.ndarray, z: float, yaw: float, rng: np.random.Generator) -> tuple[str, dict]:
    """MJCF text of a flexcomp cloth (2D triangle grid) lying flat at height z; returns (xml, facts)."""
    n = int(rng.integers(7, 10))
    spacing = float(rng.uniform(0.022, 0.03))
    rgba = random_rgba(rng)
    xml = (
        f'<flexcomp name="{name}" type="grid" count="{n} {n} 1" spacing="{spacing} {spacing} {spacing}" '
        f'pos="{xy[0]} {xy[1]} {z}" euler="0 0 {yaw}" radius="0.003" dim="2" '
        f'mass="{rng.uniform(0.03, 0.08)}" rgba="{" ".join(map(str, rgba))}">'
        f'<edge equality="true" damping="{rng.uniform(0.005, 0.03)}"/>'
        f'<contact selfcollide="none" condim="3" solref="0.01 1" friction="{rng.uniform(0.8, 1.2)} 0.005 0.0001"/>'
        f"</flexcomp>"
    )
    half = (n - 1) * spacing / 2
    return xml, dict(count=n, spacing=spacing, half_size=half)


def soft_xml(name: str, xy: np.ndarray, rng: np.random.Generator) -> tuple[str, dict]:
    """MJCF text of a soft cube (3D flex, trilinear dofs, linear elasticity) resting on the table."""
    edge = float(rng.uniform(0.022, 0.028))
    rgba = random_rgba(rng)
    z = edge + 0.002
    xml = (
        f'<flexcomp name="{name}" type="grid" count="3 3 3" spacing="{edge} {edge} {edge}" '
        f'pos="{xy[0]} {xy[1]} {z}" radius="0.002" dim="3" dof="trilinear" mass="{rng.uniform(0.05, 0.12)}" '
        f'rgba="{" ".join(map(str, rgba))}">'
        f'<edge equality="false" damping="0.05"/>'
        f'<elasticity young="{rng.uniform(6e3, 1.5e4)}" poisson="0.2" damping="0.01"/>'
        f'<contact selfcollide="none" condim="3" solref="0.01 1"/>'
        f"</flexcomp>"
    )
    return xml, dict(half_size=edge, center_z=z)
