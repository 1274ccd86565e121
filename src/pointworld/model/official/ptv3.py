"""The released PTv3's serialization and pooling, on top of our PTv3 blocks (model/ptv3.py).

The blocks (xCPE, serialized patch attention, MLP), the pooling/unpooling layers and the U-Net wiring
are the same in both; what the release does differently, and this module does its way:
- grid origin: voxel coordinates are trunc((p - min over the WHOLE batch) / grid_size), not per clip
  (so batching clips changes results; run one clip per forward to reproduce a B=1 evaluation);
- serialization depth: recomputed at every level as bit_length(max grid coordinate + 1), not fixed;
  Hilbert codes depend on it;
- ties: points sharing a voxel keep their input order (a stable sort of the codes), so the input order
  (scene points, then robot points of frames 0..T-1) is part of the result;
- pooling: cells are grid // stride, numbered in lexicographic (clip, x, y, z) order, then serialized
  afresh with the coarse level's own depth.
Attention patches agree already: the last patch of a clip is its last P points (the release pads it
with the previous patch's tail), and a clip of at most P points is one patch.
- submanifold convolution where points share a voxel: spconv (CPU, one thread) hashes each voxel to its
  FIRST point in input order and builds neighbour pairs for half the kernel offsets, mirroring them for
  the other half. So for an offset in the second half every point gathers the first point of the
  neighbour voxel, while for an offset in the first half the first point of a voxel receives the SUM of
  all points of the neighbour voxel and the other points receive nothing; the centre is each point's
  own feature. SpconvSubMConv3d computes exactly that (our SubMConv3d reads the neighbours' mean); with
  one point per voxel both are the same convolution.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from pointworld.model.ptv3 import GridPooling, PointLevel
from pointworld.model.serialization import serialize
from pointworld.model.sparse_conv import CENTRE, SubMConv3d, VoxelNeighbours

ORDERS = ("z", "z-trans", "hilbert", "hilbert-trans")


def adaptive_depth(grid: torch.Tensor) -> int:
    """Bits per axis the release serializes a level with: bit_length(max coordinate + 1)."""
    return int(int(grid.max()) + 1).bit_length() if grid.numel() else 1


def grid_coordinates(coord: torch.Tensor, grid_size: float) -> torch.Tensor:
    """(N, 3) metres -> (N, 3) int64 voxel coords from the batch-wide minimum corner (truncation)."""
    return torch.div(coord - coord.min(0).values, grid_size, rounding_mode="trunc").int().long()


def official_level(grid: torch.Tensor, batch: torch.Tensor, num_clips: int,
                   parent: torch.Tensor | None = None) -> PointLevel:  # fmt: skip
    """A PointLevel serialized as the release does (adaptive depth, ties in input order)."""
    depth = adaptive_depth(grid)
    codes, order, inverse = serialize(grid, batch, ORDERS, depth)
    return PointLevel(grid.long(), batch.long(), num_clips, codes, order, inverse, depth, parent)


def official_pool_level(level: PointLevel, stride: int) -> PointLevel:
    """Merge each stride^3 cell per clip; cells in lexicographic (clip, x, y, z) order."""
    cell = torch.div(level.grid, stride, rounding_mode="trunc")
    key = torch.cat([level.batch[:, None], cell], dim=1)
    unique, parent = torch.unique(key, sorted=True, return_inverse=True, dim=0)
    return official_level(unique[:, 1:].contiguous(), unique[:, 0].contiguous(), level.num_clips, parent)


class OfficialGridPooling(GridPooling):
    """GridPooling (same parameters: proj, norm) with the release's cell numbering and re-serialization."""

    def forward(self, feat: torch.Tensor, level: PointLevel) -> tuple[torch.Tensor, PointLevel]:
        coarse = official_pool_level(level, self.stride)
        x = self.proj(feat)
        out = x.new_zeros(coarse.num_points, x.shape[1])
        out = out.scatter_reduce(0, coarse.parent[:, None].expand_as(x), x, self.reduce, include_self=False)
        return F.gelu(self.norm(out)), coarse


def use_official_pooling(backbone: torch.nn.Module) -> None:
    """Swap a PointTransformerV3's pooling layers for OfficialGridPooling, keeping their weights."""
    for i, pool in enumerate(backbone.enc_pool):
        new = OfficialGridPooling(pool.proj.in_features, pool.proj.out_features, pool.stride, "max")
        new.load_state_dict(pool.state_dict())
        backbone.enc_pool[i] = new


class SpconvSubMConv3d(SubMConv3d):
    """SubMConv3d (same weight layout) with spconv's duplicate-voxel semantics (module docstring)."""

    def forward(self, feat: torch.Tensor, nbr: VoxelNeighbours) -> torch.Tensor:
        if nbr.one_point_per_voxel:
            return super().forward(feat, nbr)
        n, m = feat.shape[0], nbr.num_voxels
        pv = nbr.point_voxel
        first = torch.full((m,), n, dtype=torch.long, device=feat.device)
        first = first.scatter_reduce(0, pv, torch.arange(n, device=feat.device), "amin")  # (M,)
        vox_first = feat.index_select(0, first)  # (M, C_in)
        vox_sum = feat.new_zeros(m, feat.shape[1]).index_add_(0, pv, feat)  # (M, C_in)
        to_all = feat.new_zeros(m, self.out_channels)  # second-half offsets: every point of the voxel
        to_first = feat.new_zeros(m, self.out_channels)  # first-half offsets: the voxel's first point only
        for k, dst, src in nbr.pairs:
            if k > CENTRE:
                to_all.index_add_(0, dst, vox_first.index_select(0, src) @ self.weight[k])
            else:
                to_first.index_add_(0, dst, vox_sum.index_select(0, src) @ self.weight[k])
        is_first = torch.zeros(n, 1, dtype=feat.dtype, device=feat.device)
        is_first[first] = 1.0
        out = feat @ self.weight[CENTRE] + to_all.index_select(0, pv) + to_first.index_select(0, pv) * is_first
        return out + self.bias if self.bias is not None else out


def use_spconv_convolution(backbone: torch.nn.Module) -> None:
    """Swap every block's xCPE convolution for SpconvSubMConv3d, keeping its weights."""
    for stage in list(backbone.enc_blocks) + list(backbone.dec_blocks):
        for block in stage:
            old = block.cpe_conv
            new = SpconvSubMConv3d(old.in_channels, old.out_channels, bias=old.bias is not None)
            new.load_state_dict(old.state_dict())
            block.cpe_conv = new
