"""Per-point input features of supplementary Table 2, computed on a PackedBatch (torch).

Scene point i of a clip with T frames (one row per point, computed at t = 0 only):
    [ x0 (3) | color (3) | normal (3) | g_0 .. g_{T-1} (T) | d_0 .. d_{T-1} (T) ]      -> 9 + 2T
with g_t the clip's gripper openness at step t (mean over its grippers) and
d_t = min_j || x0_i - r_{t,j} || the distance to the clip's nearest robot point at step t.

Robot point j at step t:
    [ p_t (3) | magenta (1, 0, 1) (3) | n_t (3) | openness of its gripper at t (1) |
      v_t (3) | a_t (3) | t / (T - 1) (1) ]                                           -> 17
with v, a mid-point finite differences over time (pointworld.geometry.differences):
v_t = (p_{t+1} - p_{t-1}) / (2 dt) for interior t and v_0 = v_{T-1} = 0 (the robot is at rest at the
window edges); a is the same rule on v.
The last channel is a normalised time index so the model can tell the steps apart.

Optional (ModelConfig.robot_follow_features): 3H more scene channels, robot_follow_displacements.
"""

from __future__ import annotations

import dataclasses

import torch

from pointworld.geometry.differences import DEFAULT_DT, finite_differences
from pointworld.geometry.neighbors import (
    nearest_robot_distance_torch,
    nearest_robot_index,
    nearest_robot_points,
    nearest_robot_points_packed,
)
from pointworld.types import FlowClip, PackedBatch

DT = DEFAULT_DT
"""Seconds between frames (10 steps of 0.1 s)."""

ROBOT_FEATURE_DIM = 17
ROBOT_COLOR = (1.0, 0.0, 1.0)
"""Constant magenta tag of robot points (Table 2)."""

ROBOT_FEATURE_LAYOUT: dict[str, slice] = {
    "position": slice(0, 3),
    "color": slice(3, 6),
    "normal": slice(6, 9),
    "openness": slice(9, 10),
    "velocity": slice(10, 13),
    "acceleration": slice(13, 16),
    "time": slice(16, 17),
}


def SCENE_FEATURE_DIM(num_frames: int) -> int:  # noqa: N802 (named like the constant it stands for)
    """Width of the scene features for T = num_frames frames: 9 + 2T."""
    return 9 + 2 * num_frames


def scene_feature_layout(num_frames: int) -> dict[str, slice]:
    """Channel slices of `scene_features` for T = num_frames."""
    T = num_frames
    return {
        "position": slice(0, 3),
        "color": slice(3, 6),
        "normal": slice(6, 9),
        "gripper_openness": slice(9, 9 + T),
        "robot_distance": slice(9 + T, 9 + 2 * T),
    }


def scene_features(batch: PackedBatch) -> torch.Tensor:
    """(sum N, 9 + 2T) scene features of every packed scene point (layout in the module doc)."""
    T = batch.num_frames
    clip = batch.scene_batch_index()  # (sum N,)
    openness = batch.gripper_openness.to(batch.scene_points.dtype)[clip]  # (sum N, T)
    if batch.robot_distance is not None:  # computed by a data worker (with_robot_distance)
        distance = batch.robot_distance.to(batch.scene_points.dtype)
    else:
        distance = nearest_robot_distance_torch(
            batch.scene_points, batch.scene_offsets, batch.robot_positions, batch.robot_offsets
        )  # (T, sum N)
    features = torch.cat(
        [batch.scene_points, batch.scene_colors, batch.scene_normals, openness, distance.transpose(0, 1)],
        dim=1,
    )
    assert features.shape[1] == SCENE_FEATURE_DIM(T)
    return features


def with_robot_distance(clip: FlowClip) -> FlowClip:
    """The clip with its Table-2 distances d_t and t = 0 nearest-robot-point indices precomputed
    (FlowClip.robot_distance, robot_nearest), the same values scene_features and robot_follow_displacements would
    compute. A training DataLoader worker runs it (pointworld.train.data.ClipStream), so the nearest-robot-point
    searches (as kd-tree queries ~10 % of a training step) overlap the model's forward and backward. A clip that
    has its distances already (build_flow_clip's distance cache) is returned as it is."""
    if clip.robot_distance is not None:
        return clip
    distance, nearest = nearest_robot_points(clip.scene.points, clip.robot.positions)  # (T, N) float32, (T, N)
    return dataclasses.replace(clip, robot_distance=distance, robot_nearest=nearest[0])


def robot_queries(batch: PackedBatch) -> tuple[PackedBatch, torch.Tensor | None]:
    """The batch with its Table-2 distances (PackedBatch.robot_distance) and the (sum N,) t = 0 nearest-robot-point
    indices that robot_follow_displacements takes, from one nearest_robot_points search per clip: the indices are
    step 0's search again. A batch that brings its distances (a data worker's) comes back as it is, with the indices
    that came with them (PackedBatch.robot_nearest) or None; so does a batch not on the CPU, and each function then
    computes what it needs."""
    if batch.robot_distance is not None:
        return batch, batch.robot_nearest
    if batch.scene_points.device.type != "cpu":
        return batch, None
    distance, nearest = nearest_robot_points_packed(
        batch.scene_points, batch.scene_offsets, batch.robot_positions, batch.robot_offsets
    )  # (T, sum N), (sum N,)
    return dataclasses.replace(batch, robot_distance=distance), nearest


def robot_features(batch: PackedBatch, dt: float = DT) -> torch.Tensor:
    """(T, sum R, 17) robot features of every packed robot point at every step (layout in the module doc)."""
    positions = batch.robot_positions  # (T, sum R, 3)
    T, R, _ = positions.shape
    velocity, acceleration = finite_differences(positions, dt)
    color = positions.new_tensor(ROBOT_COLOR).expand(T, R, 3)
    time = (torch.arange(T, dtype=positions.dtype, device=positions.device) / max(T - 1, 1)).view(T, 1, 1)
    features = torch.cat(
        [
            positions,
            color,
            batch.robot_normals.to(positions.dtype),
            batch.robot_openness.to(positions.dtype).unsqueeze(-1),
            velocity,
            acceleration,
            time.expand(T, R, 1),
        ],
        dim=-1,
    )
    assert features.shape[-1] == ROBOT_FEATURE_DIM
    return features


def robot_follow_displacements(batch: PackedBatch, nearest: torch.Tensor | None = None) -> torch.Tensor:
    """(sum N, 3H) per scene point: r_{t,j} - r_{0,j} for t = 1..H (step-major, xyz inner), j = the clip's
    robot point nearest to the scene point at t = 0 (`nearest`: those (sum N,) indices within each clip's robot
    points when already known: robot_queries gives them from the distances' queries, once per run of clips with
    one scene and start, as a planner packs its candidates).

    What a point rigidly attached to its nearest robot point would do (the gripper_follow heuristic's
    motion, before its radius gate): an input that makes grasped and carried objects a copy, not an
    inference across the attention window. Together with the distances d_t the model can tell attached
    points (d_0 ~ 0) from the rest. ModelConfig.robot_follow_features appends it to the scene features.
    """
    robot = batch.robot_positions.to(batch.scene_points.dtype)  # (T, sum R, 3)
    r_off = batch.robot_offsets.to(robot.device)
    empty = torch.nonzero(r_off[1:] == r_off[:-1]).flatten().tolist()
    if empty:
        raise ValueError(f"robot_offsets: clip {empty[0]} has no robot points")
    if nearest is None:
        s_off, r_cpu = batch.scene_offsets.tolist(), batch.robot_offsets.tolist()
        parts = [nearest_robot_index(batch.scene_points[s_off[b] : s_off[b + 1]], robot[0, r_cpu[b] : r_cpu[b + 1]])
                 for b in range(len(s_off) - 1)]  # fmt: skip
        nearest = torch.cat([p.to(robot.device) for p in parts])  # (sum N,) within each clip's robot points
    # one gather for the whole batch, not one per clip: a planner's batch holds dozens of candidates
    index = nearest.to(robot.device) + r_off[:-1][batch.scene_batch_index().to(robot.device)]  # into all robot points
    # every robot point's r_t - r_0 first, then one row gather: the displacements already lie in the output's
    # step-major layout, and indexing (T, sum R, 3) along its middle axis was 4x slower (a K = 16 planning batch)
    T = robot.shape[0]
    flat = robot.transpose(0, 1).reshape(robot.shape[1], 3 * T)  # (sum R, 3T): [r_0, r_1, ..., r_H]
    moves = flat[:, 3:] - flat[:, :3].repeat(1, T - 1)  # (sum R, 3H)
    return moves.index_select(0, index)


