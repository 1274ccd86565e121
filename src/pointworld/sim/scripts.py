"""Scripted gripper interactions: waypoint plans for each clip category.

A `Plan` is a list of waypoints (time, grasp-centre position, yaw, openness). Times are seconds relative
to the clip start: negative times are a pre-roll that is simulated but not recorded (approach, grasp,
carry a tool), so a 1-second clip can start in the middle of an interaction. Between waypoints the
target moves along a smoothstep profile. Start poses, speeds, distances and targets are random.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pointworld.sim import gripper as G
from pointworld.sim import objects
from pointworld.sim.objects import ObjectInfo
from pointworld.sim.scene import SimScene

CLIP_DURATION = 1.0
"""Recorded clip length, seconds (T = 11 frames at 0.1 s)."""
OPEN, CLOSED = 1.0, 0.0
# Keep fingertips this far above the table when the gripper is closed (they reach ~2.1 cm below the TCP).
_CLOSED_TIP_DROP = 0.022
_OPEN_TIP_DROP = 0.009


@dataclass
class Waypoint:
    """Time (s), grasp-centre position (3,), root orientation quat (4,) wxyz, openness in [0, 1]."""

    t: float
    tcp: np.ndarray
    quat: np.ndarray
    openness: float


@dataclass
class Plan:
    """A scripted interaction: waypoints sorted by time, the behaviour name and its target object."""

    behaviour: str
    waypoints: list[Waypoint]
    target: str | None = None
    facts: dict = field(default_factory=dict)

    @property
    def start_time(self) -> float:
        return self.waypoints[0].t

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray, float]:
        """(tcp (3,), quat (4,), openness) commanded at time t (held constant outside the waypoints)."""
        wps = self.waypoints
        if t <= wps[0].t:
            w = wps[0]
            return w.tcp, w.quat, w.openness
        for a, b in zip(wps[:-1], wps[1:]):
            if t <= b.t:
                s = (t - a.t) / max(b.t - a.t, 1e-9)
                s = s * s * (3 - 2 * s)  # smoothstep: zero velocity at each waypoint
                qb = b.quat if np.dot(a.quat, b.quat) >= 0 else -b.quat
                q = a.quat + s * (qb - a.quat)  # normalised lerp: waypoint rotations are small
                return a.tcp + s * (b.tcp - a.tcp), q / np.linalg.norm(q), a.openness + s * (b.openness - a.openness)
        w = wps[-1]
        return w.tcp, w.quat, w.openness


def _wp(t, tcp, yaw_or_quat, openness) -> Waypoint:
    """A waypoint; a scalar orientation is the yaw of a top-down pose, else a wxyz quaternion."""
    q = np.asarray(yaw_or_quat, dtype=float)
    quat = G.top_down_quat(float(q)) if q.ndim == 0 else q / np.linalg.norm(q)
    return Waypoint(float(t), np.asarray(tcp, dtype=float), quat, float(openness))


def _random_dir(rng: np.random.Generator) -> np.ndarray:
    a = rng.uniform(-np.pi, np.pi)
    return np.array([np.cos(a), np.sin(a), 0.0])


def _grasp_height(o: ObjectInfo) -> float:
    """TCP height for a top-down grasp of a resting object: its middle, fingertips clear of the table."""
    return max(float(o.pos[2]), _CLOSED_TIP_DROP + 0.004)


# ----------------------------------------------------------------------------------------------
# behaviours


def push(o: ObjectInfo, rng: np.random.Generator) -> Plan:
    """Closed fingers sweep through an object along a random horizontal direction."""
    u = _random_dir(rng)
    # Fingertips in the object's lower half (pushing above the centre would press it into the table).
    tip = max(0.008, o.pos[2] - 0.5 * o.half_height + rng.uniform(0.0, 0.006))
    start = o.pos - u * (o.radius + rng.uniform(0.03, 0.06))
    start[2] = tip + _CLOSED_TIP_DROP
    dist = rng.uniform(0.1, 0.18)
    yaw = G.yaw_for_closing_axis(np.array([-u[1], u[0], 0.0])) if rng.random() < 0.5 else G.yaw_for_closing_axis(u)
    t0 = rng.uniform(0.0, 0.2)
    t1 = rng.uniform(0.7, 1.0)
    wps = [_wp(-0.15, start, yaw, CLOSED), _wp(t0, start, yaw, CLOSED), _wp(t1, start + dist * u, yaw, CLOSED)]
    return Plan("push", wps, o.name)


def _grasp_preroll(
    o: ObjectInfo, rng: np.random.Generator, t_end: float, yaw: float
) -> tuple[list[Waypoint], np.ndarray]:
    """Waypoints that descend on an object open, close on it and end at time t_end; returns (wps, grasp tcp)."""
    g = o.pos.copy()
    g[2] = _grasp_height(o)
    above = g + [0, 0, rng.uniform(0.06, 0.1)]
    t = t_end
    wps = [_wp(t - 1.0, above, yaw, OPEN), _wp(t - 0.55, g, yaw, OPEN), _wp(t - 0.2, g, yaw, CLOSED),
           _wp(t, g, yaw, CLOSED)]
    return wps, g


def _grasp_yaw(o: ObjectInfo, rng: np.random.Generator) -> float:
    """Top-down gripper yaw closing the fingers along the object's grasp axis (any axis for round objects;
    a random flip of 180 degrees, which closes along the same line)."""
    a = o.extra.get("grasp_axis_yaw")
    if a is None:
        return float(rng.uniform(-np.pi, np.pi))
    return G.yaw_for_closing_axis(np.array([np.cos(a), np.sin(a), 0.0])) + float(rng.choice([0.0, np.pi]))


def grasp_lift(o: ObjectInfo, rng: np.random.Generator) -> Plan:
    """Pre-roll: descend and close on an object; clip: lift it, sometimes carry it sideways and release."""
    yaw = _grasp_yaw(o, rng)
    wps, g = _grasp_preroll(o, rng, 0.0, yaw)
    up = g + [0, 0, rng.uniform(0.07, 0.14)]
    variant = str(rng.choice(["lift", "lift_release", "lift_carry"]))
    if variant == "lift":
        wps.append(_wp(rng.uniform(0.6, 1.0), up, yaw, CLOSED))
    elif variant == "lift_release":
        t_up = rng.uniform(0.35, 0.55)
        wps += [_wp(t_up, up, yaw, CLOSED), _wp(t_up + 0.05, up, yaw, CLOSED), _wp(t_up + 0.2, up, yaw, OPEN)]
    else:
        side = up + _random_dir(rng) * rng.uniform(0.05, 0.12)
        wps += [_wp(0.45, up, yaw, CLOSED), _wp(1.0, side, yaw, CLOSED)]
    return Plan("grasp_" + variant, wps, o.name)


def drag(o: ObjectInfo, rng: np.random.Generator) -> Plan:
    """Pre-roll grasp; clip: slide the object along the table without lifting it."""
    yaw = _grasp_yaw(o, rng)
    wps, g = _grasp_preroll(o, rng, 0.0, yaw)
    end = g + _random_dir(rng) * rng.uniform(0.08, 0.15) + [0, 0, 0.004]
    wps.append(_wp(rng.uniform(0.7, 1.0), end, yaw, CLOSED))
    return Plan("drag", wps, o.name)


def drawer_plan(o: ObjectInfo, rng: np.random.Generator) -> Plan:
    """Hook the closed fingers behind the drawer handle and pull it open, or push the front to close it."""
    handle = np.asarray(o.extra["handle"])
    u = np.asarray(o.extra["open_dir"])  # opening direction (horizontal)
    yaw = G.yaw_for_closing_axis(u)  # thin side of the closed fingers along the motion
    open_now = o.extra["qpos0"]
    if open_now > 0.03 and rng.random() < 0.5:
        # Push the drawer front (2 cm behind the handle bar, level with the handle) back in.
        side = np.cross([0, 0, 1.0], u) * rng.choice([-1, 1]) * 0.06  # beside the handle bar
        start = handle + u * 0.03 + side
        start[2] = handle[2] + rng.uniform(-0.01, 0.01)
        end = start - u * min(open_now + 0.03, 0.12)
        wps = [_wp(-0.3, start + [0, 0, 0.08], yaw, CLOSED), _wp(-0.05, start, yaw, CLOSED),
               _wp(rng.uniform(0.7, 1.0), end, yaw, CLOSED)]
        return Plan("drawer_push", wps, o.name)
    # Horizontal grasp: fingers point at the drawer front and close vertically around the bar.
    quat = G.quat_from_axes(-u, np.array([0.0, 0.0, 1.0]))
    grasp = handle - u * 0.003
    pull = rng.uniform(0.04, max(0.05, min(o.extra["travel"] - open_now, 0.1) + 0.01))
    wps = [_wp(-0.9, grasp + u * 0.08, quat, OPEN), _wp(-0.45, grasp, quat, OPEN), _wp(-0.15, grasp, quat, CLOSED),
           _wp(rng.uniform(0.0, 0.15), grasp, quat, CLOSED),
           _wp(rng.uniform(0.75, 1.0), grasp + u * pull, quat, CLOSED)]
    return Plan("drawer_pull", wps, o.name)


def door_plan(o: ObjectInfo, rng: np.random.Generator) -> Plan:
    """Push the open door closed at its outer face, or hook the handle from behind and pull it further open."""
    a0 = o.extra["qpos0"]
    w = o.extra["width"]
    z_tip = o.extra["height"] * 0.2  # tip height above the door's mid plane
    yaw0 = o.extra["yaw"]
    if rng.random() < 0.5:
        along = rng.uniform(0.45, 0.7) * w
        a1 = max(a0 - rng.uniform(0.35, 0.8), 0.0)
        angles = np.linspace(a0, a1, 4)
        # Start 3 cm in front of the outer face, then aim slightly into the panel so it is pressed shut.
        pts = [objects.door_point(o, a0, along, 0.03)] + [objects.door_point(o, a, along, -0.004) for a in angles]
        behaviour = "door_push"
        for p in pts:
            p[2] += z_tip
        # Fingers' thin side across the panel: closing axis along the panel normal.
        yaw = G.yaw_for_closing_axis(np.array([-np.cos(a0 + yaw0), -np.sin(a0 + yaw0), 0.0]))
        quats = [G.top_down_quat(yaw)] * len(pts)
    else:
        # Horizontal grasp of the vertical bar (2 cm from the free edge, 3.5 cm out of the panel): point
        # at the panel, close along it, then follow the bar's arc outward.
        along = w - 0.02
        a1 = min(a0 + rng.uniform(0.3, 0.7), 1.8)
        angles = np.linspace(a0, a1, 4)
        pts = [objects.door_point(o, a, along, 0.037) for a in angles]
        quats = [G.quat_from_axes(_door_dirs(o, a)[1] * -1, _door_dirs(o, a)[0]) for a in angles]
        behaviour = "door_pull"
    t_start = rng.uniform(0.0, 0.15)
    times = np.linspace(t_start, rng.uniform(0.8, 1.0), len(pts))
    if behaviour == "door_pull":
        out0 = _door_dirs(o, a0)[1]
        wps = [_wp(-0.9, pts[0] + out0 * 0.08, quats[0], OPEN), _wp(-0.45, pts[0], quats[0], OPEN),
               _wp(-0.15, pts[0], quats[0], CLOSED)]
    else:
        wps = [_wp(-0.5, pts[0] + [0, 0, 0.1], quats[0], CLOSED), _wp(-0.1, pts[0], quats[0], CLOSED)]
    wps += [_wp(t, p, q, CLOSED) for t, p, q in zip(times, pts, quats)]
    return Plan(behaviour, wps, o.name)


def _door_dirs(o: ObjectInfo, angle: float) -> tuple[np.ndarray, np.ndarray]:
    """World (along-panel, outward-normal) unit directions of a door at hinge `angle`."""
    p0, pa, po = (objects.door_point(o, angle, 0.0, 0.0), objects.door_point(o, angle, 1.0, 0.0),
                  objects.door_point(o, angle, 0.0, 1.0))
    return pa - p0, po - p0


def cloth_plan(o: ObjectInfo, rng: np.random.Generator) -> Plan:
    """Pinch the cloth near an edge and lift it (sometimes folding it over itself) or drag it."""
    c = o.pos.copy()
    half = o.extra["half_size"]
    u = _random_dir(rng)
    edge = c + u * (half - 0.015)
    yaw = G.yaw_for_closing_axis(u)  # close across the edge
    g = edge.copy()
    g[2] = _OPEN_TIP_DROP + 0.002
    wps = [_wp(-0.9, g + [0, 0, 0.08], yaw, OPEN), _wp(-0.45, g, yaw, OPEN), _wp(-0.1, g, yaw, CLOSED),
           _wp(0.0, g, yaw, CLOSED)]
    variant = str(rng.choice(["lift", "fold", "drag"]))
    if variant == "lift":
        wps.append(_wp(rng.uniform(0.7, 1.0), g + [0, 0, rng.uniform(0.1, 0.16)], yaw, CLOSED))
    elif variant == "fold":
        over = c - u * rng.uniform(0.0, half * 0.6)
        wps += [_wp(0.45, (g + over) / 2 + [0, 0, 0.1], yaw, CLOSED), _wp(1.0, over + [0, 0, 0.03], yaw, CLOSED)]
    else:
        end = g + _random_dir(rng) * rng.uniform(0.06, 0.12) + [0, 0, 0.01]
        wps.append(_wp(rng.uniform(0.7, 1.0), end, yaw, CLOSED))
    return Plan("cloth_" + variant, wps, o.name)


def soft_plan(o: ObjectInfo, rng: np.random.Generator) -> Plan:
    """Squeeze the soft cube between the fingers and lift it, or press down on it, or push it."""
    variant = str(rng.choice(["squeeze_lift", "press", "push"]))
    if variant == "push":
        p = push(o, rng)
        p.behaviour = "soft_push"
        return p
    yaw = float(rng.uniform(-np.pi, np.pi))
    g = o.pos.copy()
    if variant == "press":
        top = g + [0, 0, o.half_height + _CLOSED_TIP_DROP + 0.01]
        wps = [_wp(-0.3, top + [0, 0, 0.05], yaw, CLOSED), _wp(0.05, top, yaw, CLOSED),
               _wp(0.55, top - [0, 0, rng.uniform(0.015, 0.025)], yaw, CLOSED),
               _wp(0.95, top + [0, 0, 0.02], yaw, CLOSED)]
        return Plan("soft_press", wps, o.name)
    g[2] = max(g[2], _CLOSED_TIP_DROP + 0.004)
    wps = [_wp(-0.7, g + [0, 0, 0.08], yaw, OPEN), _wp(-0.1, g, yaw, OPEN), _wp(0.35, g, yaw, CLOSED),
           _wp(0.95, g + [0, 0, rng.uniform(0.05, 0.1)], yaw, CLOSED)]
    return Plan("soft_squeeze_lift", wps, o.name)


def tool_push(tool: ObjectInfo, target: ObjectInfo, rng: np.random.Generator) -> Plan:
    """Pre-roll: grasp a stick (capsule) and carry it behind a target; clip: push the target with it."""
    body_yaw = tool.extra["yaw_body"]
    axis = np.array([np.cos(body_yaw), np.sin(body_yaw), 0.0])  # the stick's long axis
    yaw = G.yaw_for_closing_axis(np.array([-axis[1], axis[0], 0.0]))  # close across the stick
    wps, g = _grasp_preroll(tool, rng, -0.9, yaw)
    lift = g + [0, 0, 0.08]
    # Push direction perpendicular to the stick, so its side sweeps the target.
    u = np.array([-axis[1], axis[0], 0.0])
    to_target = target.pos - tool.pos
    if np.dot(u, to_target) < 0:
        u = -u
    start = target.pos - u * (target.radius + tool.half_height + rng.uniform(0.03, 0.05))
    start[2] = g[2] + 0.006
    wps += [_wp(-0.7, lift, yaw, CLOSED), _wp(-0.25, start + [0, 0, 0.06], yaw, CLOSED), _wp(0.0, start, yaw, CLOSED),
            _wp(rng.uniform(0.7, 1.0), start + u * rng.uniform(0.1, 0.16), yaw, CLOSED)]
    return Plan("tool_push", wps, target.name, dict(tool=tool.name))


def free_motion(scene: SimScene, rng: np.random.Generator) -> Plan:
    """A negative: the gripper moves through free space near (above) objects without touching them,
    sometimes opening or closing and turning on the way."""
    tops = [o.pos[2] + o.half_height for o in scene.objects] or [0.0]
    clear = max(tops) + 0.06  # TCP height keeping fingertips well above every object
    center = np.mean([o.pos for o in scene.objects], axis=0) if scene.objects else np.zeros(3)
    a = center + np.r_[rng.uniform(-0.15, 0.15, 2), 0.0]
    b = a + _random_dir(rng) * rng.uniform(0.1, 0.2)
    a[2] = clear + rng.uniform(0.0, 0.08)
    b[2] = clear + rng.uniform(0.0, 0.1)
    yaw0 = rng.uniform(-np.pi, np.pi)
    yaw1 = yaw0 + rng.uniform(-0.8, 0.8)
    g0 = float(rng.choice([OPEN, CLOSED]))
    g1 = g0 if rng.random() < 0.5 else 1.0 - g0
    wps = [_wp(-0.1, a, yaw0, g0), _wp(rng.uniform(0.0, 0.2), a, yaw0, g0), _wp(rng.uniform(0.75, 1.0), b, yaw1, g1)]
    return Plan("free_motion", wps, None)


class MissingTarget(Exception):
    """The random scene lacks what the category's behaviour needs (e.g. no room was left for a drawer)."""


def _first(objs: list[ObjectInfo], what: str) -> ObjectInfo:
    if not objs:
        raise MissingTarget(what)
    return objs[0]


def make_plan(scene: SimScene, rng: np.random.Generator) -> Plan:
    """Choose and parameterise a behaviour for the scene's category (raises MissingTarget)."""
    cat = scene.category
    rigid = [o for o in scene.objects if o.kind == "rigid"]
    if cat == "articulated":
        o = _first([o for o in scene.objects if o.kind == "articulated"], "articulated object")
        return drawer_plan(o, rng) if o.shape == "drawer" else door_plan(o, rng)
    if cat == "deformable":
        o = _first([o for o in scene.objects if o.kind == "deformable"], "deformable object")
        return cloth_plan(o, rng) if o.shape == "cloth" else soft_plan(o, rng)
    if cat == "tool":
        tool = _first([o for o in rigid if o.shape == "capsule"], "tool stick")
        others = [o for o in rigid if o.name != tool.name]
        _first(others, "object to push with the tool")
        return tool_push(tool, others[int(rng.integers(len(others)))], rng)
    if cat == "rigid":
        _first(rigid, "rigid object")
        o = rigid[int(rng.integers(len(rigid)))]
        choice = rng.random()
        if o.graspable and choice < 0.4:
            return grasp_lift(o, rng)
        if o.graspable and choice < 0.55:
            return drag(o, rng)
        return push(o, rng)
    return free_motion(scene, rng)
