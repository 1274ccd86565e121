"""Serialized patch attention: patch layout and exactness against plain attention."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from pointworld.model.attention import SerializedAttention, build_patches


def reference(attn: SerializedAttention, x: torch.Tensor) -> torch.Tensor:
    """Plain multi-head attention over all rows of x (N, C)."""
    n, c = x.shape
    h = attn.num_heads
    q, k, v = attn.qkv(x).view(n, 3, h, c // h).permute(1, 2, 0, 3)  # (h, N, d) each
    out = F.scaled_dot_product_attention(q, k, v).transpose(0, 1).reshape(n, c)
    return attn.proj(out)


@pytest.mark.parametrize("n", [1, 7, 31])
def test_clip_smaller_than_a_patch_equals_full_attention(n):
    torch.manual_seed(n)
    attn = SerializedAttention(16, 4)
    x = torch.randn(n, 16)
    order = torch.randperm(n)
    patches = build_patches(order, torch.zeros(n, dtype=torch.int64), 1, patch_size=32)
    # the only clip is smaller than a patch: the patch shrinks to it, so there is no padding to mask
    assert patches.gather.shape == (1, n) and patches.key_mask is None
    torch.testing.assert_close(attn(x, patches), reference(attn, x), rtol=1e-5, atol=1e-6)


def test_patches_shrink_to_the_largest_clip_and_mask_the_smaller_ones():
    sizes = [5, 20, 3]
    batch = torch.cat([torch.full((s,), b) for b, s in enumerate(sizes)])
    p = build_patches(torch.arange(len(batch)), batch, 3, patch_size=32)
    assert p.gather.shape == (3, 20)  # not 32: no clip fills a patch
    assert p.key_mask is not None and p.key_mask.view(3, 20).sum(1).tolist() == sizes
    # a clip that fills a patch keeps the patch size
    p = build_patches(torch.arange(len(batch)), batch, 3, patch_size=8)
    assert p.gather.shape[1] == 8


def test_patch_layout_with_overlapping_last_patch():
    n, P = 23, 8
    order = torch.randperm(n)
    p = build_patches(order, torch.zeros(n, dtype=torch.int64), 1, P)
    sorted_pos = torch.arange(n)
    # patches [0,8), [8,16), and the last one is the last 8 points [15,23): no padding, no mask
    assert p.key_mask is None
    assert torch.equal(p.gather, order[torch.stack([sorted_pos[0:8], sorted_pos[8:16], sorted_pos[15:23]])])
    # each point takes its output from its owner patch: positions 0-15 from patches 0/1, 16-22 from the last
    owner = p.scatter[order] // P
    assert owner.tolist() == [0] * 8 + [1] * 8 + [2] * 7
    assert torch.equal(p.gather.view(-1)[p.scatter], torch.arange(n))


def test_packed_clips_attend_only_within_themselves():
    torch.manual_seed(0)
    attn = SerializedAttention(8, 2)
    sizes = [5, 20, 3]
    xs = [torch.randn(s, 8) for s in sizes]
    batch = torch.cat([torch.full((s,), b) for b, s in enumerate(sizes)])
    x = torch.cat(xs)
    # sorted order keeps clips contiguous, in clip order
    order = torch.arange(len(x))
    packed = attn(x, build_patches(order, batch, 3, patch_size=32))
    alone = torch.cat([reference(attn, xi) for xi in xs])
    torch.testing.assert_close(packed, alone, rtol=1e-5, atol=1e-6)


def test_full_patches_equal_attention_over_each_owner_patch():
    torch.manual_seed(3)
    attn = SerializedAttention(8, 2)
    n, P = 20, 8
    x = torch.randn(n, 8)
    order = torch.randperm(n)
    out = attn(x, build_patches(order, torch.zeros(n, dtype=torch.int64), 1, P))
    chunks = [order[0:8], order[8:16], order[12:20]]  # the last patch overlaps the middle one
    ref = torch.empty_like(out)
    ref[order[0:8]] = reference(attn, x[chunks[0]])
    ref[order[8:16]] = reference(attn, x[chunks[1]])
    ref[order[16:20]] = reference(attn, x[chunks[2]])[4:]
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-6)
