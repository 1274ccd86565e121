"""Serialized patch attention: attention inside fixed-size chunks of a space-filling-curve order.

Each clip's points, sorted by one serialization order, are cut into patches of P points. Padding
exists only here, inside the attention, and never changes a result:
- a clip with n >= P points gets ceil(n / P) patches; the last one is the clip's last P points, so it
  overlaps the previous patch instead of holding padding (every patch is full, no mask needed). Each
  point takes its output from the one patch that owns it (points of the overlap from the earlier patch,
  the rest from the last);
- a clip with 0 < n < P points gets one patch of n real points plus padding slots that are masked out of
  the keys, which equals attention over exactly those n points. Where every clip has fewer than P points
  (the coarse levels), the patch size is the largest clip's n, so that clip needs no padding at all.
Attention runs through `scaled_dot_product_attention`, so GPUs use their fused kernels.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn


@dataclass
class Patches:
    """Patch layout of one order of a packed cloud.

    gather: (Np, P) original point index of every patch slot; key_mask: (Np, 1, 1, P) bool, True =
    a real point (None when every patch is full); scatter: (N,) flat slot in [0, Np * P) whose output
    each original point takes.
    """

    gather: torch.Tensor
    key_mask: torch.Tensor | None
    scatter: torch.Tensor


def build_patches(order: torch.Tensor, batch_sorted: torch.Tensor, num_clips: int, patch_size: int) -> Patches:
    """Patch layout for one order.

    order: (N,) original indices in curve order (clips contiguous, increasing clip index);
    batch_sorted: (N,) clip index of each sorted position; patch_size: P.
    """
    device = order.device
    counts = torch.bincount(batch_sorted, minlength=num_clips)  # (B,)
    # Where no clip fills a patch (the coarse levels), patches shrink to the largest clip: attention over a
    # clip's n points is the same whatever the padding, and padding to P would cost (P / n)^2 more.
    P = max(1, min(patch_size, int(counts.max()) if counts.numel() else patch_size))
    starts = torch.cumsum(counts, 0) - counts  # (B,) first sorted position of each clip
    per_clip = (counts + P - 1) // P  # (B,) patches per clip (0 for empty clips)
    num_patches = int(per_clip.sum())
    patch_clip = torch.repeat_interleave(torch.arange(num_clips, device=device), per_clip)  # (Np,)
    first_patch = torch.cumsum(per_clip, 0) - per_clip  # (B,)
    j = torch.arange(num_patches, device=device) - first_patch[patch_clip]  # patch index within clip
    n = counts[patch_clip]  # (Np,)
    last = j == per_clip[patch_clip] - 1
    local_start = torch.where(last, (n - P).clamp_min(0), j * P)  # (Np,)
    slot = local_start[:, None] + torch.arange(P, device=device)  # (Np, P) local positions
    valid = slot < n[:, None]
    sorted_pos = starts[patch_clip][:, None] + torch.minimum(slot, n[:, None] - 1)
    gather = order[sorted_pos]  # (Np, P)
    key_mask = None if bool(valid.all()) else valid[:, None, None, :]

    # Owner patch of each sorted position, then the slot of that position inside it.
    pos = torch.arange(order.numel(), device=device)
    local = pos - starts[batch_sorted]
    own = torch.minimum(local // P, per_clip[batch_sorted] - 1)
    patch_id = first_patch[batch_sorted] + own
    flat = patch_id * P + (local - local_start[patch_id])
    scatter = torch.empty_like(flat)
    scatter[order] = flat
    return Patches(gather=gather, key_mask=key_mask, scatter=scatter)


class SerializedAttention(nn.Module):
    """Multi-head self-attention within serialized patches. (N, C) -> (N, C)."""

    def __init__(self, channels: int, num_heads: int, qkv_bias: bool = True) -> None:
        super().__init__()
        if channels % num_heads:
            raise ValueError(f"attention: channels {channels} not divisible by heads {num_heads}")
        self.channels, self.num_heads = channels, num_heads
        self.qkv = nn.Linear(channels, 3 * channels, bias=qkv_bias)
        self.proj = nn.Linear(channels, channels)

    def forward(self, feat: torch.Tensor, patches: Patches, out_rows: int | None = None) -> torch.Tensor:
        """(N, C) -> (N, C), or (out_rows, C): only the first out_rows points' outputs are projected."""
        h, c = self.num_heads, self.channels
        num_patches, P = patches.gather.shape
        qkv = self.qkv(feat).index_select(0, patches.gather.view(-1))  # (Np P, 3C)
        # CPU flash attention's bf16 backward runs 2.5-5x slower than its float32 one (its bf16 forward gains only
        # ~20 %): under CPU autocast with gradients, attend in float32 (measured with benchmarks/ptv3.py)
        fp32 = qkv.dtype == torch.bfloat16 and qkv.device.type == "cpu" and torch.is_grad_enabled()
        qkv = qkv.float() if fp32 else qkv
        qkv = qkv.view(num_patches, P, 3, h, c // h).permute(2, 0, 3, 1, 4)  # (3, Np, h, P, d)
        with torch.autocast("cpu", enabled=False) if fp32 else contextlib.nullcontext():
            out = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2], attn_mask=patches.key_mask)
        out = out.transpose(1, 2).reshape(num_patches * P, c)  # (Np P, C)
        scatter = patches.scatter if out_rows is None else patches.scatter[:out_rows]
        return self.proj(out.index_select(0, scatter))
