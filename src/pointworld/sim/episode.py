"""Synthetic DROID episodes with exact ground truth (`pointworld sim episode --out DIR --seed S`).

A Panda + 2F-85 (pointworld.sim.episode_scene) follows a scripted, teleop-like motion: pushes across
the table, a grasp-lift-place, and for articulated/deformable scenes a drawer push or a cloth drag, with
small hand wobble and varying speeds. The TCP path is converted to joint targets by damped least-squares
IK (on a kinematics-only copy) and tracked by stiff joint position servos, so the arm really makes
contact; the *measured* joints are what the episode records (as DROID does).

Written in the pointworld episode layout (pointworld.annotate.episode) plus `truth/`:

    truth/truth.json      true T_base_cam of every camera, config, seed, category, objects (name, kind,
                          shape, body id; -1 for flexes), robot body ids
    truth/states.npz      frame_times (N,), body_pos (N, nbody, 3), body_mat (N, nbody, 3, 3) in the base
                          frame; flex_vert (N, V, 3); robot_bodies (B,)
    truth/model.npz       geom_bodyid (ngeom,), flex_tris (M, 3) global vertex ids, flex_tri_owner (M,)
    truth/<cam>.npz       left-camera depth (N, H, W) float32 m (0 = nothing), obj_type / obj_id (N, H, W)
                          int16 segmentation (mjtObj type and id, -1 = nothing), for the external cameras

Recorded timestamps carry a per-stream clock offset (a few ms) and jitter, as real streams do; the truth
states are sampled at the instants the images show. The dataset extrinsics are the true ones perturbed by
`perturb_mm` / `perturb_deg` (random direction).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pointworld.annotate.episode import Episode, EpisodeCamera, write_episode
from pointworld.atomic import atomic_open, atomic_write_text
from pointworld.geometry.se3 import axis_angle_to_matrix
from pointworld.robots import assets
from pointworld.sim.cameras import camera_extrinsics, camera_intrinsics
from pointworld.sim.episode_scene import (
    BASE_POS,
    EPISODE_CATEGORIES,
    EXTERNAL_BASELINE,
    EXTERNAL_CAMERAS,
    ROBOT_PREFIX,
    WRIST_BASELINE,
    WRIST_CAMERA,
    WRIST_MOUNT_BODY,
    EpisodeScene,
    build_episode_scene,
)
from pointworld.sim.flows import flex_surface_triangles

HOME_Q = np.array([0.0, -0.45, 0.0, -2.35, 0.0, 1.9, 0.785])
"""Panda joint configuration the episode starts from (gripper above the table, pointing down)."""


@dataclass(frozen=True)
class EpisodeConfig:
    """Settings of one synthetic episode."""

    fps: float = 20.0
    """Recording rate (Hz); after the pipeline's downsampling by 2 frames are 0.1 s apart, the model's step."""
    duration: float = 10.0
    """Longest episode (s); the script is cut there."""
    width: int = 640
    """Image width (pixels). Half of DROID's 1280 x 720: on 15 held-out episodes the refined extrinsics of all
    30 external cameras came within 5 mm / 0.5 deg at 640 x 360, 28 of 30 at 320 x 180 (SGBM's error at the
    robot's silhouette is a few pixels whatever the resolution, so it halves in metres)."""
    height: int = 360
    """Image height (pixels)."""
    perturb_mm: float = 30.0
    """Translation error of the dataset extrinsics (mm)."""
    perturb_deg: float = 2.5
    """Rotation error of the dataset extrinsics (degrees)."""
    clock_jitter: float = 0.002
    """Standard deviation of recorded timestamp jitter (s)."""


# ----------------------------------------------------------------------------------------------
# scripted TCP path


@dataclass
class Waypoint:
    """TCP position (world, m), yaw (rad) of the downward-pointing gripper, closed command in [0, 1], and
    the time (s) to get there from the previous waypoint."""

    pos: np.ndarray
    yaw: float
    closed: float
    duration: float


def _segment(points: list[np.ndarray], yaw: float, closed: float, rng: np.random.Generator,
             speed: tuple[float, float] = (0.1, 0.2)) -> list[Waypoint]:
    out = []
    prev = None
    for p in points:
        d = 0.0 if prev is None else float(np.linalg.norm(p - prev))
        out.append(Waypoint(np.asarray(p, dtype=float), yaw, closed, max(0.4, d / rng.uniform(*speed))))
        prev = p
    return out


def _push(obj, rng: np.random.Generator) -> list[Waypoint]:
    """Push an object 8-12 cm in a random direction with the closed gripper."""
    ang = rng.uniform(-np.pi / 2, np.pi / 2)  # push away from the robot side, sideways at most
    d = np.array([np.cos(ang), np.sin(ang), 0.0])
    c = np.r_[obj.pos[:2], 0.0]
    z = float(np.clip(obj.half_height, 0.02, 0.04))
    start = c - d * (obj.radius + 0.05) + [0, 0, z]
    end = c + d * rng.uniform(0.08, 0.12) + [0, 0, z]
    yaw = float(ang)
    return _segment([start + [0, 0, 0.12], start, end, end + [0, 0, 0.12]], yaw, 1.0, rng)


def _pick_place(obj, rng: np.random.Generator) -> list[Waypoint]:
    c = np.r_[obj.pos[:2], 0.0]
    yaw = float(obj.extra.get("grasp_axis_yaw", 0.0)) - np.pi / 2
    z = float(np.clip(obj.half_height, 0.015, 0.04))
    above = c + [0, 0, 0.15]
    grasp = c + [0, 0, z]
    place = c + np.r_[rng.uniform(-0.08, 0.08, 2), 0.0]
    w = _segment([above, grasp], yaw, 0.0, rng)
    w.append(Waypoint(grasp, yaw, 1.0, 0.8))  # close
    w += _segment([above, place + [0, 0, 0.15], place + [0, 0, z + 0.005]], yaw, 1.0, rng, (0.08, 0.14))
    w.append(Waypoint(place + [0, 0, z + 0.005], yaw, 0.0, 0.8))  # open
    w += _segment([place + [0, 0, 0.15]], yaw, 0.0, rng)
    return w


def _drawer_push(info, rng: np.random.Generator) -> list[Waypoint]:
    """Push the (partly open) drawer closed: the closed gripper presses its front towards the cabinet."""
    h = np.asarray(info.extra["handle"])
    d = -np.asarray(info.extra["open_dir"])  # closing direction
    start = h - d * 0.06 + [0, 0, 0.03]
    end = h + d * (info.extra["qpos0"] + 0.01) + [0, 0, 0.03]
    return _segment([start + [0, 0, 0.1], start, end, end - d * 0.05 + [0, 0, 0.1]], float(np.arctan2(d[1], d[0])),
                    1.0, rng, (0.06, 0.1))


def _cloth_drag(info, rng: np.random.Generator) -> list[Waypoint]:
    """Press the closed gripper onto the cloth and drag it 8-12 cm."""
    c = np.asarray(info.pos, dtype=float)
    ang = rng.uniform(-np.pi, np.pi)
    d = np.array([np.cos(ang), np.sin(ang), 0.0])
    start = c + [0, 0, 0.006]
    end = start + d * rng.uniform(0.08, 0.12)
    return _segment([start + [0, 0, 0.12], start, end, end + [0, 0, 0.12]], float(ang), 1.0, rng, (0.06, 0.1))


def make_script(scene: EpisodeScene, rng: np.random.Generator, home: np.ndarray) -> list[Waypoint]:
    """The episode's TCP waypoints (starting at `home`, the TCP position of HOME_Q)."""
    rigid = [o for o in scene.objects if o.kind == "rigid"]
    order = list(rng.permutation(len(rigid)))
    way = [Waypoint(home, 0.0, 0.0, 0.5)]
    if scene.category == "articulated":
        way += _drawer_push(next(o for o in scene.objects if o.kind == "articulated"), rng)
    if scene.category == "deformable":
        way += _cloth_drag(next(o for o in scene.objects if o.kind == "deformable"), rng)
    for i in order[:2]:
        way += _push(rigid[i], rng)
    graspable = [o for o in rigid if o.graspable]
    if graspable:
        way += _pick_place(graspable[int(rng.integers(len(graspable)))], rng)
    way += _segment([home], 0.0, 0.0, rng)
    return way


def sample_path(way: list[Waypoint], fps: float, duration: float, rng: np.random.Generator):
    """TCP positions (F, 3), yaws (F,), closed commands (F,) at the frame times, smoothstep between waypoints,
    plus a slow 3-5 mm hand wobble (teleoperation is never perfectly straight)."""
    times = np.cumsum([w.duration for w in way])
    times -= times[0]
    total = min(float(times[-1]), duration)
    t = np.arange(0.0, total, 1.0 / fps)
    seg = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(way) - 2)
    s = np.clip((t - times[seg]) / np.maximum(times[seg + 1] - times[seg], 1e-9), 0, 1)
    s = s * s * (3 - 2 * s)
    p0 = np.stack([way[i].pos for i in seg])
    p1 = np.stack([way[i + 1].pos for i in seg])
    pos = p0 + s[:, None] * (p1 - p0)
    phase = rng.uniform(0, 2 * np.pi, 3)
    freq = rng.uniform(0.2, 0.5, 3)
    wobble = rng.uniform(0.003, 0.005) * np.sin(2 * np.pi * freq * t[:, None] + phase)
    wobble[:, 2] *= 0.3  # little vertical wobble: pushes stay at their height
    yaw = np.array([way[i].yaw + sk * _wrap(way[i + 1].yaw - way[i].yaw) for i, sk in zip(seg, s)])
    closed = np.array([way[i + 1].closed for i in seg])
    return pos + wobble, yaw, closed


def _wrap(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


# ----------------------------------------------------------------------------------------------
# inverse kinematics


def _down_rotation(yaw: float) -> np.ndarray:
    """Mount orientation with its +z (towards the fingers) pointing down, turned by yaw about world z."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])


def solve_ik(scene: EpisodeScene, q0: np.ndarray, pos: np.ndarray, yaws: np.ndarray, iters: int = 30) -> np.ndarray:
    """Arm joints (F, 7) reaching each TCP pose, warm-started frame to frame (damped least squares)."""
    import mujoco

    m = scene.model
    d = mujoco.MjData(m)
    d.qpos[:] = scene.data.qpos
    q = q0.copy()
    out = np.zeros((len(pos), 7))
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    mount = m.body(ROBOT_PREFIX + WRIST_MOUNT_BODY).id
    lo, hi = m.jnt_range[[m.joint(ROBOT_PREFIX + j).id for j in assets.PANDA_JOINTS]].T
    for f in range(len(pos)):
        R_des = _down_rotation(yaws[f])
        for _ in range(iters):
            d.qpos[scene.arm_qpos_adr] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            err_p = pos[f] - d.xpos[scene.tcp_body]
            R = d.xmat[mount].reshape(3, 3)
            err_r = 0.5 * np.cross(R.T, R_des.T).sum(0)  # small-angle rotation error, world frame
            if np.linalg.norm(err_p) < 1e-4 and np.linalg.norm(err_r) < 1e-3:
                break
            mujoco.mj_jacBody(m, d, jacp, None, scene.tcp_body)
            mujoco.mj_jacBody(m, d, None, jacr, mount)
            J = np.vstack([jacp[:, scene.arm_dof_adr], jacr[:, scene.arm_dof_adr]])
            e = np.r_[err_p, err_r]
            dq = J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(6), e)
            # a little pull to the home posture keeps the redundant elbow where it started
            dq += 0.02 * (np.eye(7) - np.linalg.pinv(J) @ J) @ (HOME_Q - q)
            q = np.clip(q + dq, lo, hi)
        out[f] = q
    return out


# ----------------------------------------------------------------------------------------------
# recording


def _base_frame(T_world: np.ndarray) -> np.ndarray:
    T = T_world.copy()
    T[:3, 3] -= BASE_POS
    return T


def _perturb(T: np.ndarray, mm: float, deg: float, rng: np.random.Generator) -> np.ndarray:
    axis = rng.normal(size=3)
    dirn = rng.normal(size=3)
    P = np.eye(4)
    P[:3, :3] = axis_angle_to_matrix(axis / np.linalg.norm(axis), np.deg2rad(deg))
    P[:3, 3] = dirn / np.linalg.norm(dirn) * mm / 1000.0
    return T @ P  # the error lives in the camera frame, as a mis-calibrated mount would


def generate_episode(out: str | Path, seed: int, category: str | None = None, cfg: EpisodeConfig | None = None,
                     progress: bool = True) -> dict:
    """Simulate, render and write one synthetic episode to `out`; returns a summary dict."""
    import mujoco

    os.environ.setdefault("MUJOCO_GL", "egl")
    from tqdm import tqdm

    from pointworld.sim.cameras import SceneRenderer

    cfg = cfg or EpisodeConfig()
    if seed < 0:
        raise ValueError(f"seed: must be >= 0, got {seed}")
    out = Path(out)
    if (out / "episode.json").exists():
        raise FileExistsError(f"--out: {out} already holds an episode; choose another folder")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 13]))
    category = category or EPISODE_CATEGORIES[seed % len(EPISODE_CATEGORIES)]
    tic = time.perf_counter()
    scene = build_episode_scene(category, rng, cfg.width, cfg.height)
    m, d = scene.model, scene.data
    d.qpos[scene.arm_qpos_adr] = HOME_Q
    d.ctrl[scene.arm_actuators] = HOME_Q
    mujoco.mj_forward(m, d)
    home = d.xpos[scene.tcp_body].copy()
    way = make_script(scene, rng, home)
    pos, yaw, closed = sample_path(way, cfg.fps, cfg.duration, rng)
    q_targets = solve_ik(scene, HOME_Q, pos, yaw)
    n = len(pos)
    steps = int(round(1.0 / (cfg.fps * m.opt.timestep)))
    # settle objects under the home posture
    for _ in range(int(0.3 / m.opt.timestep)):
        mujoco.mj_step(m, d)
    renderer = SceneRenderer(m, cfg.width, cfg.height)
    cams = [f"{c}_{s}" for c in EXTERNAL_CAMERAS for s in ("left", "right")]
    cams += [f"{ROBOT_PREFIX}{WRIST_CAMERA}_{s}" for s in ("left", "right")]
    images = {c: np.zeros((n, cfg.height, cfg.width, 3), np.uint8) for c in cams}
    truth_depth = {c: np.zeros((n, cfg.height, cfg.width), np.float32) for c in EXTERNAL_CAMERAS}
    truth_type = {c: np.zeros((n, cfg.height, cfg.width), np.int16) for c in EXTERNAL_CAMERAS}
    truth_id = {c: np.zeros((n, cfg.height, cfg.width), np.int16) for c in EXTERNAL_CAMERAS}
    joints, grip = np.zeros((n, 7)), np.zeros(n)
    body_pos, body_mat = np.zeros((n, m.nbody, 3)), np.zeros((n, m.nbody, 3, 3))
    flex_vert = np.zeros((n, m.nflexvert, 3))
    bar = tqdm(total=n, unit="frame", desc="sim episode", disable=not progress, dynamic_ncols=True)
    for f in range(n):
        if f > 0:
            for k in range(steps):
                a = (k + 1) / steps
                d.ctrl[scene.arm_actuators] = (1 - a) * q_targets[f - 1] + a * q_targets[f]
                d.ctrl[scene.finger_actuator] = assets.FINGER_CLOSED * closed[f]
                mujoco.mj_step(m, d)
        mujoco.mj_fwdPosition(m, d)
        joints[f] = d.qpos[scene.arm_qpos_adr]
        grip[f] = np.clip(d.qpos[scene.finger_qpos_adr] / assets.FINGER_CLOSED, 0.0, 1.0)
        body_pos[f] = d.xpos - BASE_POS
        body_mat[f] = d.xmat.reshape(-1, 3, 3)
        flex_vert[f] = d.flexvert_xpos.reshape(-1, 3) - BASE_POS if m.nflexvert else flex_vert[f]
        for c in cams:
            images[c][f] = renderer.rgb(d, c)
        for c in EXTERNAL_CAMERAS:
            # depth and segmentation only: the left RGB is already rendered above
            obj_type, obj_id = renderer.segmentation(d, f"{c}_left")
            depth = renderer.depth(d, f"{c}_left")
            depth[obj_id < 0] = 0.0
            truth_depth[c][f], truth_type[c][f], truth_id[c][f] = depth, obj_type, obj_id
        bar.update(1)
    bar.close()
    renderer.close()
    frame_times = np.arange(n) / cfg.fps
    cam_name = {c: f"{c}_left" for c in EXTERNAL_CAMERAS} | {WRIST_CAMERA: f"{ROBOT_PREFIX}{WRIST_CAMERA}_left"}
    true_T = {c: _base_frame(camera_extrinsics(d, cam_name[c])) for c in cam_name}
    mount = m.body(ROBOT_PREFIX + WRIST_MOUNT_BODY).id
    T_world_mount = np.eye(4)
    T_world_mount[:3, :3] = d.xmat[mount].reshape(3, 3)
    T_world_mount[:3, 3] = d.xpos[mount]
    T_ee_cam = np.linalg.inv(T_world_mount) @ camera_extrinsics(d, cam_name[WRIST_CAMERA])
    dataset_T = {c: _perturb(true_T[c], cfg.perturb_mm, cfg.perturb_deg, rng) for c in EXTERNAL_CAMERAS}

    def stamps(offset: float) -> np.ndarray:
        s = frame_times + offset + rng.normal(0, cfg.clock_jitter, n)
        return np.maximum.accumulate(s + np.arange(n) * 1e-9)

    ep_cams = {}
    for c in (*EXTERNAL_CAMERAS, WRIST_CAMERA):
        intr = camera_intrinsics(m, cam_name[c], cfg.width, cfg.height)
        ext = c != WRIST_CAMERA
        ep_cams[c] = EpisodeCamera(c, "external" if ext else "wrist", intr,
                                   EXTERNAL_BASELINE if ext else WRIST_BASELINE, stamps(rng.uniform(-0.004, 0.004)),
                                   images[cam_name[c]], images[cam_name[c].replace("_left", "_right")],
                                   T_base_cam=dataset_T[c] if ext else None, T_ee_cam=None if ext else T_ee_cam)
    episode = Episode(f"sim-episode-s{seed}", "droid_panda_2f85", cfg.fps, stamps(rng.uniform(-0.003, 0.003)), joints,
                      grip, ep_cams, dict(source="pointworld sim episode", seed=int(seed), category=category))
    write_episode(episode, out)
    _write_truth(out / "truth", scene, dict(
        seed=int(seed), category=category, config=cfg.__dict__, T_base_cam={c: T.tolist() for c, T in true_T.items()},
        T_world_base=np.r_[np.c_[np.eye(3), BASE_POS], [[0, 0, 0, 1]]].tolist(),
        objects=[dict(name=o.name, kind=o.kind, shape=o.shape, body=_object_body(m, o)) for o in scene.objects],
        robot_bodies=scene.robot_bodies.tolist()),
        dict(frame_times=frame_times, body_pos=body_pos, body_mat=body_mat, flex_vert=flex_vert),
        truth_depth, truth_type, truth_id)
    return dict(out=str(out), seed=int(seed), category=category, frames=n, seconds=n / cfg.fps,
                wall_seconds=time.perf_counter() - tic, objects=len(scene.objects))


def _object_body(m, info) -> int:
    """Body id of an object's moving part (-1 for flexes, which move by their vertices)."""
    if info.kind == "deformable":
        return -1
    return int(m.body(info.name).id)


def _write_truth(folder: Path, scene: EpisodeScene, meta: dict, states: dict, depth, obj_type, obj_id) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    m = scene.model
    tris = [flex_surface_triangles(m, f) for f in range(m.nflex)]
    owner = [np.full(len(t), f, dtype=np.int64) for f, t in enumerate(tris)]
    _npz(folder / "model.npz", geom_bodyid=m.geom_bodyid.astype(np.int64),
         flex_tris=np.concatenate(tris) if tris else np.zeros((0, 3), np.int64),
         flex_tri_owner=np.concatenate(owner) if owner else np.zeros(0, np.int64))
    _npz(folder / "states.npz", robot_bodies=scene.robot_bodies, **states)
    for c in depth:
        _npz(folder / f"{c}.npz", depth=depth[c], obj_type=obj_type[c], obj_id=obj_id[c])
    atomic_write_text(folder / "truth.json", json.dumps(meta, indent=1, sort_keys=True) + "\n")


def _npz(path: Path, **arrays) -> None:
    with atomic_open(path, "wb") as f:
        np.savez_compressed(f, **arrays)

