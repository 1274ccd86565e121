"""Robot tokens: robot points of one clip and step that share a cell enter the backbone as one token.

A clip's robot cloud is 500 points at each of T = 11 steps: 5,500 of a planning candidate's 6,500 tokens,
although at the backbone's 1.5 cm grid the gripper covers only ~177 occupied voxels per step. Pooling the
points of each (clip, step, cell) into the mean of their raw features (position, normal, openness,
velocity, acceleration, time) keeps what the backbone can resolve and drops the repeats. The scene
features that need the robot's exact surface (the distances d_t and the robot-follow motion) are still
computed from every robot point (data.features); only the backbone's robot tokens are pooled.
"""

from __future__ import annotations

import math

import torch


def pool_robot_tokens(
    features: torch.Tensor, clip: torch.Tensor, step: torch.Tensor, low: torch.Tensor, cell: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Mean raw features of the robot points sharing a (clip, step, cell).

    features: (M, F) raw robot features, positions in channels 0..2; clip, step: (M,) int64 clip index and step
    of each point; low: (B, 3) each clip's minimum corner, the cells' origin (so the pooling moves with the
    clip); cell: the cells' edge, metres.
    Returns (P, F) pooled features, (P,) clip and (P,) step of each token, sorted by (clip, step, cell).
    """
    if not cell > 0:
        raise ValueError(f"robot token cell: must be a positive length in metres, got {cell}")
    if features.shape[0] == 0:  # no robot points: nothing to pool (and no extent to take)
        return features, clip, step
    cells = torch.floor((features[:, :3] - low[clip]) / cell).long()  # (M, 3), >= 0 up to rounding
    cells = cells - cells.amin(0, keepdim=True)
    extent = cells.amax(0) + 1  # (3,)
    num_steps = int(step.max()) + 1
    groups = clip * num_steps + step  # (M,) one group per (clip, step)
    span = math.prod(int(e) for e in extent)  # Python ints: a torch int64 product can overflow silently
    if (int(groups.max()) + 1) * span < 2**62:
        key = groups * span + (cells[:, 0] * extent[1] + cells[:, 1]) * extent[2] + cells[:, 2]
        _, token = torch.unique(key, return_inverse=True)
    else:  # a linear key would overflow int64: sort the (group, cell) rows instead
        _, token = torch.unique(torch.cat([groups[:, None], cells], 1), dim=0, return_inverse=True)
    count = int(token.max()) + 1
    sums = features.new_zeros((count, features.shape[1])).index_add_(0, token, features)
    size = torch.zeros(count, dtype=features.dtype, device=features.device).index_add_(
        0, token, torch.ones_like(token, dtype=features.dtype)
    )
    # every point of a token has the same clip and step: scatter them to read one per token
    token_clip = torch.empty(count, dtype=clip.dtype, device=clip.device).scatter_(0, token, clip)
    token_step = torch.empty(count, dtype=step.dtype, device=step.device).scatter_(0, token, step)
    return sums / size[:, None], token_clip, token_step
