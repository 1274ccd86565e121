"""Grid pooling / unpooling of the PTv3 backbone on hand-checkable clouds."""

from __future__ import annotations

import torch

from pointworld.config import ModelConfig
from pointworld.model.ptv3 import GridPooling, GridUnpooling, PointTransformerV3, full_resolution_level, pool_level
from pointworld.model.serialization import z_order_encode


def level_of(grid: torch.Tensor, batch: torch.Tensor, num_clips: int):
    return full_resolution_level(grid, batch, num_clips, ("z", "hilbert"), depth=8)


def test_pooling_merges_each_aligned_2x2x2_cell_per_clip():
    torch.manual_seed(0)
    grid = torch.randint(0, 8, (300, 3))
    batch = torch.randint(0, 2, (300,))
    fine = level_of(grid, batch, 2)
    coarse = pool_level(fine, 2)
    # one coarse point per distinct (clip, cell), and every fine point's parent is its own cell
    cells = {(int(b), *map(int, g)) for b, g in zip(batch, grid >> 1)}
    assert coarse.num_points == len(cells)
    assert torch.equal(coarse.grid[coarse.parent], grid >> 1)
    assert torch.equal(coarse.batch[coarse.parent], batch)
    # coarse codes are the fine codes shifted by one level: for z-order, the code of the coarse grid
    assert torch.equal(coarse.codes[0] & ((1 << 21) - 1), z_order_encode(coarse.grid, depth=7))
    assert coarse.depth == 7
    assert torch.equal(coarse.order[1][coarse.inverse[1]], torch.arange(coarse.num_points))


def test_grid_pooling_takes_the_max_and_unpooling_broadcasts_back():
    torch.manual_seed(1)
    grid = torch.tensor([[0, 0, 0], [1, 1, 1], [2, 0, 0], [3, 1, 0]])  # two cells: {0, 1} and {2, 3}
    batch = torch.zeros(4, dtype=torch.int64)
    fine = level_of(grid, batch, 1)
    pool = GridPooling(3, 4, stride=2, reduce="max")
    x = torch.randn(4, 3)
    out, coarse = pool(x, fine)
    proj = pool.proj(x)
    expected = torch.stack([torch.maximum(proj[0], proj[1]), torch.maximum(proj[2], proj[3])])
    order = coarse.parent[[0, 2]]  # coarse index of each cell
    torch.testing.assert_close(out[order], torch.nn.functional.gelu(pool.norm(expected)))
    unpool = GridUnpooling(4, 3, 5)
    up = unpool(out, x, coarse)
    assert up.shape == (4, 5)
    # points of one cell differ only through their own skip features
    skip = torch.nn.functional.gelu(unpool.norm_skip(unpool.proj_skip(x)))
    torch.testing.assert_close(up[0] - skip[0], up[1] - skip[1])


def test_backbone_keeps_points_and_width():
    cfg = ModelConfig(enc_depths=(1, 1, 1), enc_channels=(8, 16, 16), enc_heads=(2, 2, 2), enc_strides=(1, 2, 4),
                      enc_patch_size=(16, 16, 16), dec_depths=(1, 1), dec_channels=(8, 16), dec_heads=(2, 2),
                      dec_patch_size=(16, 16), drop_path=0.0)  # fmt: skip
    net = PointTransformerV3(cfg).eval()
    grid = torch.randint(0, 30, (200, 3))
    out = net(torch.randn(200, 8), level_of(grid, torch.zeros(200, dtype=torch.int64), 1))
    assert out.shape == (200, 8) and torch.isfinite(out).all()


def test_drop_path_is_identity_in_eval_and_drops_whole_points_in_training():
    from pointworld.model.ptv3 import DropPath

    x = torch.randn(2000, 4) + 3.0
    dp = DropPath(0.25).eval()
    assert torch.equal(dp(x), x)
    dp.train()
    torch.manual_seed(0)
    y = dp(x)
    dropped = (y == 0).all(dim=1)
    kept = ~dropped
    assert 0.2 < dropped.float().mean() < 0.3  # about the rate, whole rows at a time
    torch.testing.assert_close(y[kept], x[kept] / 0.75)  # survivors rescaled: the expectation is unchanged


def test_pooled_parents_are_the_ranks_of_the_distinct_cells():
    # pool_level reads the cell ranks off the level's first order; the definition is torch.unique's inverse
    gen = torch.Generator().manual_seed(4)
    grid = torch.randint(0, 20, (2000, 3), generator=gen)
    batch = torch.randint(0, 3, (2000,), generator=gen)
    fine = level_of(grid, batch, 3)
    for stride in (2, 4):
        coarse = pool_level(fine, stride)
        shift = stride.bit_length() - 1
        _, want = torch.unique(fine.codes[0] >> (3 * shift), sorted=True, return_inverse=True)
        assert torch.equal(coarse.parent, want)


def test_backbone_out_rows_gives_the_first_rows_and_runs_the_last_mlp_on_them_only():
    cfg = ModelConfig(enc_depths=(1, 1), enc_channels=(8, 16), enc_heads=(2, 2), enc_strides=(1, 2),
                      enc_patch_size=(16, 16), dec_depths=(2,), dec_channels=(8,), dec_heads=(2,),
                      dec_patch_size=(16,), drop_path=0.0)  # fmt: skip
    torch.manual_seed(3)
    net = PointTransformerV3(cfg).train()
    grid = torch.randint(0, 12, (150, 3))
    batch = (torch.arange(150) >= 90).long()  # two clips, 90 and 60 points
    level = level_of(grid, batch, 2)
    feat = torch.randn(150, 8, requires_grad=True)
    seen = []
    hook = net.dec_blocks[0][-1].fc1.register_forward_hook(lambda m, i, o: seen.append(i[0].shape[0]))
    torch.manual_seed(4)  # training mode shuffles the serialization orders: the same shuffle for both
    full = net(feat, level)
    torch.manual_seed(4)
    part = net(feat, level, out_rows=70)
    hook.remove()
    assert seen == [150, 70]  # the last block's MLP: every row, then the 70 wanted
    assert part.shape == (70, 8)
    torch.testing.assert_close(part, full[:70])
    # the other 80 rows still shape the first 70 (keys and values of the attention, the conv's neighbours)
    (g_full,) = torch.autograd.grad(full[:70].square().sum(), feat)
    (g_part,) = torch.autograd.grad(part.square().sum(), feat)
    torch.testing.assert_close(g_part, g_full)
    assert bool(g_part[70:].abs().sum() > 0)
