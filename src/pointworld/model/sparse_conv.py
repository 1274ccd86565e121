"""Submanifold sparse 3x3x3 convolution in pure PyTorch (no spconv, no custom kernels).

Points live in voxels of an integer grid; several points may share a voxel (e.g. a robot point and a
scene point, or one robot point at several time steps). Output exists only at occupied sites
(submanifold). For point i in voxel v:

    out_i = W_centre x_i + sum_{k != centre} W_k mean{x_j : j in voxel v + k} + b

so with one point per voxel this is exactly a dense `conv3d` (cross-correlation, padding 1) read at the
occupied voxels, and with shared voxels each point keeps its own centre term. The result depends on the
set of points, not on their order, and clips never see each other (the clip index is part of the key).

How it runs (a gather-GEMM-scatter, as spconv does, with a hand-written backward):
- the kernel map (`build_neighbours`) is computed once per level and shared by every conv of that level
  and by their backward passes: a dense table of each clip's padded voxel bounding box (one gather per
  offset) or, where those boxes are large, the sorted voxel keys (`searchsorted` per offset) give each
  non-centre offset's occupied (dst, src) pairs, stored as ONE concatenated pair list grouped by offset;
- forward: one gather of the source rows of all pairs, one GEMM per offset on its contiguous slice, one
  `index_add_` into the outputs; the centre term is a plain GEMM over the points;
- backward (`_SubMConvFunction`): grad_weight[k] = gathered_k^T @ grad_out[dst_k] (per-offset GEMMs over
  the same slices), grad_input by the transposed pairs (grad_out[dst] @ W_k^T added at src). Autograd
  would instead record 26 index_add/index_select/weight-select nodes per conv and, for each weight
  slice, fill a zero tensor of the whole (27, C_in, C_out) weight: most of a backward's time.
- with one point per voxel (the common case) the pairs are stored as point indices, so no voxel
  gather/scatter copies are made at all;
- under CPU/CUDA bf16 autocast the GEMMs run in bf16 (AMX on CPUs that have it) and the sums over
  offsets accumulate in float32.

The optional spconv backend is not provided: spconv's CPU backward fails with this torch (DESIGN.md),
and it is not installed; the pure-PyTorch path is the only one.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import torch
from torch import nn
from torch.autograd.function import once_differentiable

from pointworld.model.precision import cpu_flags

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
    """Kernel map of one level of a packed cloud (built once, used by every conv of the level).

    point_voxel: (N,) index of each point's voxel in [0, M); voxel_count: (M, 1) points per voxel;
    src / dst: (P,) the pairs of all 26 non-centre offsets, grouped by offset: row src[p] feeds row dst[p]
    through weight bounds-offset k. Rows are points when every voxel holds one point, else voxels.
    bounds: 28 ints, offset k's pairs are [bounds[k], bounds[k + 1]) (the centre's range is empty).
    Only occupied neighbours are listed: surfaces fill about a third of the 26 slots.
    """

    point_voxel: torch.Tensor
    voxel_count: torch.Tensor
    src: torch.Tensor
    dst: torch.Tensor
    bounds: tuple[int, ...]

    @property
    def num_voxels(self) -> int:
        return int(self.voxel_count.shape[0])

    @property
    def one_point_per_voxel(self) -> bool:
        return self.num_voxels == int(self.point_voxel.shape[0])

    _table: torch.Tensor | None = None

    @property
    def num_rows(self) -> int:
        return int(self.point_voxel.shape[0]) if self.one_point_per_voxel else self.num_voxels

    def table(self) -> torch.Tensor:
        """(R, 27) int64 neighbour table: [r, k] is the row at offset k from row r, or R (a zero row) where
        that neighbour is empty. The centre column is the row itself when rows are points (the centre
        term then rides in the same GEMM), else R (the centre term is taken per point). Built once."""
        if self._table is None:
            r = self.num_rows
            table = torch.full((r, 27), r, dtype=torch.int64, device=self.src.device)
            sizes = torch.tensor([self.bounds[k + 1] - self.bounds[k] for k in range(27)], device=self.src.device)
            column = torch.repeat_interleave(torch.arange(27, device=self.src.device), sizes)
            table.view(-1).index_copy_(0, self.dst * 27 + column, self.src)  # 1D: ~2x a 2D index_put on CPU
            if self.one_point_per_voxel:
                table[:, CENTRE] = torch.arange(r, device=self.src.device)
            self._table = table
        return self._table

    @property
    def pairs(self) -> tuple[tuple[int, torch.Tensor, torch.Tensor], ...]:
        """(k, dst, src) VOXEL indices per non-centre offset with pairs: voxel src = voxel dst + OFFSETS[k]."""
        if self.one_point_per_voxel:
            dst, src = self.point_voxel[self.dst], self.point_voxel[self.src]
        else:
            dst, src = self.dst, self.src
        b = self.bounds
        return tuple((k, dst[b[k] : b[k + 1]], src[b[k] : b[k + 1]]) for k in range(27) if b[k + 1] > b[k])


def build_neighbours(grid: torch.Tensor, batch: torch.Tensor) -> VoxelNeighbours:
    """Kernel map of a packed cloud. grid: (N, 3) int64 coords in [0, 2^18 - 2); batch: (N,) clip index."""
    if grid.numel() and (int(grid.min()) < 0 or int(grid.max()) >= (1 << _AXIS_BITS) - 2):
        raise ValueError(f"grid: voxel coordinates must lie in [0, {(1 << _AXIS_BITS) - 2})")
    if batch.numel() and (int(batch.min()) < 0 or int(batch.max()) >= MAX_CLIPS):
        raise ValueError(f"batch: clip indices must lie in [0, {MAX_CLIPS}) (split larger batches)")
    keys = voxel_keys(grid.long(), batch)
    unique_keys, point_voxel = torch.unique(keys, sorted=True, return_inverse=True)
    m = unique_keys.numel()
    count = torch.bincount(point_voxel, minlength=m).to(torch.float32)
    # offset -k's pairs are offset k's pairs swapped, so only the 13 offsets before the centre are looked up
    found: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
    for k, (dst, src) in enumerate(_half_neighbours(grid.long(), batch.long(), point_voxel, unique_keys)):
        found[k] = (dst, src)
        found[26 - k] = (src, dst)  # OFFSETS[26 - k] == -OFFSETS[k]
    empty = point_voxel.new_zeros(0)
    per_offset = [found.get(k, (empty, empty)) for k in range(27)]
    sizes = [int(d.numel()) for d, _ in per_offset]
    bounds = tuple(itertools.accumulate(sizes, initial=0))
    dst = torch.cat([d for d, _ in per_offset])
    src = torch.cat([s for _, s in per_offset])
    if m == point_voxel.numel():  # one point per voxel: address the points directly
        voxel_point = torch.empty_like(point_voxel)
        voxel_point[point_voxel] = torch.arange(m, device=point_voxel.device)
        dst, src = voxel_point[dst], voxel_point[src]
    return VoxelNeighbours(point_voxel=point_voxel, voxel_count=count[:, None], src=src, dst=dst, bounds=bounds)


DENSE_CELLS_PER_POINT = 16
"""The kernel map looks neighbours up in a dense per-clip voxel table when its bounding boxes hold at most this
many cells per point (a scene crop at 1.5 cm holds ~2-8), else by binary search in the sorted voxel keys."""


def _half_neighbours(grid: torch.Tensor, batch: torch.Tensor, point_voxel: torch.Tensor,
                     unique_keys: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:  # fmt: skip
    """For offsets k = 0..12: (dst, src) voxel indices (dst ascending) with voxel src = voxel dst + OFFSETS[k].

    grid (N, 3), batch (N,), point_voxel (N,) into the sorted unique_keys (M,). Two equal-result lookups: a dense
    table of every clip's padded bounding box (one gather per offset; used where it is small) or searchsorted."""
    m = unique_keys.numel()
    out = []
    if m:
        extent = grid.max(0).values + 3  # (3,) cells per axis, one of padding on each side (coords >= 0)
        cells = int(batch.max()) + 1
        for e in extent.tolist():
            cells *= e
        if cells <= DENSE_CELLS_PER_POINT * grid.shape[0]:
            ey, ez = int(extent[1]), int(extent[2])
            rep = torch.empty(m, dtype=torch.int64, device=grid.device).scatter_(
                0, point_voxel, torch.arange(grid.shape[0], device=grid.device)
            )  # one point of each voxel
            g = grid[rep] + 1
            cell = ((batch[rep] * int(extent[0]) + g[:, 0]) * ey + g[:, 1]) * ez + g[:, 2]  # (M,)
            table = torch.full((cells,), -1, dtype=torch.int64, device=grid.device)
            table[cell] = torch.arange(m, device=grid.device)
            for k in range(CENTRE):
                dx, dy, dz = OFFSETS[k].tolist()
                hit = table[cell + ((dx * ey + dy) * ez + dz)]  # (M,) neighbour voxel or -1
                dst = torch.nonzero(hit >= 0).flatten()
                out.append((dst, hit[dst]))
            return out
    # A neighbour's key is the voxel's key plus a per-offset constant (the coordinate fields never carry:
    # coordinates stay inside [0, 2^18 - 2)).
    for k in range(CENTRE):
        dx, dy, dz = OFFSETS[k].tolist()
        query = unique_keys + ((dx << (2 * _AXIS_BITS)) + (dy << _AXIS_BITS) + dz)
        pos = torch.searchsorted(unique_keys, query).clamp_max(max(m - 1, 0))
        dst = torch.nonzero(unique_keys[pos] == query).flatten() if m else pos
        out.append((dst, pos[dst]))
    return out


def _compute_dtype(x: torch.Tensor) -> torch.dtype:
    """The GEMM dtype: autocast's (bf16) when autocast is on for x's device, else x's own."""
    dev = x.device.type
    if dev in ("cpu", "cuda") and torch.is_autocast_enabled(dev):
        return torch.get_autocast_dtype(dev)
    return x.dtype


def _save_ctx(ctx, x, w, rows, nbr, bias, feat, weight) -> None:  # noqa: ANN001
    """What both convolution Functions keep for their backward (the compute-dtype inputs, the kernel map)."""
    ctx.save_for_backward(x, w, rows)
    ctx.nbr = nbr
    ctx.has_bias = bias is not None
    ctx.dtypes = (feat.dtype, weight.dtype)


def _load_ctx(ctx, grad_out):  # noqa: ANN001
    """(x, w, rows, neighbours, (feat dtype, weight dtype), grad_out in the compute dtype) saved by _save_ctx."""
    x, w, rows = ctx.saved_tensors
    return x, w, rows, ctx.nbr, ctx.dtypes, grad_out.to(x.dtype)


class _SubMConvFunction(torch.autograd.Function):
    """out = centre GEMM + pair gather-GEMM-scatter + bias, with the backward written out (see module doc)."""

    @staticmethod
    def forward(ctx, feat, weight, bias, nbr: VoxelNeighbours, compute_dtype):  # noqa: ANN001
        # feat (N, C_in), weight (27, C_in, C_out), bias (C_out,) or None -> (N, C_out) float32/feat dtype
        acc_dtype = torch.promote_types(feat.dtype, torch.float32)
        x = feat.to(compute_dtype)
        w = weight.to(compute_dtype)
        rows = x if nbr.one_point_per_voxel else _voxel_mean(x, nbr)  # (R, C_in) rows the pairs index
        out = torch.mm(x, w[CENTRE]).to(acc_dtype)  # (N, C_out)
        if nbr.src.numel():
            acc = out if nbr.one_point_per_voxel else out.new_zeros(nbr.num_voxels, out.shape[1])
            b = nbr.bounds
            # offset by offset: each offset's gathered rows and products stay cache-sized (one gather of all
            # pairs at once moved ~1.2x more DRAM traffic on large clouds)
            for k in range(27):
                s, e = b[k], b[k + 1]
                if e > s:
                    y = torch.mm(rows.index_select(0, nbr.src[s:e]), w[k])  # (P_k, C_out)
                    acc.index_add_(0, nbr.dst[s:e], y.to(acc_dtype))
            if not nbr.one_point_per_voxel:
                out += acc.index_select(0, nbr.point_voxel)
        if bias is not None:
            out += bias.to(acc_dtype)
        _save_ctx(ctx, x, w, rows, nbr, bias, feat, weight)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):  # noqa: ANN001
        x, w, rows, nbr, (feat_dtype, weight_dtype), g = _load_ctx(ctx, grad_out)  # g: (N, C_out)
        # empty, not zeros: every slice is written below (a fresh zero fill of a 27 x 512 x 512 gradient is
        # a measurable part of a backward)
        grad_w = torch.empty(w.shape, dtype=torch.promote_types(weight_dtype, torch.float32), device=w.device)
        _mm_into(grad_w[CENTRE], x.t(), g)
        grad_x = torch.mm(g, w[CENTRE].t()).to(torch.promote_types(feat_dtype, torch.float32))  # (N, C_in)
        if not nbr.src.numel():
            grad_w[torch.arange(27, device=w.device) != CENTRE] = 0
        else:
            g_rows = g if nbr.one_point_per_voxel else _voxel_sum(g, nbr)  # (R, C_out) grad at each dst row
            # one point per voxel: the rows are the points, so the pair terms add straight onto the centre term
            grad_rows = grad_x if nbr.one_point_per_voxel else grad_x.new_zeros(rows.shape)
            b = nbr.bounds
            for k in range(27):  # offset by offset, as the forward (cache-sized temporaries)
                s, e = b[k], b[k + 1]
                if e > s:
                    g_k = g_rows.index_select(0, nbr.dst[s:e])  # (P_k, C_out)
                    x_k = rows.index_select(0, nbr.src[s:e])  # (P_k, C_in) regathered: cheaper than keeping it
                    _mm_into(grad_w[k], x_k.t(), g_k)
                    grad_rows.index_add_(0, nbr.src[s:e], torch.mm(g_k, w[k].t()).to(grad_rows.dtype))
                elif k != CENTRE:
                    grad_w[k].zero_()
            if not nbr.one_point_per_voxel:  # d mean / d x_j = 1 / count of j's voxel
                grad_x += (grad_rows / nbr.voxel_count.to(grad_rows.dtype)).index_select(0, nbr.point_voxel)
        grad_b = grad_out.sum(0) if ctx.has_bias else None
        return grad_x.to(feat_dtype), grad_w.to(weight_dtype), grad_b, None, None


class _SubMConvTableFunction(torch.autograd.Function):
    """The same convolution as one dense GEMM per row chunk over the neighbour table (im2col).

    The gathered (rows, 27 C_in) block holds zeros for empty neighbours, so it does ~3x the pair path's
    multiply-adds, but in one large GEMM and with no scatter in either direction: grad_input is the
    transposed convolution, a gather of the output gradients through the same table (offset 26 - k is
    -k) times the offset-flipped, transposed weight. It wins where channels are narrow (memory-bound GEMMs).
    """

    @staticmethod
    def forward(ctx, feat, weight, bias, nbr: VoxelNeighbours, compute_dtype):  # noqa: ANN001
        acc_dtype = torch.promote_types(feat.dtype, torch.float32)
        x = feat.to(compute_dtype)
        w = weight.to(compute_dtype)
        rows = x if nbr.one_point_per_voxel else _voxel_mean(x, nbr)  # (R, C_in)
        out_rows = _table_conv(rows, nbr.table(), w.reshape(-1, w.shape[2])).to(acc_dtype)  # (R, C_out)
        if nbr.one_point_per_voxel:
            out = out_rows
        else:
            out = torch.mm(x, w[CENTRE]).to(acc_dtype) + out_rows.index_select(0, nbr.point_voxel)
        if bias is not None:
            out += bias.to(acc_dtype)
        _save_ctx(ctx, x, w, rows, nbr, bias, feat, weight)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):  # noqa: ANN001
        x, w, rows, nbr, (feat_dtype, weight_dtype), g = _load_ctx(ctx, grad_out)  # g: (N, C_out)
        table = nbr.table()
        c_in, c_out = w.shape[1], w.shape[2]
        g_rows = g if nbr.one_point_per_voxel else _voxel_sum(g, nbr)  # (R, C_out)
        grad_w = torch.zeros(27 * c_in, c_out, dtype=torch.promote_types(weight_dtype, torch.float32), device=w.device)
        rows_pad = _zero_row(rows)
        for lo, hi in _row_chunks(table.shape[0], 27 * max(c_in, c_out)):
            cols = rows_pad.index_select(0, table[lo:hi].reshape(-1)).view(hi - lo, 27 * c_in)
            grad_w += torch.mm(cols.t(), g_rows[lo:hi]).to(grad_w.dtype)
        grad_w = grad_w.view(27, c_in, c_out)
        # the transposed conv: row u gets g[v] W_k^T from every v with table[v, k] = u, i.e. v = table[u, 26 - k];
        # so gather through the same table with row block j of the weight holding W[26 - j]^T: (27 C_out, C_in)
        w_t = w.flip(0).transpose(1, 2).reshape(27 * c_out, c_in)
        grad_rows = _table_conv(g_rows, table, w_t).to(torch.promote_types(feat_dtype, torch.float32))
        if nbr.one_point_per_voxel:
            grad_x = grad_rows
        else:
            grad_w[CENTRE] += torch.mm(x.t(), g).to(grad_w.dtype)
            grad_x = torch.mm(g, w[CENTRE].t()).to(grad_rows.dtype)
            grad_x += (grad_rows / nbr.voxel_count.to(grad_rows.dtype)).index_select(0, nbr.point_voxel)
        grad_b = grad_out.sum(0) if ctx.has_bias else None
        return grad_x.to(feat_dtype), grad_w.to(weight_dtype), grad_b, None, None


def _mm_into(out: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> None:
    """out[:] = a @ b; straight into `out` where the dtypes agree (no product temporary and copy: copying the
    256- and 512-wide weight gradients was 2.5 % of a PTv3 default-config forward + backward at 3k points)."""
    if out.dtype == a.dtype:
        torch.mm(a, b, out=out)
    else:
        out.copy_(torch.mm(a, b))


def _zero_row(rows: torch.Tensor) -> torch.Tensor:
    """(R, C) -> (R + 1, C) with a zero last row (what the table's empty slots point at)."""
    return torch.cat([rows, rows.new_zeros(1, rows.shape[1])])


def _row_chunks(num_rows: int, row_width: int, max_elements: int = 1 << 23) -> list[tuple[int, int]]:
    """Row ranges whose gathered (rows, row_width) blocks stay under max_elements (bounded memory)."""
    step = max(1, max_elements // max(row_width, 1))
    return [(lo, min(lo + step, num_rows)) for lo in range(0, num_rows, step)] or [(0, 0)]


def _table_conv(rows: torch.Tensor, table: torch.Tensor, w_flat: torch.Tensor) -> torch.Tensor:
    """(R, C_in) rows, (R, 27) table, (27 C_in, C_out) -> (R, C_out) = sum_k rows[table[:, k]] @ W_k."""
    rows_pad = _zero_row(rows)
    out = rows.new_empty(table.shape[0], w_flat.shape[1])
    c = rows.shape[1]
    for lo, hi in _row_chunks(table.shape[0], 27 * c):
        cols = rows_pad.index_select(0, table[lo:hi].reshape(-1)).view(hi - lo, 27 * c)  # (rows, 27 C_in)
        torch.mm(cols, w_flat, out=out[lo:hi])
    return out


def _voxel_mean(x: torch.Tensor, nbr: VoxelNeighbours) -> torch.Tensor:
    """(N, C) point rows -> (M, C) mean of each voxel's points."""
    acc = torch.promote_types(x.dtype, torch.float32)  # bf16 rows are summed in float32
    total = x.new_zeros(nbr.num_voxels, x.shape[1], dtype=acc).index_add_(0, nbr.point_voxel, x.to(acc))
    return (total / nbr.voxel_count.to(acc)).to(x.dtype)


def _voxel_sum(g: torch.Tensor, nbr: VoxelNeighbours) -> torch.Tensor:
    """(N, C) per-point output gradients -> (M, C) per-voxel sums (each voxel's conv output feeds all its points)."""
    acc = torch.promote_types(g.dtype, torch.float32)
    return g.new_zeros(nbr.num_voxels, g.shape[1], dtype=acc).index_add_(0, nbr.point_voxel, g.to(acc)).to(g.dtype)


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
        """feat: (N, C_in) -> (N, C_out), float32 (or float64 for float64 input) also under autocast."""
        dtype = _compute_dtype(feat)
        table = _use_table(self.in_channels, self.out_channels, nbr, dtype)
        fn = _SubMConvTableFunction if table else _SubMConvFunction
        return fn.apply(feat, self.weight, self.bias, nbr, dtype)


TABLE_MAX_CHANNELS = 128
"""Widest float32 conv (max of C_in, C_out) that takes the table path in inference (on shared-voxel levels)."""
TABLE_MIN_ROWS = 16384
"""Fewest rows (points or voxels) of a level where a float32 inference conv takes the table path."""
TABLE_FP32_CPU_FLAG = "avx512f"
"""A float32 CPU inference conv takes the table path only where the CPU has this /proc/cpuinfo flag."""


def _use_table(c_in: int, c_out: int, nbr: VoxelNeighbours, dtype: torch.dtype) -> bool:
    """Which path is faster, as measured on one CPU thread (benchmarks/ptv3.py, benchmarks/model.py, process CPU
    time): with gradients, the pair path in float32 and in bf16 (its backward moves less memory); in bf16
    inference the table path at every width (bf16 GEMMs on AMX gain more from one large GEMM than they lose to the
    table's ~3x multiply-adds). In float32 inference, on an AVX-512 CPU, the table path on large narrow levels where
    many points share voxels (batched planning candidates, robot points of all steps), the pair path otherwise (on
    the PTv3 default config at 50k points the table path made the float32 forward 1.25x slower). Without AVX-512
    (a 2-core Zen 1) the pair path was 1.6-2.4x faster than the table on every level of a planning forward of 16
    candidates, robot tokens pooled or not, so float32 inference there always takes it."""
    if torch.is_grad_enabled():
        return False
    if dtype in (torch.bfloat16, torch.float16):
        return True
    if nbr.src.device.type == "cpu" and TABLE_FP32_CPU_FLAG not in cpu_flags():
        return False
    shared = nbr.num_voxels <= 0.75 * nbr.point_voxel.shape[0]  # many points per voxel (robot points of all steps)
    return shared and max(c_in, c_out) <= TABLE_MAX_CHANNELS and nbr.num_rows >= TABLE_MIN_ROWS
