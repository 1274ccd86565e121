"""One simulated clip end to end: scene -> scripted plan -> recording -> filter -> ground-truth flows -> RawClip.

`make_clip(seed, clip_index, category)` is deterministic in its arguments: every random choice comes
from a generator seeded by (seed, clip_index, attempt), and a rejected attempt retries with the next
attempt number, so results never depend on worker count or order.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import mujoco
import numpy as np

from pointworld.geometry.cameras import nearest_pixel, project_points, unproject_depth
from pointworld.geometry.se3 import quat_to_matrix
from pointworld.sim import filtering
from pointworld.sim.cameras import SceneRenderer
from pointworld.sim.flows import (
    OBJ_FLEX,
    OBJ_GEOM,
    assign_points,
    depth_image_normals,
    depth_visibility,
    rebuild_trajectories,
)
from pointworld.sim.gripper import gripper_openness
from pointworld.sim.record import FRAME_DT, NUM_FRAMES, Recording, simulate
from pointworld.sim.scene import (
    CATEGORIES,
    IMAGE_HEIGHT,
    IMAGE_WIDTH,
    WORKSPACE_HIGH,
    WORKSPACE_LOW,
    SimScene,
    build_scene,
)
from pointworld.sim.scripts import MissingTarget, make_plan
from pointworld.types import CameraFlows, RawClip, RGBDView, RobotTrajectory

EMBODIMENT = "free_2f85"
MOVING_THRESHOLD = 0.01
"""A point 'moves' if it gets farther than this (m) from its t = 0 position during the clip."""
TIME_BUCKETS: tuple[str, ...] = ("physics", "rendering", "flows", "other")
"""Where a clip's time goes; 'other' is scene building, planning, the filter and packing the clip."""
# Category cycle over clip indices: every category appears in every 10 consecutive clips.
CATEGORY_CYCLE: tuple[str, ...] = (
    "rigid", "articulated", "deformable", "rigid", "tool", "negative", "rigid", "articulated", "deformable", "negative",
)


@dataclass(frozen=True)
class ClipConfig:
    """Settings of one generated clip."""

    pixel_stride: int = 2
    """Keep every n-th pixel row and column when back-projecting (storage; preprocessing voxelises anyway)."""
    visibility_tol: float = 0.005
    """Depth-test tolerance (m) for per-frame visibility."""
    max_attempts: int = 25
    """Rejected attempts are retried with a derived seed up to this many times."""
    filter: filtering.FilterConfig = field(default_factory=filtering.FilterConfig)


@dataclass
class ClipResult:
    """An accepted clip and the bookkeeping of all attempts that led to it."""

    clip: RawClip
    attempts: int
    rejects: dict[str, int]
    timings: dict[str, float]
    """Seconds over all attempts in TIME_BUCKETS; together they add up to the time make_clip took."""
    moving_fraction: float


def category_for_index(clip_index: int) -> str:
    return CATEGORY_CYCLE[clip_index % len(CATEGORY_CYCLE)]


def clip_rng(seed: int, clip_index: int, attempt: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(clip_index), int(attempt)]))


def _scene_key(model: mujoco.MjModel, obj_type: np.ndarray, obj_id: np.ndarray) -> np.ndarray:
    """Per-pixel scene id: body id for geoms, nbody + flex id for flexes, -1 for nothing."""
    key = np.full(obj_type.shape, -1, dtype=np.int32)
    geom = (obj_type == OBJ_GEOM) & (obj_id >= 0)
    key[geom] = model.geom_bodyid[obj_id[geom]]
    flex = (obj_type == OBJ_FLEX) & (obj_id >= 0)
    key[flex] = model.nbody + obj_id[flex]
    return key


def camera_flows(scene: SimScene, rec: Recording, cam: int, cfg: ClipConfig) -> CameraFlows:
    """Ground-truth CameraFlows of camera `cam`: back-projected non-robot workspace pixels and their flows."""
    m = scene.model
    view = rec.views[cam]
    K, T_wc = rec.intrinsics[cam], rec.extrinsics[cam]
    P = unproject_depth(view.depth, K, T_wc)  # (H, W, 3)
    key = _scene_key(m, view.obj_type, view.obj_id)
    is_robot = np.zeros(m.nbody + m.nflex + 1, dtype=bool)
    is_robot[scene.gripper_bodies] = True
    has_depth = (view.depth > 0) & (key >= 0)
    normals = depth_image_normals(P, has_depth, key, T_wc[:3, 3])
    inside = np.all((P >= WORKSPACE_LOW) & (P <= WORKSPACE_HIGH), axis=-1)
    keep = has_depth & inside & ~is_robot[np.maximum(key, 0)]
    grid = np.zeros_like(keep)
    grid[:: cfg.pixel_stride, :: cfg.pixel_stride] = True
    keep &= grid
    rows, cols = np.nonzero(keep)
    pts = P[rows, cols]
    assign = assign_points(pts, view.obj_type[rows, cols], view.obj_id[rows, cols], m, rec.body_pos[0],
                           rec.body_mat[0], rec.flex_vert[0])
    flows = rebuild_trajectories(assign, rec.body_pos, rec.body_mat, rec.flex_vert)  # (T, Nc, 3)
    vis = np.stack([depth_visibility(flows[t], rec.depths[cam][t], K, T_wc, cfg.visibility_tol)
                    for t in range(NUM_FRAMES)])
    rgbd = RGBDView(scene.cameras[cam], view.rgb, view.depth, K, T_wc, segmentation=key)
    return CameraFlows(rgbd, flows.astype(np.float32), view.rgb[rows, cols].copy(), normals[rows, cols],
                       vis, np.ones(len(pts), dtype=bool))


def sees_objects(scene: SimScene, cams: tuple[CameraFlows, ...]) -> bool:
    """Whether any camera's scene points show something besides the table (A.6.2's candidate check).

    Points sit on their pixel centres at t = 0, so the frame-0 segmentation at their projection tells
    what each one shows.
    """
    table = scene.model.body("table").id
    for cam in cams:
        if not len(cam.colors):
            continue
        uv, _ = project_points(cam.flows[0].astype(np.float64), cam.view.intrinsics, cam.view.T_world_cam)
        col, row = nearest_pixel(uv, cam.view.intrinsics)
        if np.any(cam.view.segmentation[row, col] != table):
            return True
    return False


def indicators_from_recording(scene: SimScene, rec: Recording, cfg: filtering.FilterConfig) -> filtering.Indicators:
    """Equation-1 indicators of a recording (movable bodies = bodies with joints outside the gripper)."""
    m = scene.model
    movable = sorted({int(m.jnt_bodyid[j]) for j in range(m.njnt)} - set(scene.gripper_bodies.tolist()))
    q = rec.gripper_qpos
    ee_mat = quat_to_matrix(q[:, 3:7])  # (T, 3, 3)
    return filtering.compute_indicators(
        rec.body_pos[:, movable], rec.body_mat[:, movable], rec.flex_vert, q[:, :3], ee_mat,
        gripper_openness(q)[:, 0], q[:, 7:], rec.palm_contact, rec.finger_contact, rec.max_penetration,
        rec.unstable, FRAME_DT, cfg,
    )


def attempt_clip(seed: int, clip_index: int, attempt: int, category: str, cfg: ClipConfig):
    """One attempt: returns (RawClip or None, reject reason or None, timings, moving fraction)."""
    rng = clip_rng(seed, clip_index, attempt)
    scene = build_scene(category, rng)
    try:
        plan = make_plan(scene, rng)
    except MissingTarget:
        return None, "scene_without_target", {}, 0.0
    renderer = SceneRenderer(scene.model, IMAGE_WIDTH, IMAGE_HEIGHT)
    try:
        rec = simulate(scene, plan, renderer)
    finally:
        renderer.close()
    timings = dict(rec.timings)
    ind = indicators_from_recording(scene, rec, cfg.filter)
    reason = filtering.reject_reason(ind)
    if reason is None and category == "negative" and ind.M_o:
        reason = "negative_moved_objects"  # a free-space motion must not move anything
    if reason is None and category != "negative" and not ind.M_o:
        reason = "interaction_moved_nothing"  # the script missed: not the clip its category promises
    if reason is not None:
        return None, reason, timings, 0.0
    tic = time.perf_counter()
    cams = tuple(camera_flows(scene, rec, i, cfg) for i in range(len(scene.cameras)))
    if not sees_objects(scene, cams):
        # A.6.2: a window whose cameras all show nothing but the table (and the robot) is discarded.
        timings["flows"] = time.perf_counter() - tic
        return None, "no_visible_objects", timings, 0.0
    disp = np.concatenate([np.linalg.norm(c.flows - c.flows[:1], axis=-1).max(0) for c in cams])
    moving = float((disp > MOVING_THRESHOLD).mean()) if disp.size else 0.0
    timings["flows"] = time.perf_counter() - tic
    q = rec.gripper_qpos
    robot = RobotTrajectory(EMBODIMENT, q.astype(np.float64), gripper_openness(q).astype(np.float32))
    metadata = dict(
        category=category, behaviour=plan.behaviour, target=plan.target, seed=int(seed), clip_index=int(clip_index),
        attempt=int(attempt), indicators=ind.as_dict(), moving_fraction=moving,
        objects=[dict(name=o.name, kind=o.kind, shape=o.shape) for o in scene.objects],
        segmentation="body id for geoms, nbody + flex id for flexes, -1 for background",
        nbody=int(scene.model.nbody), gripper_body_ids=scene.gripper_bodies.tolist(),
        frame_dt=FRAME_DT, physics_timestep=float(scene.model.opt.timestep),
    )
    clip = RawClip(clip_id_for(seed, clip_index), "sim", cams, robot, metadata)
    return clip, None, timings, moving


def clip_id_for(seed: int, clip_index: int) -> str:
    return f"sim-s{int(seed)}-{int(clip_index):07d}"


def make_clip(seed: int, clip_index: int, category: str | None = None, cfg: ClipConfig | None = None) -> ClipResult:
    """Generate the accepted clip number `clip_index` of a run seeded by `seed` (retrying rejected attempts)."""
    cfg = cfg or ClipConfig()
    category = category or category_for_index(clip_index)
    if category not in CATEGORIES:
        raise ValueError(f"category: expected one of {CATEGORIES}, got {category!r}")
    rejects: dict[str, int] = {}
    totals = {k: 0.0 for k in TIME_BUCKETS}
    for attempt in range(cfg.max_attempts):
        tic = time.perf_counter()
        clip, reason, timings, moving = attempt_clip(seed, clip_index, attempt, category, cfg)
        wall = time.perf_counter() - tic
        measured = 0.0
        for k in TIME_BUCKETS[:-1]:
            totals[k] += timings.get(k, 0.0)
            measured += timings.get(k, 0.0)
        totals["other"] += max(wall - measured, 0.0)
        if clip is not None:
            return ClipResult(clip, attempt + 1, rejects, totals, moving)
        rejects[reason] = rejects.get(reason, 0) + 1
    raise RuntimeError(
        f"clip {clip_index} (seed {seed}, {category}): no accepted attempt in {cfg.max_attempts} tries: {rejects}"
    )
