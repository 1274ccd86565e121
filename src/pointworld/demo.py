"""`pointworld demo`: the foundation layer end to end on one rendered MuJoCo scene.

Builds a table-top scene with a few objects and the DROID robot (Panda + Robotiq 2F-85), renders one
320x180 RGB-D view, back-projects it into a world-frame cloud, removes the robot's own pixels with the
ray-cast robot mask, computes robot flows (gripper surface points by FK) for an 11-frame reach that
closes the gripper, and writes a picture of the RGB, the depth and a 3D view of cloud + robot flows.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must be set before mujoco is imported

import argparse  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from pointworld.atomic import atomic_open  # noqa: E402
from pointworld.geometry.cameras import unproject_depth  # noqa: E402
from pointworld.reporting import emit  # noqa: E402
from pointworld.robots import compute_robot_flows, finite_differences, get_embodiment  # noqa: E402
from pointworld.robots.masks import robot_mask  # noqa: E402
from pointworld.types import CameraIntrinsics, RobotTrajectory  # noqa: E402

WIDTH, HEIGHT = 320, 180
FOVY_DEG = 58.0
CAMERA_POS = np.array([1.35, -0.7, 0.8])
CAMERA_TARGET = np.array([0.4, 0.0, 0.22])
EMBODIMENT = "droid_panda_2f85"
# A reach from above the objects down towards the red box, closing the gripper (Panda joint angles, rad).
Q_START = np.array([0.0, -0.35, 0.0, -2.3, 0.0, 1.95, 0.785])
Q_END = np.array([0.139, 0.476, -0.007, -2.004, 0.005, 2.471, 0.9])  # grasp centre ~(0.6, 0.08, 0.07)
NUM_FRAMES = 11
# Objects on the table: (name, half sizes, position, rgba).
OBJECTS = (
    ("red_box", (0.03, 0.03, 0.03), (0.6, 0.08, 0.03), (0.85, 0.2, 0.15, 1)),
    ("blue_box", (0.05, 0.025, 0.04), (0.55, -0.18, 0.04), (0.2, 0.35, 0.85, 1)),
    ("green_block", (0.02, 0.08, 0.02), (0.75, -0.02, 0.02), (0.25, 0.7, 0.3, 1)),
)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="render a robot scene, back-project it, mask the robot, build robot flows, write a picture",
        description=__doc__,
    )
    p.add_argument(
        "--out", type=Path, default=Path("outputs/demo"), help="output folder (created if missing)"
    )
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text lines")
    p.set_defaults(func=run_demo)


def _look_at(pos: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(3, 3) OpenCV camera rotation (columns: x right, y down, z forward in world) looking at target."""
    forward = (target - pos) / np.linalg.norm(target - pos)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return np.stack([right, down, forward], axis=1)


def build_scene() -> tuple[mujoco.MjModel, np.ndarray]:
    """The demo scene (robot names prefixed 'robot/') and the OpenCV T_world_cam of its camera."""
    spec = mujoco.MjSpec()
    spec.visual.global_.offwidth, spec.visual.global_.offheight = WIDTH, HEIGHT
    world = spec.worldbody
    world.add_light(pos=[0.5, -0.5, 2.0], dir=[0, 0.3, -1], diffuse=[0.8, 0.8, 0.8])
    world.add_geom(
        type=mujoco.mjtGeom.mjGEOM_PLANE, size=[3, 3, 0.1], pos=[0, 0, -0.75], rgba=[0.5, 0.5, 0.55, 1]
    )
    world.add_geom(
        type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.6, 0.7, 0.02], pos=[0.45, 0, -0.02], rgba=[0.6, 0.45, 0.3, 1]
    )
    for name, half, pos, rgba in OBJECTS:
        body = world.add_body(name=name, pos=list(pos))
        body.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=list(half), rgba=list(rgba))
    robot = get_embodiment(EMBODIMENT).spec()
    world.add_frame().attach_body(robot.worldbody.first_body(), "robot/", "")
    rot = _look_at(CAMERA_POS, CAMERA_TARGET)
    quat = np.zeros(4)
    # MuJoCo cameras look along -z with y up: flip the OpenCV y and z axes.
    mujoco.mju_mat2Quat(quat, (rot @ np.diag([1.0, -1.0, -1.0])).reshape(-1))
    world.add_camera(name="demo_cam", pos=list(CAMERA_POS), quat=list(quat), fovy=FOVY_DEG)
    T_world_cam = np.eye(4)
    T_world_cam[:3, :3], T_world_cam[:3, 3] = rot, CAMERA_POS
    return spec.compile(), T_world_cam


def camera_intrinsics() -> CameraIntrinsics:
    """MuJoCo's pinhole for fovy at WIDTH x HEIGHT; pixel centres at integers (GEO convention)."""
    f = 0.5 * HEIGHT / np.tan(np.deg2rad(FOVY_DEG) / 2)
    return CameraIntrinsics(f, f, WIDTH / 2 - 0.5, HEIGHT / 2 - 0.5, WIDTH, HEIGHT)


def render_rgbd(model: mujoco.MjModel, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) uint8 RGB and (H, W) float32 depth (metres along the optical axis) from demo_cam."""
    with mujoco.Renderer(model, HEIGHT, WIDTH) as renderer:
        renderer.update_scene(data, camera="demo_cam")
        rgb = renderer.render().copy()
        renderer.enable_depth_rendering()
        renderer.update_scene(data, camera="demo_cam")
        depth = renderer.render().astype(np.float32)
    return rgb, depth


def reach_trajectory() -> RobotTrajectory:
    """NUM_FRAMES frames from Q_START to Q_END (smooth in time) with the gripper closing 1 -> 0."""
    emb = get_embodiment(EMBODIMENT)
    s = np.linspace(0.0, 1.0, NUM_FRAMES)
    ease = 0.5 - 0.5 * np.cos(np.pi * s)  # starts and ends at rest, like the model window assumes
    arm = Q_START[None] + ease[:, None] * (Q_END - Q_START)[None]
    openness = 1.0 - ease
    qpos = emb.qpos_from_pose_and_openness(arm, openness)
    return RobotTrajectory(EMBODIMENT, qpos, openness[:, None].astype(np.float32))


def run_demo(args: argparse.Namespace) -> int:
    start = time.perf_counter()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    traj = reach_trajectory()
    model, T_world_cam = build_scene()
    data = mujoco.MjData(model)
    robot_adr = [
        int(model.jnt_qposadr[model.joint("robot/" + n).id]) for n in get_embodiment(EMBODIMENT).joint_names
    ]
    data.qpos[robot_adr] = traj.qpos[0]
    mujoco.mj_forward(model, data)
    rgb, depth = render_rgbd(model, data)
    intr = camera_intrinsics()
    valid = (depth > 0) & (depth < 0.99 * model.vis.map.zfar * model.stat.extent)
    mask = robot_mask(
        get_embodiment(EMBODIMENT), traj.qpos[0], intr, T_world_cam, depth=np.where(valid, depth, 0)
    )
    keep = valid & ~mask
    points = unproject_depth(depth, intr, T_world_cam)[keep]  # (N, 3)
    colors = rgb[keep]
    flows = compute_robot_flows(traj)
    vel, _ = finite_differences(flows.positions)
    image = out / "demo.png"
    _plot(image, rgb, depth, valid, mask, points, colors, flows.positions)
    result = {
        "output": str(image),
        "embodiment": EMBODIMENT,
        "frames": traj.num_frames,
        "num_scene_points": int(points.shape[0]),
        "num_robot_points": flows.num_points,
        "robot_pixel_fraction": float(mask.mean()),
        "gripper_travel_m": float(np.linalg.norm(flows.positions[-1] - flows.positions[0], axis=-1).mean()),
        "max_robot_point_speed_m_s": float(np.linalg.norm(vel, axis=-1).max()),
        "seconds": round(time.perf_counter() - start, 2),
    }
    emit(result, args.json)
    return 0


def _plot(path, rgb, depth, valid, mask, points, colors, robot_positions) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(15, 4.6))
    ax = fig.add_subplot(1, 3, 1)
    shown = rgb.copy()
    shown[mask] = (0.5 * shown[mask] + [0, 127, 127]).astype(np.uint8)  # tint the masked robot pixels
    ax.imshow(shown)
    ax.set_title("RGB (robot mask tinted cyan)")
    ax.axis("off")
    ax = fig.add_subplot(1, 3, 2)
    im = ax.imshow(np.where(valid, depth, np.nan), cmap="viridis")
    fig.colorbar(im, ax=ax, fraction=0.03, label="depth (m)")
    ax.set_title("depth")
    ax.axis("off")
    ax = fig.add_subplot(1, 3, 3, projection="3d")
    near = np.abs(points[:, 1]) < 0.7  # the table top and objects, not the distant floor
    near &= points[:, 2] > -0.1
    sub = np.flatnonzero(near)[:: max(1, near.sum() // 6000)]
    ax.scatter(*points[sub].T, c=colors[sub] / 255.0, s=1, depthshade=False)
    T, R, _ = robot_positions.shape
    times = np.repeat(np.arange(T), R)
    sc = ax.scatter(*robot_positions.reshape(-1, 3).T, c=times, cmap="plasma", s=1.5, depthshade=False)
    fig.colorbar(sc, ax=ax, fraction=0.03, label="frame t")
    ax.set_title("scene cloud (robot removed) + robot flows")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z")
    ax.set_box_aspect((1, 1.2, 0.6))
    ax.view_init(elev=25, azim=-35)
    fig.tight_layout()
    with atomic_open(path, "wb") as f:
        fig.savefig(f, format="png", dpi=100)
    plt.close(fig)
