"""RawClip -> FlowClip: the data pipeline of supplementary Table 1.

Order of operations (each documented in its own module):
  1. camera subsampling (`preprocess.choose_cameras`) and fusion into one scene cloud;
  2. robot flows by forward kinematics (`pointworld.robots.compute_robot_flows`), unless given;
  3. bounds filter: drop scene points that ever leave [-a, a]^3 during the clip;
  4. centring: subtract the mean of the first-frame scene and robot points (together) from all
     positions; `scene.source_points` keeps the original world positions for 2D features;
  5. voxel sampling at t = 0 (deterministic: the point nearest each voxel centre), the same
     indices for every step;
  6. multi-sphere cropping far from the robot toward `max_scene_points`;
  7. caps: random (strided when deterministic) subsampling to `max_scene_points` scene points and
     `max_robot_points` robot points;
  8. with a generator only: random yaw, scaling and reflection of scene points, normals, future
     flows and robot flows together, then chromatic auto-contrast, translation and jitter;
  9. views resized to `image_size` for the 2D encoder.

With rng None every step is deterministic and no augmentation runs (evaluation): the same input
gives the same bytes. The supervision mask is visibility[1:] & depth_valid.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from pointworld.config import PreprocessConfig
from pointworld.data.augment import augment_colors, sample_geometric
from pointworld.data.preprocess import choose_cameras, fuse_cameras, resize_view
from pointworld.geometry.bounds import within_bounds_over_clip
from pointworld.geometry.crop import cap_indices, crop_spheres
from pointworld.geometry.voxel import voxel_sample_indices
from pointworld.types import FlowClip, RawClip, RobotFlows, SceneState

if TYPE_CHECKING:  # the cache's kd-trees load scipy; only a caller that passes one needs it
    from pointworld.data.distance_cache import DistanceCache

_POSITIVE = ("workspace_half_extent", "voxel_size", "max_scene_points", "max_robot_points")
_NON_NEGATIVE = ("crop_max_spheres", "crop_buffer", "yaw_range", "color_translate_ratio", "color_jitter_std")
_FRACTIONS = (
    "reflect_prob", "autocontrast_prob", "autocontrast_blend_max", "color_translate_prob", "color_jitter_prob",
)  # fmt: skip


def check_preprocess_config(cfg: PreprocessConfig) -> None:
    """Raise ValueError naming the first PreprocessConfig field outside its valid range."""
    for name in _POSITIVE + _NON_NEGATIVE + _FRACTIONS:
        value = getattr(cfg, name)
        if name in _POSITIVE and not value > 0:
            raise ValueError(f"PreprocessConfig.{name}: must be positive, got {value}")
        if name in _NON_NEGATIVE and not value >= 0:
            raise ValueError(f"PreprocessConfig.{name}: must be non-negative, got {value}")
        if name in _FRACTIONS and not 0 <= value <= 1:
            raise ValueError(f"PreprocessConfig.{name}: must lie in [0, 1], got {value}")
    for name in ("crop_radius_range", "scale_range"):
        lo, hi = getattr(cfg, name)
        if not 0 < lo <= hi:
            raise ValueError(f"PreprocessConfig.{name}: expected (min, max) with 0 < min <= max, got {(lo, hi)}")
    width, height = cfg.image_size
    if not (int(width) == width > 0 and int(height) == height > 0):
        raise ValueError(f"PreprocessConfig.image_size: expected positive (width, height), got {cfg.image_size}")
    if cfg.num_cameras is not None and cfg.num_cameras < 1:
        raise ValueError(f"PreprocessConfig.num_cameras: expected at least 1 or None, got {cfg.num_cameras}")


def _robot_flows_for(raw: RawClip, num_points: int) -> RobotFlows:
    # Imported here so the data pipeline loads without the robot models (and MuJoCo) until needed.
    from pointworld.robots import compute_robot_flows

    return compute_robot_flows(raw.robot, num_points=num_points)


def build_flow_clip(
    raw: RawClip,
    cfg: PreprocessConfig,
    rng: np.random.Generator | None,
    camera_names: list[str] | None = None,
    robot_flows: RobotFlows | None = None,
    distance_cache: DistanceCache | None = None,
) -> FlowClip:
    """Turn a stored clip into a model sample (Table 1).

    raw: the stored clip; cfg: preprocessing settings; rng: None for deterministic evaluation (no
    augmentation), a generator for training; camera_names: fuse exactly these views; robot_flows:
    (T, R, 3) flows in the cameras' world frame to use instead of running forward kinematics on
    raw.robot; distance_cache: also give the clip its Table-2 robot distances and t = 0 nearest robot points
    (FlowClip.robot_distance, robot_nearest), read from or added to this cache (pointworld.data.distance_cache)
    where every robot point is kept. Returns a FlowClip whose metadata["preprocess"] records the cameras, the
    centre and the sampled augmentation.
    """
    check_preprocess_config(cfg)
    cameras = choose_cameras(raw.cameras, cfg.num_cameras, rng, camera_names)
    fused = fuse_cameras(cameras)
    robot = robot_flows if robot_flows is not None else _robot_flows_for(raw, cfg.max_robot_points)
    T = fused.flows.shape[0]
    if robot.num_frames != T:
        raise ValueError(f"robot_flows: {robot.num_frames} frames, but the clip's cameras have {T}")

    # Selections are composed as indices into the fused cloud; arrays are gathered once at the end.
    index = np.flatnonzero(within_bounds_over_clip(fused.flows, cfg.workspace_half_extent))
    if len(index) == 0:
        raise ValueError(
            f"clip {raw.clip_id}: no scene points stay inside the workspace cube of half size "
            f"{cfg.workspace_half_extent} m"
        )
    first = fused.flows[0, index].astype(np.float64)  # (N, 3) world positions at t = 0
    centre = np.concatenate([first, robot.positions[0].astype(np.float64)]).mean(axis=0)  # (3,)

    voxel_index = index[voxel_sample_indices(first - centre, cfg.voxel_size)]  # (N_voxel,) into the fused cloud
    voxel_points = fused.flows[0, voxel_index]  # (N_voxel, 3) world positions at t = 0
    robot_path = (robot.positions.astype(np.float64) - centre).reshape(-1, 3)  # (T * R, 3) all steps
    keep, _, _ = crop_spheres(
        voxel_points - centre,
        robot_path,
        cfg.max_scene_points,
        max_spheres=cfg.crop_max_spheres,
        radius_range=cfg.crop_radius_range,
        buffer=cfg.crop_buffer,
        rng=rng,
    )
    picked = np.flatnonzero(keep)
    picked = picked[cap_indices(len(picked), cfg.max_scene_points, rng)]  # (N,) into voxel_index
    index = voxel_index[picked]
    robot_index = cap_indices(robot.num_points, cfg.max_robot_points, rng)

    scene = fused.take(index)
    flows = (scene.flows.astype(np.float64) - centre).astype(np.float32)  # (T, N, 3)
    normals = scene.normals
    colors = scene.colors
    robot_pos = (robot.positions[:, robot_index].astype(np.float64) - centre).astype(np.float32)  # (T, R, 3)
    robot_normals = robot.normals[:, robot_index]
    augmentation = None
    scale = 1.0
    if rng is not None:
        geo = sample_geometric(rng, cfg)
        scale = geo.scale
        flows, normals = geo.apply_points(flows), geo.apply_normals(normals)
        robot_pos, robot_normals = geo.apply_points(robot_pos), geo.apply_normals(robot_normals)
        colors = augment_colors(colors, rng, cfg)
        augmentation = geo.to_dict()

    width, height = cfg.image_size
    metadata = dict(raw.metadata)
    metadata["preprocess"] = {
        "cameras": [c.name for c in cameras],
        "centre": centre.tolist(),
        "augmentation": augmentation,
    }
    return FlowClip(
        scene=SceneState(
            points=np.ascontiguousarray(flows[0]),
            colors=np.ascontiguousarray(colors, dtype=np.float32),
            normals=np.ascontiguousarray(normals, dtype=np.float32),
            depth_valid=scene.depth_valid,
            source_points=np.ascontiguousarray(scene.flows[0], dtype=np.float32),
        ),
        robot=RobotFlows(
            positions=np.ascontiguousarray(robot_pos),
            normals=np.ascontiguousarray(robot_normals, dtype=np.float32),
            gripper_openness=robot.gripper_openness.astype(np.float32, copy=False),
            gripper_index=robot.gripper_index[robot_index],
        ),
        domain=raw.domain,
        future_positions=np.ascontiguousarray(flows[1:]),
        visibility=np.ascontiguousarray(scene.visibility[1:] & scene.depth_valid[None, :]),
        views=tuple(resize_view(c.view, width, height) for c in cameras),
        clip_id=raw.clip_id,
        metadata=metadata,
        **_robot_queries(distance_cache, voxel_points, robot, robot_index, picked, scale),
    )


def _robot_queries(cache: DistanceCache | None, voxel_points: np.ndarray, robot: RobotFlows,
                   robot_index: np.ndarray, picked: np.ndarray, scale: float) -> dict[str, np.ndarray]:  # fmt: skip
    """FlowClip's robot_distance, (T, N) float32 Table-2 distances of the picked scene points, and robot_nearest,
    their (N,) t = 0 nearest robot points; none without a cache or when the robot points were subsampled (their
    distances would differ on every visit).

    voxel_points (N_voxel, 3): the voxel-sampled cloud at t = 0; picked (N,) the clip's points among them.
    voxel_points and robot.positions (T, R, 3) are world positions: the clip's centring and
    augmentation A = F · s · Rz leave distances unchanged up to the factor s (and nearest points unchanged), so
    the cached values of the voxel-sampled cloud serve every crop and augmentation of it. With every robot point
    kept, their indices are the clip's own."""
    if cache is None or len(robot_index) != robot.num_points:
        return {}
    distance, nearest = cache.queries(voxel_points, robot.positions)  # (T, N_voxel) float64, (N_voxel,)
    return {"robot_distance": (distance[:, picked] * scale).astype(np.float32), "robot_nearest": nearest[picked]}
