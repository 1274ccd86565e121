"""Pure-PyTorch submanifold conv against a dense conv3d, and its shared-voxel rule."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from pointworld.model.sparse_conv import SubMConv3d, _SubMConvFunction, _SubMConvTableFunction, build_neighbours


def dense_weight(conv: SubMConv3d) -> torch.Tensor:
    # (27, C_in, C_out) in (dx, dy, dz) order -> conv3d's (C_out, C_in, 3, 3, 3)
    return conv.weight.detach().permute(2, 1, 0).reshape(conv.out_channels, conv.in_channels, 3, 3, 3)


def test_sparse_conv_equals_dense_conv3d_at_occupied_voxels():
    torch.manual_seed(0)
    side, c_in, c_out = 6, 4, 5
    conv = SubMConv3d(c_in, c_out)
    grids, batches, feats, expected = [], [], [], []
    for b in range(2):  # two clips in one packed cloud: they must not see each other
        occupied = torch.rand(side, side, side) < 0.4
        grid = torch.nonzero(occupied)  # (M, 3)
        x = torch.randn(grid.shape[0], c_in)
        dense = torch.zeros(1, c_in, side, side, side)
        dense[0, :, grid[:, 0], grid[:, 1], grid[:, 2]] = x.T
        y = F.conv3d(dense, dense_weight(conv), conv.bias.detach(), padding=1)[0]  # (C_out, s, s, s)
        grids.append(grid)
        batches.append(torch.full((grid.shape[0],), b))
        feats.append(x)
        expected.append(y[:, grid[:, 0], grid[:, 1], grid[:, 2]].T)
    grid, batch, x = torch.cat(grids), torch.cat(batches), torch.cat(feats)
    perm = torch.randperm(grid.shape[0])  # input order must not matter
    out = conv(x[perm], build_neighbours(grid[perm], batch[perm]))
    torch.testing.assert_close(out, torch.cat(expected)[perm], rtol=1e-5, atol=1e-5)


def test_shared_voxel_points_keep_their_own_centre_term():
    torch.manual_seed(1)
    conv = SubMConv3d(3, 2)
    grid = torch.tensor([[1, 1, 1], [1, 1, 1], [2, 1, 1]])  # two points share voxel A, B is its +x neighbour
    batch = torch.zeros(3, dtype=torch.int64)
    x = torch.randn(3, 3)
    out = conv(x, build_neighbours(grid, batch))
    W, b = conv.weight.detach(), conv.bias.detach()
    plus_x, minus_x, centre = 22, 4, 13  # offsets (1,0,0), (-1,0,0), (0,0,0) in itertools.product order
    mean_a = (x[0] + x[1]) / 2
    torch.testing.assert_close(out[0], x[0] @ W[centre] + x[2] @ W[plus_x] + b)
    torch.testing.assert_close(out[1], x[1] @ W[centre] + x[2] @ W[plus_x] + b)
    torch.testing.assert_close(out[2], x[2] @ W[centre] + mean_a @ W[minus_x] + b)


def test_sparse_conv_gradients_match_dense():
    torch.manual_seed(2)
    side = 4
    grid = torch.nonzero(torch.rand(side, side, side) < 0.5)
    x = torch.randn(grid.shape[0], 3, requires_grad=True)
    conv = SubMConv3d(3, 3)
    conv(x, build_neighbours(grid, torch.zeros(len(grid), dtype=torch.int64))).square().sum().backward()
    xd = x.detach().clone().requires_grad_(True)
    # scatter the points into a dense volume differentiably: flat voxel index x * 16 + y * 4 + z
    vol = torch.zeros(side * side * side, 3).index_add(0, grid[:, 0] * 16 + grid[:, 1] * 4 + grid[:, 2], xd)
    vol = vol.T.reshape(1, 3, side, side, side)
    y = F.conv3d(vol, dense_weight(conv), conv.bias.detach(), padding=1)[0][:, grid[:, 0], grid[:, 1], grid[:, 2]]
    y.square().sum().backward()
    torch.testing.assert_close(x.grad, xd.grad, rtol=1e-4, atol=1e-5)


def test_clip_indices_beyond_the_hash_range_are_refused_not_merged():
    grid = torch.tensor([[1, 1, 1], [1, 1, 1]])
    # clips 0 and 1023 at the same voxel stay apart (the highest clip index the hash holds) ...
    nbr = build_neighbours(grid, torch.tensor([0, 1023]))
    assert nbr.num_voxels == 2
    # ... clip 1024 would wrap onto clip 0's keys: a clear error instead of a silent cross-clip conv
    with pytest.raises(ValueError, match="batch: clip indices"):
        build_neighbours(grid, torch.tensor([0, 1024]))


def _conv_inputs(shared: bool, dtype=torch.float64):
    torch.manual_seed(3)
    grid = torch.nonzero(torch.rand(4, 4, 4) < 0.5)
    if shared:  # a second point in the first few voxels: the voxel-mean path
        grid = torch.cat([grid, grid[:5]])
    batch = torch.zeros(len(grid), dtype=torch.int64)
    x = torch.randn(grid.shape[0], 3, dtype=dtype, requires_grad=True)
    return x, build_neighbours(grid, batch)


@pytest.mark.parametrize("fn", [_SubMConvFunction, _SubMConvTableFunction], ids=["pairs", "table"])
@pytest.mark.parametrize("shared", [False, True])
def test_hand_written_backward_passes_gradcheck_in_float64(shared, fn):
    x, nbr = _conv_inputs(shared)
    assert nbr.one_point_per_voxel != shared
    conv = SubMConv3d(3, 2).double()
    torch.autograd.gradcheck(lambda x, w, b: fn.apply(x, w, b, nbr, torch.float64),
                             (x, conv.weight, conv.bias), eps=1e-6, atol=1e-7)  # fmt: skip


@pytest.mark.parametrize("fn", [_SubMConvFunction, _SubMConvTableFunction], ids=["pairs", "table"])
@pytest.mark.parametrize("shared", [False, True])
def test_fused_conv_equals_the_per_offset_reference(shared, fn):
    # The reference: voxel means, one gather/GEMM/index_add per offset (the pairs property), plain autograd.
    x, nbr = _conv_inputs(shared, torch.float32)
    conv = SubMConv3d(3, 4)
    vox = torch.zeros(nbr.num_voxels, 3).index_add(0, nbr.point_voxel, x) / nbr.voxel_count
    ref = torch.zeros(nbr.num_voxels, 4)
    for k, dst, src in nbr.pairs:
        ref = ref.index_add(0, dst, vox[src] @ conv.weight[k])
    ref = ref[nbr.point_voxel] + x @ conv.weight[13] + conv.bias
    gy = torch.randn_like(ref)
    g_ref = torch.autograd.grad(ref, (x, conv.weight, conv.bias), gy)
    out = fn.apply(x, conv.weight, conv.bias, nbr, torch.float32)
    g_out = torch.autograd.grad(out, (x, conv.weight, conv.bias), gy)
    torch.testing.assert_close(out, ref)
    for a, b in zip(g_out, g_ref):
        torch.testing.assert_close(a, b)


def test_bf16_autocast_conv_is_close_to_float32_and_keeps_float32_output():
    torch.manual_seed(4)
    grid = torch.nonzero(torch.rand(8, 8, 8) < 0.4)
    x = torch.randn(grid.shape[0], 16)
    nbr = build_neighbours(grid, torch.zeros(len(grid), dtype=torch.int64))
    conv = SubMConv3d(16, 16)
    ref = conv(x, nbr)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = conv(x, nbr)
    assert out.dtype == torch.float32
    rel = (out - ref).norm() / ref.norm()
    assert 1e-5 < rel < 2e-2  # bf16 GEMMs really ran (not bit-equal), and stay close
    # the backward under autocast: bf16 GEMMs, float32 gradients (each weight slice copied in, not written by mm)
    gy = torch.randn_like(ref)
    g_ref = torch.autograd.grad(conv(x, nbr), conv.weight, gy)[0]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        g_bf16 = torch.autograd.grad(conv(x, nbr), conv.weight, gy)[0]
    assert g_bf16.dtype == torch.float32
    rel = (g_bf16 - g_ref).norm() / g_ref.norm()
    assert 1e-5 < rel < 2e-2


def test_dense_table_and_binary_search_kernel_maps_are_identical(monkeypatch):
    import pointworld.model.sparse_conv as sc

    gen = torch.Generator().manual_seed(5)
    grid = torch.cat([torch.randint(0, 12, (900, 3), generator=gen), torch.randint(0, 30, (300, 3), generator=gen)])
    batch = torch.randint(0, 4, (1200,), generator=gen)  # shared voxels, clips of different extents
    for g, b in (
        (grid, batch),
        (torch.unique(grid, dim=0), torch.zeros(len(torch.unique(grid, dim=0)), dtype=torch.long)),
    ):
        dense = sc.build_neighbours(g, b)
        monkeypatch.setattr(sc, "DENSE_CELLS_PER_POINT", 0)
        search = sc.build_neighbours(g, b)
        monkeypatch.undo()
        assert dense.bounds == search.bounds and dense.src.numel() > 0
        for name in ("point_voxel", "voxel_count", "src", "dst"):
            assert torch.equal(getattr(dense, name), getattr(search, name)), name


def test_float32_cpu_inference_takes_the_table_path_only_on_avx512(monkeypatch):
    import pointworld.model.sparse_conv as sc

    # a large narrow level where two points share each voxel: the table path's case on an AVX-512 CPU
    side = 28
    grid = torch.nonzero(torch.ones(side, side, side, dtype=torch.bool)).repeat(2, 1)  # (2 side^3, 3)
    nbr = build_neighbours(grid, torch.zeros(grid.shape[0], dtype=torch.int64))
    assert nbr.num_rows >= sc.TABLE_MIN_ROWS
    with torch.no_grad():
        monkeypatch.setattr(sc, "cpu_flags", lambda: frozenset({"avx2", "avx512f"}))
        assert sc._use_table(32, 32, nbr, torch.float32)
        assert not sc._use_table(256, 256, nbr, torch.float32)  # too wide
        monkeypatch.setattr(sc, "cpu_flags", lambda: frozenset({"avx2"}))
        assert not sc._use_table(32, 32, nbr, torch.float32)
        assert sc._use_table(32, 32, nbr, torch.bfloat16)  # bf16 inference: the table everywhere
    assert not sc._use_table(32, 32, nbr, torch.bfloat16)  # gradients: the pair path
