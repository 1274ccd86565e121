"""Distance from scene points to the nearest robot point at each step (Table 2: d_{t,i}).

d[t, i] = min_j || x0_i - r_{t, j} ||, with x0 the scene points at t = 0 and r_t the robot points
at step t. Memory stays bounded by working in chunks.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

from pointworld.geometry.nearest_gemm import fits_gemm, nearest_points_gemm

# Up to this many robot points per step, nearest_robot_points searches by certified GEMMs (nearest_gemm), beyond it
# by kd-trees: brute force grows with R, a tree's query with log R (`benchmarks/kdtree.py`, 3k scene points of the
# synthetic clouds: the GEMMs took 1.0-1.1x the trees' time at R = 1000, 1.6-1.8x at 2000, 0.7-1.0x at 500;
# 0.4-0.7x on simulated clips at 500).
GEMM_MAX_ROBOT_POINTS = 1024
# torch path: at most this many (scene, robot) pairs per distance block (64 MiB of float32).
PAIR_BUDGET = 16 * 1024 * 1024


def robot_kdtree(points: np.ndarray) -> cKDTree:
    """A kd-tree over one step's robot points (R, 3), built for nearest-neighbour queries from the scene.

    Sliding-midpoint splits (balanced_tree=False) and no node shrinking (compact_nodes=False): build + query
    took 1.03-1.14x less time than scipy's default median splits on simulated training clips (3.3k-3.7k scene
    points, 500 robot points) and 1.3-1.65x less on benchmarks/model.py's synthetic gripper blobs (1k-12k
    scene points; `benchmarks/kdtree.py --data DIR`). The nearest distance is exact either way; only which of
    two equally near points is returned may differ.
    """
    return cKDTree(points, balanced_tree=False, compact_nodes=False)


def nearest_robot_distance(scene_points: np.ndarray, robot_positions: np.ndarray, dtype=np.float32) -> np.ndarray:
    """scene_points (N, 3), robot_positions (T, R, 3) -> (T, N) distances (computed in float64 by
    nearest_robot_points), returned as `dtype` (float32 by default)."""
    return nearest_robot_points(scene_points, robot_positions, dtype)[0]


def nearest_robot_points(
    scene_points: np.ndarray, robot_positions: np.ndarray, dtype=np.float32
) -> tuple[np.ndarray, np.ndarray]:
    """nearest_robot_distance's (T, N) distances and the (T, N) int64 index in [0, R) of the robot point they are
    measured to, from the same search: certified float32 GEMMs for up to GEMM_MAX_ROBOT_POINTS robot points
    (pointworld.geometry.nearest_gemm), a kd-tree per step beyond; the distances are the same to the last bit."""
    scene_points = np.asarray(scene_points, dtype=np.float64)
    robot_positions = np.asarray(robot_positions, dtype=np.float64)
    if scene_points.ndim != 2 or scene_points.shape[1] != 3:
        raise ValueError(f"scene_points: expected shape (N, 3), got {scene_points.shape}")
    if robot_positions.ndim != 3 or robot_positions.shape[2] != 3 or robot_positions.shape[1] == 0:
        raise ValueError(f"robot_positions: expected shape (T, R>0, 3), got {robot_positions.shape}")
    if robot_positions.shape[1] <= GEMM_MAX_ROBOT_POINTS and fits_gemm(scene_points, robot_positions):
        distance, index = nearest_points_gemm(scene_points, robot_positions)
        return distance.astype(dtype, copy=False), index
    distance = np.empty((robot_positions.shape[0], len(scene_points)), dtype=dtype)
    index = np.empty(distance.shape, dtype=np.int64)
    for t, robot in enumerate(robot_positions):
        distance[t], index[t] = robot_kdtree(robot).query(scene_points, k=1)
    return distance, index


def nearest_robot_index(query: torch.Tensor, ref: torch.Tensor, block: int = 4096) -> torch.Tensor:
    """(M,) int64 index into ref (R, 3) of each query point's (M, 3) nearest ref point, on query's device: on the
    CPU nearest_robot_points' exact float64 search; elsewhere torch.cdist's argmin in blocks of `block` rows."""
    if query.device.type == "cpu":
        _, index = nearest_robot_points(query.detach().double().numpy(), ref.detach().double().numpy()[None])
        return torch.from_numpy(index[0])
    parts = [torch.cdist(query[i : i + block], ref).argmin(dim=1) for i in range(0, query.shape[0], block)]
    return torch.cat(parts) if parts else query.new_zeros(0, dtype=torch.long)


def nearest_robot_distance_torch(
    scene_points: torch.Tensor,
    scene_offsets: torch.Tensor,
    robot_positions: torch.Tensor,
    robot_offsets: torch.Tensor,
    pair_budget: int = PAIR_BUDGET,
    method: str = "auto",
) -> torch.Tensor:
    """Packed batch version: each clip's scene points only see that clip's robot points.

    scene_points: (sum N, 3); scene_offsets: (B + 1,); robot_positions: (T, sum R, 3);
    robot_offsets: (B + 1,). Returns (T, sum N) distances, same dtype/device as scene_points.
    method: "kdtree" (nearest_robot_points per clip on the CPU: certified GEMMs or kd-trees; about 10x faster
    there), "matmul" (blocked tensor maths, for accelerators) or "auto" (kdtree for CPU tensors, matmul
    otherwise). Not differentiable.
    """
    if method not in ("auto", "kdtree", "matmul"):
        raise ValueError(f"method: expected 'auto', 'kdtree' or 'matmul', got {method!r}")
    if method == "kdtree" or (method == "auto" and scene_points.device.type == "cpu"):
        return nearest_robot_points_packed(scene_points, scene_offsets, robot_positions, robot_offsets)[0]
    T = robot_positions.shape[0]
    out = scene_points.new_empty((T, scene_points.shape[0]))
    s_off, r_off = scene_offsets.tolist(), robot_offsets.tolist()
    for b in range(len(s_off) - 1):
        robot = robot_positions[:, r_off[b] : r_off[b + 1]].to(scene_points.dtype)  # (T, R_b, 3)
        if robot.shape[1] == 0:
            raise ValueError(f"robot_offsets: clip {b} has no robot points")
        chunk = max(1, pair_budget // (T * robot.shape[1]))
        for start in range(s_off[b], s_off[b + 1], chunk):
            stop = min(start + chunk, s_off[b + 1])
            x = scene_points[start:stop]  # (C, 3)
            out[:, start:stop] = _nearest_distance_block(x, robot)
    return out


def _nearest_distance_block(x: torch.Tensor, robot: torch.Tensor) -> torch.Tensor:
    """x (C, 3), robot (T, R, 3) -> (T, C) nearest distances.

    The nearest robot point is found with one batched matrix product (|x|^2 + |r|^2 - 2 x.r), which
    is fast but loses precision for small distances; the distance to that point is then recomputed
    exactly from the coordinate differences. The product stays in x's precision inside an autocast region (a bf16
    forward on a GPU computes its features there): in bf16 its argmin could pick a point centimetres farther.
    """
    with torch.autocast(x.device.type, enabled=False):
        return _nearest_distance_block_full_precision(x, robot)


def _nearest_distance_block_full_precision(x: torch.Tensor, robot: torch.Tensor) -> torch.Tensor:
    T = robot.shape[0]
    x2 = (x * x).sum(-1)  # (C,)
    r2 = (robot * robot).sum(-1)  # (T, R)
    xs = x.unsqueeze(0).expand(T, -1, -1)  # (T, C, 3)
    d2 = torch.baddbmm(
        r2.unsqueeze(1) + x2.view(1, -1, 1), xs, robot.transpose(1, 2), alpha=-2.0
    )  # (T, C, R)
    nearest = torch.gather(robot, 1, d2.argmin(dim=2).unsqueeze(-1).expand(-1, -1, 3))  # (T, C, 3)
    return (xs - nearest).norm(dim=-1)


def nearest_robot_points_packed(
    scene_points: torch.Tensor,
    scene_offsets: torch.Tensor,
    robot_positions: torch.Tensor,
    robot_offsets: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The packed batch's (T, sum N) distances (scene_points' dtype and device) and (sum N,) int64 index, within its
    clip's robot points, of each scene point's nearest robot point at t = 0 (robot_follow_displacements'), from one
    nearest_robot_points search per clip on the CPU.

    A clip whose scene points and step-0 robot points equal the clip before's (a planner's K candidates of one
    scene, all starting from the robot's current pose) copies that clip's step 0 instead of querying it again.
    """
    scene = scene_points.detach().cpu().double().numpy()
    robot = robot_positions.detach().cpu().double().numpy()
    s_off, r_off = scene_offsets.tolist(), robot_offsets.tolist()
    out = np.empty((robot.shape[0], len(scene)), dtype=np.float64)
    first = np.empty(len(scene), dtype=np.int64)
    for b in range(len(s_off) - 1):
        if r_off[b + 1] == r_off[b]:
            raise ValueError(f"robot_offsets: clip {b} has no robot points")
        points, clip_robot = scene[s_off[b] : s_off[b + 1]], robot[:, r_off[b] : r_off[b + 1]]
        columns, before = slice(s_off[b], s_off[b + 1]), slice(s_off[b - 1], s_off[b]) if b else None
        if b > 0 and same_start(scene, s_off, robot, r_off, b):
            out[0, columns], first[columns] = out[0, before], first[before]
            out[1:, columns] = nearest_robot_distance(points, clip_robot[1:])
        else:
            out[:, columns], index = nearest_robot_points(points, clip_robot)
            first[columns] = index[0]
    distance = torch.from_numpy(out).to(device=scene_points.device, dtype=scene_points.dtype)
    return distance, torch.from_numpy(first)


def same_start(scene: np.ndarray, scene_offsets: list[int], robot: np.ndarray, robot_offsets: list[int],
               b: int) -> bool:  # fmt: skip
    """Whether packed clip b (b > 0) has clip b - 1's scene points and step-0 robot points, value for value.

    scene: (sum N, 3) and robot: (T, sum R, 3) arrays; *_offsets: (B + 1) lists.
    """
    s0, s1, s2 = scene_offsets[b - 1 : b + 2]
    r0, r1, r2 = robot_offsets[b - 1 : b + 2]
    if s1 - s0 != s2 - s1 or r1 - r0 != r2 - r1:
        return False
    return np.array_equal(robot[0, r0:r1], robot[0, r1:r2]) and np.array_equal(scene[s0:s1], scene[s1:s2])
