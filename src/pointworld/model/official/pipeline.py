"""The release's test-time preprocessing of one clip, from an official record to OfficialInputs.

In order, as the release's test loader does it (NVlabs/PointWorld dataset_components, mode 'test'):
1. robot points: 500 gripper surface points moved by forward kinematics. The release samples them on its
   own meshes; here they come from our embodiment (`droid_panda_2f85`, robots/), so robot points, and
   everything that depends on them (the centring shift, hence the voxel grid of step 5), differ slightly;
2. cameras: per clip key, a seeded choice of `num_cameras` views (md5(seed, key, 'cam') seeds a NumPy
   RandomState: the same choice and order as the release), their points concatenated in that order;
3. centre: subtract the mean of scene and robot points at t = 0 (extrinsics follow);
4. drop scene points outside [-3, 3]^3 m at any frame;
5. grid sampling at the model's grid size: one point per 1.5 cm voxel at t = 0, the first in the order
   of NumPy's argsort of the voxels' FNV-1a hashes (scene and robot points separately), kept in that order;
6. at most max_scene_points scene points (a seeded subset, order kept); centre again;
7. features (features.py) with colours in [0, 1]; frames t > 0 of the scene are the ground truth.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
import torch

from pointworld.data.official_shards import FINGER_CLOSED, OfficialClip
from pointworld.model.official.features import robot_features, scene_features
from pointworld.model.official.model import OfficialInputs

BOUNDS = 3.0  # metres, per axis
FNV_OFFSET, FNV_PRIME = np.uint64(14695981039346656037), np.uint64(1099511628211)


@dataclass
class ReleaseSample:
    """OfficialInputs of one clip plus its ground truth in the same (centred) frame.

    flows: (T, N, 3) scene positions (flows[0] = inputs.scene_coord0); visibility, depth_valid: (T, N) bool;
    cameras: the chosen camera names in model order; shift: (3,) added to world coordinates.
    """

    inputs: OfficialInputs
    flows: np.ndarray
    visibility: np.ndarray
    depth_valid: np.ndarray
    cameras: list[str]
    shift: np.ndarray


def stable_int_hash(*parts: object) -> int:
    """The release's per-sample seed: the first 4 bytes (little-endian) of md5 over the parts' str()."""
    m = hashlib.md5()
    for p in parts:
        m.update(str(p).encode("utf-8"))
    return int.from_bytes(m.digest()[:4], byteorder="little", signed=False)


def choose_cameras(names: list[str], key: str, low: int, high: int, seed: int = 0) -> list[str]:
    """The release's deterministic camera choice for a clip key (between low and high cameras)."""
    names = sorted(names)
    low = min(max(low, 1), len(names))
    high = max(min(max(high, 1), len(names)), low)
    rs = np.random.RandomState(stable_int_hash(seed, key, "cam"))
    count = rs.randint(low, high + 1)
    return [str(n) for n in rs.choice(names, size=count, replace=False)]


def fnv_hash(grid: np.ndarray) -> np.ndarray:
    """(N, 3) non-negative int64 voxel coords -> (N,) uint64 FNV-1a-style hashes (the release's order)."""
    out = np.full(grid.shape[0], FNV_OFFSET, dtype=np.uint64)
    with np.errstate(over="ignore"):
        for j in range(grid.shape[1]):
            out = (out * FNV_PRIME) ^ grid[:, j].astype(np.uint64)
    return out


def grid_select(points: np.ndarray, grid_size: float) -> np.ndarray:
    """Indices of one point per voxel of (N, 3) points: first in argsort-of-hash order, in that order."""
    if points.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    grid = np.floor(points / grid_size).astype(np.int64)
    grid -= grid.min(axis=0)
    keys = fnv_hash(grid)
    order = np.argsort(keys)  # NumPy's default (unstable) sort, as the release
    _, counts = np.unique(keys[order], return_counts=True)
    return order[np.cumsum(np.insert(counts, 0, 0)[:-1])]


def _shift_extrinsic(extrinsic: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """World -> camera for coordinates moved by -shift (p' = p - shift): E' = E with t += R shift."""
    out = extrinsic.copy()
    out[:3, 3] = out[:3, 3] + out[:3, :3] @ shift
    return out


def release_sample(clip: OfficialClip, robot_flows: np.ndarray, robot_normals: np.ndarray, grid_size: float,
                   num_cameras: tuple[int, int] = (2, 2), max_scene_points: int = 12000, seed: int = 0,
                   domain: str = "droid") -> ReleaseSample:  # fmt: skip
    """The model inputs of one record. robot_flows, robot_normals: (T, R, 3) world frame (see module)."""
    names = choose_cameras([c.name for c in clip.cameras], clip.key, num_cameras[0], num_cameras[1], seed)
    cams = [clip.camera(n) for n in names]
    flows = np.concatenate([c.flows() for c in cams], axis=1)  # (T, N, 3)
    colors = np.concatenate([c.scene_colors for c in cams], axis=1)
    normals = np.concatenate([c.normals() for c in cams], axis=1)
    vis = np.concatenate([c.scene_visibility for c in cams], axis=1)
    valid = np.concatenate([c.scene_depth_valid_mask for c in cams], axis=1)
    extrinsics = [c.extrinsic.copy() for c in cams]
    robot = robot_flows.astype(np.float32).copy()
    robot_n = robot_normals.astype(np.float32)
    total = np.zeros(3, dtype=np.float32)

    def centre() -> None:
        nonlocal flows, robot, total
        s = np.concatenate([flows[0], robot[0]], axis=0).mean(axis=0).astype(np.float32)
        flows, robot, total = flows - s, robot - s, total - s
        for e in extrinsics:
            e[:3, 3] = e[:3, 3] + e[:3, :3] @ s

    centre()
    keep = np.all((flows >= -BOUNDS) & (flows <= BOUNDS), axis=(0, 2))
    sel = np.flatnonzero(keep)
    sel = sel[grid_select(flows[0, sel], grid_size)]
    if sel.size > max_scene_points:
        rs = np.random.RandomState(stable_int_hash(seed, clip.key, "scene"))
        sel = sel[np.sort(rs.choice(sel.size, max_scene_points, replace=False))]
    rsel = grid_select(robot[0], grid_size)
    flows, colors, normals, vis, valid = flows[:, sel], colors[:, sel], normals[:, sel], vis[:, sel], valid[:, sel]
    robot, robot_n = robot[:, rsel], robot_n[:, rsel]
    centre()
    gripper = torch.from_numpy(clip.gripper_open.astype(np.float32))
    robot_t, x0 = torch.from_numpy(robot), torch.from_numpy(flows[0].copy())
    scene_feat = scene_features(x0, torch.from_numpy(colors[0].astype(np.float32) / 255.0),
                                torch.from_numpy(normals[0].copy()), gripper, robot_t)  # fmt: skip
    inputs = OfficialInputs(
        scene_coord0=x0, scene_features=scene_feat, scene_exists=torch.ones(x0.shape[0], dtype=torch.bool),
        robot_flows=robot_t, robot_features=robot_features(robot_t, torch.from_numpy(robot_n.copy()), gripper),
        robot_exists=torch.ones(robot.shape[:2], dtype=torch.bool),
        rgb=torch.from_numpy(np.stack([c.rgb() for c in cams])),
        depth=torch.from_numpy(np.stack([c.depth() for c in cams])),
        intrinsic=torch.from_numpy(np.stack([c.intrinsic for c in cams])),
        extrinsic=torch.from_numpy(np.stack(extrinsics).astype(np.float32)), domain=domain,
    )  # fmt: skip
    return ReleaseSample(inputs, flows, vis, valid, names, total)


def robot_points(clip: OfficialClip, num_points: int = 500) -> tuple[np.ndarray, np.ndarray]:
    """(T, R, 3) positions and normals of our 2F-85 surface points for a record's joint trajectory."""
    from pointworld.robots.embodiments import get_embodiment
    from pointworld.types import RobotTrajectory

    openness = np.clip(1.0 - clip.gripper_positions.astype(np.float64) / FINGER_CLOSED, 0.0, 1.0)
    traj = RobotTrajectory("droid_panda_2f85", clip.joint_positions.astype(np.float64),
                           openness.astype(np.float32)[:, None])  # fmt: skip
    flows = get_embodiment(traj.embodiment).robot_flows(traj, num_points)
    return np.asarray(flows.positions, np.float32), np.asarray(flows.normals, np.float32)
