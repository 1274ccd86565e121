"""Pack variable-size FlowClips into one PackedBatch (points concatenated, offsets, no padding)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from pointworld.types import FlowClip, PackedBatch, offsets_from_counts


def _cat(arrays: Sequence[np.ndarray], axis: int, dtype: torch.dtype) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(np.concatenate(arrays, axis=axis))).to(dtype)


def collate_clips(clips: Sequence[FlowClip]) -> PackedBatch:
    """Pack clips that share the number of frames T. Ground truth is packed only if every clip has it.

    Scene arrays concatenate along the point axis (sum N); robot arrays along their point axis
    (sum R) with the frame axis first: robot_positions (T, sum R, 3).
    """
    if not clips:
        raise ValueError("collate_clips: no clips to pack")
    frames = {c.robot.num_frames for c in clips}
    if len(frames) != 1:
        raise ValueError(f"collate_clips: clips have different frame counts {sorted(frames)}; use one horizon")
    with_gt = [c.future_positions is not None for c in clips]
    has_features = [c.scene.features is not None for c in clips]
    if any(has_features) and not all(has_features):
        raise ValueError("collate_clips: some clips have scene features and some do not")

    scenes = [c.scene for c in clips]
    robots = [c.robot for c in clips]
    # Each robot point carries the openness of its own gripper: (T, R) per clip.
    point_openness = [np.take_along_axis(r.gripper_openness, r.gripper_index[None, :], axis=1) for r in robots]
    batch = PackedBatch(
        scene_points=_cat([s.points for s in scenes], 0, torch.float32),
        scene_colors=_cat([s.colors for s in scenes], 0, torch.float32),
        scene_normals=_cat([s.normals for s in scenes], 0, torch.float32),
        scene_depth_valid=_cat([s.depth_valid for s in scenes], 0, torch.bool),
        scene_offsets=offsets_from_counts([s.num_points for s in scenes]),
        robot_positions=_cat([r.positions for r in robots], 1, torch.float32),
        robot_normals=_cat([r.normals for r in robots], 1, torch.float32),
        robot_openness=_cat(point_openness, 1, torch.float32),
        robot_offsets=offsets_from_counts([r.num_points for r in robots]),
        gripper_openness=torch.from_numpy(np.stack([r.gripper_openness.mean(axis=1) for r in robots])).float(),
        is_sim=torch.tensor([c.domain == "sim" for c in clips], dtype=torch.bool),
        scene_features=_cat([s.features for s in scenes], 0, torch.float32) if all(has_features) else None,
        clip_ids=tuple(c.clip_id for c in clips),
    )
    if all(with_gt):
        batch.future_positions = _cat([c.future_positions for c in clips], 1, torch.float32)
        batch.visibility = _cat([c.visibility for c in clips], 1, torch.bool)
    if all(c.robot_distance is not None for c in clips):  # else the model computes them all
        batch.robot_distance = _cat([c.robot_distance for c in clips], 1, torch.float32)
        if all(c.robot_nearest is not None for c in clips):  # indices within each clip's robot points
            batch.robot_nearest = _cat([c.robot_nearest for c in clips], 0, torch.int64)
    return batch
