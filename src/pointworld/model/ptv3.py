"""Point Transformer V3 backbone (Wu et al., CVPR 2024) in pure PyTorch.

Architecture, as published:
- the cloud is serialized under several space-filling-curve orders (see serialization.py);
- each block: x += xCPE(x) (submanifold 3x3x3 conv -> Linear -> LayerNorm, a conditional positional
  encoding), x += DropPath(Attn(LN(x))) with attention in serialized patches, the block's order cycling
  through the order list, then x += DropPath(MLP(LN(x))) with MLP ratio 4 and GELU;
- encoder stages are separated by grid pooling (stride 2: Linear, then max/mean over each 2x2x2 cell,
  LayerNorm, GELU), the decoder mirrors them with unpooling (Linear + LN + GELU of the coarse features,
  broadcast to the fine points, plus Linear + LN + GELU of the encoder skip features).
Differences from the reference code: LayerNorm everywhere (no BatchNorm), and no 5x5x5 conv stem: the
PointWorld input embedding (model/pointworld.py) produces the first stage's width directly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from pointworld.config import ModelConfig
from pointworld.model.attention import Patches, SerializedAttention, build_patches
from pointworld.model.serialization import ORDERS, serialize
from pointworld.model.sparse_conv import SubMConv3d, VoxelNeighbours, build_neighbours


@dataclass
class PointLevel:
    """A packed cloud at one resolution.

    grid: (N, 3) int64 voxel coords; batch: (N,) int64 clip index; num_clips: B;
    codes / order / inverse: (O, N) serialization codes, sorted-to-original and original-to-sorted
    indices; depth: bits per axis of the codes at this level; parent: (N_fine,) index of each finer
    point's cluster at this level (None at full resolution).
    """

    grid: torch.Tensor
    batch: torch.Tensor
    num_clips: int
    codes: torch.Tensor
    order: torch.Tensor
    inverse: torch.Tensor
    depth: int
    parent: torch.Tensor | None = None
    _neighbours: VoxelNeighbours | None = None
    _patches: dict[tuple[int, int], Patches] = field(default_factory=dict)

    @property
    def num_points(self) -> int:
        return int(self.grid.shape[0])

    def neighbours(self) -> VoxelNeighbours:
        if self._neighbours is None:
            self._neighbours = build_neighbours(self.grid, self.batch)
        return self._neighbours

    def patches(self, order_index: int, patch_size: int) -> Patches:
        key = (order_index, patch_size)
        if key not in self._patches:
            order = self.order[order_index]
            self._patches[key] = build_patches(order, self.batch[order], self.num_clips, patch_size)
        return self._patches[key]

    def shuffled(self, perm: torch.Tensor) -> PointLevel:
        """The same level with its order rows permuted (for order shuffling)."""
        return PointLevel(
            self.grid, self.batch, self.num_clips, self.codes[perm], self.order[perm], self.inverse[perm],
            self.depth, self.parent, self._neighbours,
        )  # fmt: skip


def full_resolution_level(
    grid: torch.Tensor,
    batch: torch.Tensor,
    num_clips: int,
    orders: tuple[str, ...],
    depth: int,
    tie_keys: tuple[torch.Tensor, ...] = (),
) -> PointLevel:
    """Serialize the input cloud. grid: (N, 3) int64 >= 0; batch: (N,); tie_keys: see serialize()."""
    codes, order, inverse = serialize(grid, batch, orders, depth, tie_keys)
    return PointLevel(grid.long(), batch.long(), num_clips, codes, order, inverse, depth)


def pool_level(level: PointLevel, stride: int) -> PointLevel:
    """Grid pooling: merge the points of each aligned stride^3 cell (per clip) into one."""
    shift = int(math.log2(stride))
    if 1 << shift != stride:
        raise ValueError(f"stride: expected a power of 2, got {stride}")
    cell = level.codes[0] >> (3 * shift)  # clip bits move down with the code bits, staying on top
    # parent = rank of each point's cell among the distinct cells (torch.unique's inverse), read off the order
    # that already sorts codes[0] (cells are monotone in the codes): no sort of the points
    sorted_cell = cell[level.order[0]]
    new_cell = torch.ones_like(sorted_cell, dtype=torch.bool)
    new_cell[1:] = sorted_cell[1:] != sorted_cell[:-1]
    parent = torch.empty_like(cell)
    parent[level.order[0]] = torch.cumsum(new_cell, 0) - 1
    m = int(parent.max()) + 1 if parent.numel() else 0
    rep = torch.full((m,), level.num_points, dtype=torch.int64, device=cell.device)
    rep.scatter_reduce_(0, parent, torch.arange(level.num_points, device=cell.device), "amin")
    codes = level.codes[:, rep] >> (3 * shift)  # (O, M): codes are unique per cell, so no ties
    order = torch.sort(codes, dim=1).indices
    inverse = torch.empty_like(order)
    inverse.scatter_(1, order, torch.arange(m, device=cell.device).expand_as(order))
    return PointLevel(
        grid=level.grid[rep] >> shift, batch=level.batch[rep], num_clips=level.num_clips, codes=codes,
        order=order, inverse=inverse, depth=level.depth - shift, parent=parent,
    )  # fmt: skip


class DropPath(nn.Module):
    """Stochastic depth: zero a residual branch for random points during training (rescaled)."""

    def __init__(self, rate: float) -> None:
        super().__init__()
        self.rate = float(rate)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.rate == 0.0:
            return x
        keep = 1.0 - self.rate
        mask = torch.rand(x.shape[0], 1, dtype=x.dtype, device=x.device) < keep
        return x * mask / keep


class Block(nn.Module):
    """One PTv3 block at width C: xCPE, serialized attention, MLP (pre-norm residuals)."""

    def __init__(self, channels: int, heads: int, patch_size: int, order_index: int, cfg: ModelConfig,
                 drop_path: float) -> None:  # fmt: skip
        super().__init__()
        self.patch_size, self.order_index = patch_size, order_index
        self.cpe_conv = SubMConv3d(channels, channels, bias=True)
        self.cpe_linear = nn.Linear(channels, channels)
        self.cpe_norm = nn.LayerNorm(channels)
        self.norm1 = nn.LayerNorm(channels)
        self.attn = SerializedAttention(channels, heads, qkv_bias=cfg.qkv_bias)
        self.norm2 = nn.LayerNorm(channels)
        hidden = int(channels * cfg.mlp_ratio)
        self.fc1, self.fc2 = nn.Linear(channels, hidden), nn.Linear(hidden, channels)
        self.drop_path = DropPath(drop_path)

    def forward(self, feat: torch.Tensor, level: PointLevel, out_rows: int | None = None) -> torch.Tensor:
        """(N, C) -> (N, C), or (out_rows, C): the first out_rows points' outputs only (all N still attend)."""
        feat = feat + self.cpe_norm(self.cpe_linear(self.cpe_conv(feat, level.neighbours())))
        order_index = self.order_index % level.order.shape[0]
        patches = level.patches(order_index, self.patch_size)
        kept = feat if out_rows is None else feat[:out_rows]
        feat = kept + self.drop_path(self.attn(self.norm1(feat), patches, out_rows))
        feat = feat + self.drop_path(self.fc2(F.gelu(self.fc1(self.norm2(feat)))))
        return feat


class GridPooling(nn.Module):
    """Linear C_in -> C_out, reduce over each stride^3 cell, LayerNorm, GELU."""

    def __init__(self, in_channels: int, out_channels: int, stride: int, reduce: str) -> None:
        super().__init__()
        if reduce not in ("max", "mean"):
            raise ValueError(f"pool_reduce: expected 'max' or 'mean', got {reduce!r}")
        self.stride, self.reduce = stride, {"max": "amax", "mean": "mean"}[reduce]
        self.proj = nn.Linear(in_channels, out_channels)
        self.norm = nn.LayerNorm(out_channels)

    def forward(self, feat: torch.Tensor, level: PointLevel) -> tuple[torch.Tensor, PointLevel]:
        coarse = pool_level(level, self.stride)
        x = self.proj(feat)
        out = x.new_zeros(coarse.num_points, x.shape[1])
        index = coarse.parent[:, None].expand_as(x)
        out = out.scatter_reduce(0, index, x, self.reduce, include_self=False)
        # back to the residual stream's dtype: under bf16 autocast the stream stays float32
        return F.gelu(self.norm(out)).to(feat.dtype), coarse


class GridUnpooling(nn.Module):
    """Coarse features broadcast back to the fine points, plus the projected encoder skip."""

    def __init__(self, in_channels: int, skip_channels: int, out_channels: int) -> None:
        super().__init__()
        self.proj = nn.Linear(in_channels, out_channels)
        self.norm = nn.LayerNorm(out_channels)
        self.proj_skip = nn.Linear(skip_channels, out_channels)
        self.norm_skip = nn.LayerNorm(out_channels)

    def forward(self, coarse_feat: torch.Tensor, skip_feat: torch.Tensor, coarse: PointLevel) -> torch.Tensor:
        up = F.gelu(self.norm(self.proj(coarse_feat))).index_select(0, coarse.parent)
        return (F.gelu(self.norm_skip(self.proj_skip(skip_feat))) + up).to(skip_feat.dtype)


def _check_stages(cfg: ModelConfig) -> None:
    s = len(cfg.enc_depths)
    enc = {"enc_channels": cfg.enc_channels, "enc_heads": cfg.enc_heads, "enc_strides": cfg.enc_strides,
           "enc_patch_size": cfg.enc_patch_size}  # fmt: skip
    dec = {"dec_depths": cfg.dec_depths, "dec_channels": cfg.dec_channels, "dec_heads": cfg.dec_heads,
           "dec_patch_size": cfg.dec_patch_size}  # fmt: skip
    for name, value in enc.items():
        if len(value) != s:
            raise ValueError(f"{name}: expected {s} entries (one per encoder stage), got {len(value)}")
    for name, value in dec.items():
        if len(value) != s - 1:
            raise ValueError(f"{name}: expected {s - 1} entries (encoder stages - 1), got {len(value)}")
    if cfg.enc_strides[0] != 1:
        raise ValueError("enc_strides: the first stage runs at full resolution (stride 1)")
    for order in cfg.orders:
        if order not in ORDERS:
            raise ValueError(f"orders: expected names from {ORDERS}, got {order!r}")


def _linspace(end: float, n: int) -> list[float]:
    """n rates from 0 to end (plain floats, so models can be built on the meta device)."""
    return [end * i / (n - 1) if n > 1 else 0.0 for i in range(n)]


class PointTransformerV3(nn.Module):
    """U-Net of PTv3 stages. forward(feat (N, enc_channels[0]), level) -> (N, dec_channels[0])."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        _check_stages(cfg)
        self.cfg = cfg
        enc_rates = _linspace(cfg.drop_path, sum(cfg.enc_depths))
        dec_rates = _linspace(cfg.drop_path, sum(cfg.dec_depths))[::-1]
        self.enc_pool = nn.ModuleList()
        self.enc_blocks = nn.ModuleList()
        for s, depth in enumerate(cfg.enc_depths):
            c = cfg.enc_channels[s]
            if s > 0:
                self.enc_pool.append(GridPooling(cfg.enc_channels[s - 1], c, cfg.enc_strides[s], cfg.pool_reduce))
            first = sum(cfg.enc_depths[:s])
            self.enc_blocks.append(nn.ModuleList(
                Block(c, cfg.enc_heads[s], cfg.enc_patch_size[s], i, cfg, enc_rates[first + i]) for i in range(depth)
            ))  # fmt: skip
        self.dec_unpool = nn.ModuleList()
        self.dec_blocks = nn.ModuleList()
        n_dec = len(cfg.dec_depths)
        for s in range(n_dec):  # decoder stage s works at encoder level s
            c = cfg.dec_channels[s]
            c_in = cfg.dec_channels[s + 1] if s + 1 < n_dec else cfg.enc_channels[-1]
            self.dec_unpool.append(GridUnpooling(c_in, cfg.enc_channels[s], c))
            first = sum(cfg.dec_depths[:s])
            self.dec_blocks.append(nn.ModuleList(
                Block(c, cfg.dec_heads[s], cfg.dec_patch_size[s], i, cfg, dec_rates[first + i])
                for i in range(cfg.dec_depths[s])
            ))  # fmt: skip

    @property
    def out_channels(self) -> int:
        return self.cfg.dec_channels[0] if self.cfg.dec_channels else self.cfg.enc_channels[-1]

    def _maybe_shuffle(self, level: PointLevel) -> PointLevel:
        if self.training and self.cfg.shuffle_orders and level.order.shape[0] > 1:
            return level.shuffled(torch.randperm(level.order.shape[0], device=level.order.device))
        return level

    def forward(self, feat: torch.Tensor, level: PointLevel, out_rows: int | None = None) -> torch.Tensor:
        """(N, C_0) -> (N, C), or (out_rows, C) for the first out_rows points only (pointworld's scene points, ahead
        of its robot tokens): the last block then projects and runs its MLP on those rows alone, the others still
        its keys and values (a planning forward of the shipped model does 3.5 % fewer GEMM flops)."""
        levels, skips = [], []
        for s, blocks in enumerate(self.enc_blocks):
            if s > 0:
                skips.append(feat)
                feat, level = self.enc_pool[s - 1](feat, level)
            level = self._maybe_shuffle(level)
            levels.append(level)
            for block in blocks:
                feat = block(feat, level)
        for s in reversed(range(len(self.dec_blocks))):
            feat = self.dec_unpool[s](feat, skips[s], levels[s + 1])
            blocks = self.dec_blocks[s]
            for i, block in enumerate(blocks):
                feat = block(feat, levels[s], out_rows if s == 0 and i == len(blocks) - 1 else None)
        return feat if out_rows is None else feat[:out_rows]
