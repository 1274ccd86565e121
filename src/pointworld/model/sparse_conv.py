"""Submanifold sparse 3x3x3 convolution in pure PyTorch (no spconv, no custom kernels).

Points live in voxels of an integer grid; several points may share a voxel (e.g. a robot point and a
scene point, or one robot point at several time steps). Neighbours are found on a voxel hash: the
voxel keys are sorted once and each of the 26 neighbour offsets is looked up with `searchsorted`;
each offset's occupied (voxel, neighbour) pairs are gathered, multiplied by that offset's weight and
summed back with `index_add_`.
Output exists only at occupied sites (submanifold). For point i in voxel v:

    out_i = W_centre x_i + sum_{k != centre} W_k mean{x_j : j in voxel v + k} + b

so with one point per voxel this is exactly a dense `conv3d` (cross-correlation, padding 1) read at the
occupied voxels, and with shared voxels each point keeps its own centre term. The result depends on the
set of points, not on their order, and clips never see each other (the clip index is part of the key).

The optional spconv backend is not provided: spconv's CPU backward fails with this torch (DESIGN.md),
and it is not installed; the pure-PyTorch path is the only one.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import torch
from torch import nn

# The 27 offsets in (dx, dy, dz) order matching conv3d's kernel index (dx + 1, dy + 1, dz + 1).
OFFSETS = torch.tensor(list(itertools.product((-1, 0, 1), repeat=3)), dtype=torch.int64)  # (27, 3)
CENTRE = 13
_AXIS_BITS = 18  # coordinates + 1 must fit in 18 bits; the clip index takes the bits above 54
MAX_CLIPS = 1 << (64 - 3 * _AXIS_BITS)  # 10 bits of clip index: more would wrap around and merge clips


def voxel_keys(grid: torch.Tensor, batch: torch.Tensor) -> torch.Tensor:
    """(N, 3) int64 voxel coords (may be -1 for neighbour queries) and (N,) clip index -> (N,) int64 keys."""
    g = grid + 1
    return (batch.long() << (3 * _AXIS_BITS)) | (g[:, 0] << (2 * _AXIS_BITS)) | (g[:, 1] << _AXIS_BITS) | g[:, 2]


@dataclass
class VoxelNeighbours:
    """Neighbourhood structure of one level of a packed cloud.

    point_voxel: (N,) index of each point's voxel in [0, M); voxel_count: (M, 1) points per voxel;
    pairs: for each non-centre offset k, (k, dst, src): voxel src = voxel dst + OFFSETS[k] (only the
    occupied ones: surfaces fill about a third of the 26 neighbours, so gathering pairs, not all 26
    slots, moves ~3x less memory).
    """

    point_voxel: torch.Tensor
    voxel_count: torch.Tensor
    pairs: tuple[tuple[int, torch.Tensor, torch.Tensor], ...]

    @property
    def num_voxels(self) -> int:
        return int(self.voxel_count.shape[0])

    @property
    def one_point_per_voxel(self) -> bool:
        return self.num_voxels == int(self.point_voxel.shape[0])


def build_neighbours(grid: torch.Tensor, batch: torch.Tensor) -> VoxelNeighbours:
    """Voxel hash of a packed cloud. grid: (N, 3) int64 coords in [0, 2^18 - 2); batch: (N,) clip index."""
    if grid.numel() and (int(grid.min()) < 0 or int(grid.max()) >= (1 << _AXIS_BITS) - 2):
        raise ValueError(f"grid: voxel coordinates must lie in [0, {(1 << _AXIS_BITS) - 2})")
    if batch.numel() and (int(batch.min()) < 0 or int(batch.max()) >= MAX_CLIPS):
        raise ValueError(f"batch: clip indices must lie in [0, {MAX_CLIPS}) (split larger batches)")
    keys = voxel_keys(grid.long(), batch)
    unique_keys, point_voxel = torch.unique(keys, sorted=True, return_inverse=True)
    m = unique_keys.numel()
    count = torch.zeros(m, dtype=torch.float32, device=grid.device).index_add_(
        0, point_voxel, torch.ones_like(point_voxel, dtype=torch.float32)
    )
    # A neighbour's key is the voxel's key plus a per-offset constant (the coordinate fields never
    # carry: coordinates stay inside [0, 2^18 - 2)), and offset -k's pairs are offset k's pairs swapped,
    # so only the 13 offsets before the centre are searched.
    pairs: dict[int, tuple[int, torch.Tensor, torch.Tensor]] = {}
    for k in range(CENTRE):
        dx, dy, dz = OFFSETS[k].tolist()
        query = unique_keys + ((dx << (2 * _AXIS_BITS)) + (dy << _AXIS_BITS) + dz)
        pos = torch.searchsorted(unique_keys, query).clamp_max(m - 1)
        dst = torch.nonzero(unique_keys[pos] == query).flatten()
        src = pos[dst]
        pairs[k] = (k, dst, src)
        pairs[26 - k] = (26 - k, src, dst)  # OFFSETS[26 - k] == -OFFSETS[k]
    ordered = tuple(pairs[k] for k in sorted(pairs))
    return VoxelNeighbours(point_voxel=point_voxel, voxel_count=count[:, None], pairs=ordered)


class SubMConv3d(nn.Module):
    """Submanifold 3x3x3 sparse convolution; weight (27, C_in, C_out) in OFFSETS order."""

    def __init__(self, in_channels: int, out_channels: int, bias: bool = True) -> None:
        super().__init__()
        self.in_channels, self.out_channels = in_channels, out_channels
        self.weight = nn.Parameter(torch.empty(27, in_channels, out_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        # Same fan-in scaling as nn.Conv3d's default initialisation.
        bound = 1.0 / math.sqrt(27 * in_channels)
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, feat: torch.Tensor, nbr: VoxelNeighbours) -> torch.Tensor:
        """feat: (N, C_in) -> (N, C_out)."""
        n, c = feat.shape
        m = nbr.num_voxels
        if nbr.one_point_per_voxel:
            vox = feat.new_zeros(m, c).index_copy_(0, nbr.point_voxel, feat)
        else:
            vox = feat.new_zeros(m, c).index_add_(0, nbr.point_voxel, feat) / nbr.voxel_count.to(feat.dtype)
        out = feat.new_zeros(m, self.out_channels)
        for k, dst, src in nbr.pairs:
            # .to(): under autocast the product is bf16 while the accumulator keeps feat's dtype
            out.index_add_(0, dst, (vox.index_select(0, src) @ self.weight[k]).to(out.dtype))
        out = out.index_select(0, nbr.point_voxel) + feat @ self.weight[CENTRE]
        if self.bias is not None:
            out = out + self.bias
        return out
