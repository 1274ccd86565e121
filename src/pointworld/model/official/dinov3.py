"""The DINOv3 vision transformer in inference form, with the parameter names of facebookresearch/dinov3.

What the released PointWorld uses of it (`dinov3_vitl16`, frozen): a 16-pixel patch embedding, a class
token and 4 storage tokens in front of the patch tokens, pre-norm blocks with LayerScale on both
residual branches, rotary position embedding (RoPE) on the patch tokens' queries and keys only, and a
qkv bias whose key third is zeroed by a stored mask (`bias_mask`). `intermediate_patch_tokens` returns the
final-LayerNorm'd patch tokens after chosen blocks (`get_intermediate_layers(n=..., norm=True)`).
RoPE in eval: patch-centre coordinates in [-1, 1] per axis separately ("separate"), no jitter/rescale.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


class RopeEmbedding(nn.Module):
    """sin/cos tables (H W, head_dim) of the patch grid; periods: (head_dim / 4,) buffer."""

    def __init__(self, head_dim: int, base: float) -> None:
        super().__init__()
        if head_dim % 4:
            raise ValueError(f"vit: head dim must be a multiple of 4 for 2D RoPE, got {head_dim}")
        q = head_dim // 4
        self.register_buffer("periods", base ** (2 * torch.arange(q, dtype=torch.float32) / (head_dim // 2)))

    def forward(self, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
        dd = dict(device=self.periods.device, dtype=torch.float32)
        ys = torch.arange(0.5, h, **dd) / h
        xs = torch.arange(0.5, w, **dd) / w
        coords = torch.stack(torch.meshgrid(ys, xs, indexing="ij"), dim=-1).flatten(0, 1) * 2.0 - 1.0  # (HW, 2)
        angles = 2 * math.pi * coords[:, :, None] / self.periods[None, None, :]  # (HW, 2, q)
        angles = angles.flatten(1, 2).tile(2)  # (HW, head_dim)
        return torch.sin(angles), torch.cos(angles)


def _rope_apply(x: torch.Tensor, sin: torch.Tensor, cos: torch.Tensor) -> torch.Tensor:
    x1, x2 = x.chunk(2, dim=-1)
    return x * cos + torch.cat([-x2, x1], dim=-1) * sin


class MaskedBiasLinear(nn.Linear):
    """nn.Linear whose bias is multiplied by the `bias_mask` buffer (zero on the key third)."""

    def __init__(self, in_features: int, out_features: int) -> None:
        super().__init__(in_features, out_features, bias=True)
        mask = torch.ones(out_features)
        mask[out_features // 3 : 2 * out_features // 3] = 0
        self.register_buffer("bias_mask", mask)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.linear(x, self.weight, self.bias * self.bias_mask.to(self.bias.dtype))


class Attention(nn.Module):
    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = MaskedBiasLinear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, rope: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        b, n, c = x.shape
        q, k, v = self.qkv(x).view(b, n, 3, self.heads, c // self.heads).unbind(2)
        q, k, v = (t.transpose(1, 2) for t in (q, k, v))  # (B, h, N, d)
        sin, cos = rope
        prefix = n - sin.shape[0]  # class + storage tokens carry no position
        q = torch.cat([q[:, :, :prefix], _rope_apply(q[:, :, prefix:], sin, cos)], dim=2)
        k = torch.cat([k[:, :, :prefix], _rope_apply(k[:, :, prefix:], sin, cos)], dim=2)
        out = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, n, c)
        return self.proj(out)


class LayerScale(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), 1e-5))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1, self.fc2 = nn.Linear(dim, hidden), nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class ViTBlock(nn.Module):
    def __init__(self, dim: int, heads: int, ffn_ratio: float, eps: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=eps)
        self.attn = Attention(dim, heads)
        self.ls1 = LayerScale(dim)
        self.norm2 = nn.LayerNorm(dim, eps=eps)
        self.mlp = Mlp(dim, int(dim * ffn_ratio))
        self.ls2 = LayerScale(dim)

    def forward(self, x: torch.Tensor, rope: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), rope))
        return x + self.ls2(self.mlp(self.norm2(x)))


class PatchEmbed(nn.Module):
    def __init__(self, patch: int, dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch, stride=patch)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, int, int]:
        x = self.proj(x)  # (B, D, h, w): a partial last row/column of pixels is dropped
        _, _, h, w = x.shape
        return x.flatten(2).transpose(1, 2), h, w


class DinoV3(nn.Module):
    """intermediate_patch_tokens(images (B, 3, H, W) normalised) -> [(B, h w, D)] per chosen layer."""

    def __init__(self, dim: int, depth: int, heads: int, patch: int, storage_tokens: int, rope_base: float,
                 ffn_ratio: float, eps: float) -> None:  # fmt: skip
        super().__init__()
        self.patch_size = patch
        self.patch_embed = PatchEmbed(patch, dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.storage_tokens = nn.Parameter(torch.zeros(1, storage_tokens, dim))
        self.mask_token = nn.Parameter(torch.zeros(1, dim))  # unused at inference; kept for the state dict
        self.rope_embed = RopeEmbedding(dim // heads, rope_base)
        self.blocks = nn.ModuleList(ViTBlock(dim, heads, ffn_ratio, eps) for _ in range(depth))
        self.norm = nn.LayerNorm(dim, eps=eps)

    def intermediate_patch_tokens(self, images: torch.Tensor, layers: tuple[int, ...]) -> list[torch.Tensor]:
        if max(layers) >= len(self.blocks):
            raise ValueError(f"vit_layers: {layers} but the ViT has {len(self.blocks)} blocks")
        x, h, w = self.patch_embed(images)
        b = x.shape[0]
        prefix = 1 + self.storage_tokens.shape[1]
        x = torch.cat([self.cls_token.expand(b, -1, -1), self.storage_tokens.expand(b, -1, -1), x], dim=1)
        rope = self.rope_embed(h, w)
        out = []
        for i, block in enumerate(self.blocks[: max(layers) + 1]):
            x = block(x, rope)
            if i in layers:
                out.append(self.norm(x)[:, prefix:])
        return out
