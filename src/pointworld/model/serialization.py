"""Serialization of voxel grid coordinates by space-filling curves (z-order and Hilbert).

A serialization maps each integer voxel coordinate (x, y, z) in [0, 2^depth)^3 to a code; sorting by
the code lays the 3D points on a 1D curve that keeps neighbours close, so contiguous chunks of the
sorted order ("patches") are spatially local. Four orders are used, as in Point Transformer V3:
"z", "z-trans", "hilbert", "hilbert-trans"; the transposed variants swap the x and y axes first.

Bit conventions (fixed, tested on hand-computed cases):
- z-order: code bit 3i+2 is x's bit i, bit 3i+1 is y's, bit 3i is z's (x most significant).
- Hilbert: Skilling's transpose algorithm ("Programming the Hilbert curve", 2004) with the three
  axes in (x, y, z) order; the transposed axes are interleaved with x's bit most significant.
Both curves are hierarchical: code >> 3k identifies the aligned 2^k-cube a voxel lies in, which is
what grid pooling uses. The clip index goes above the 3 * depth code bits, so clips stay contiguous.
"""

from __future__ import annotations

import torch

ORDERS: tuple[str, ...] = ("z", "z-trans", "hilbert", "hilbert-trans")

# Bits per axis; 3 * 16 = 48 code bits leave 15 bits (32768 clips) for the batch index in int64.
DEFAULT_DEPTH = 16


def _check_coords(grid: torch.Tensor, depth: int) -> None:
    if grid.ndim != 2 or grid.shape[1] != 3:
        raise ValueError(f"grid_coord: expected shape (N, 3), got {tuple(grid.shape)}")
    if grid.dtype not in (torch.int32, torch.int64):
        raise ValueError(f"grid_coord: expected an integer tensor, got {grid.dtype}")
    if not 1 <= depth <= 20:
        raise ValueError(f"depth: expected 1..20 bits per axis, got {depth}")
    if grid.numel() and (int(grid.min()) < 0 or int(grid.max()) >= (1 << depth)):
        raise ValueError(
            f"grid_coord: values must lie in [0, 2^{depth}); got [{int(grid.min())}, {int(grid.max())}] "
            "(is the cloud larger than the serialization depth allows?)"
        )


def _interleave(x: torch.Tensor, y: torch.Tensor, z: torch.Tensor, depth: int) -> torch.Tensor:
    """Interleave the low `depth` bits of three (N,) int64 tensors: bit i of x -> code bit 3i+2."""
    code = torch.zeros_like(x)
    for i in range(depth):
        code |= ((x >> i) & 1) << (3 * i + 2)
        code |= ((y >> i) & 1) << (3 * i + 1)
        code |= ((z >> i) & 1) << (3 * i)
    return code


def _deinterleave(code: torch.Tensor, depth: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    x, y, z = torch.zeros_like(code), torch.zeros_like(code), torch.zeros_like(code)
    for i in range(depth):
        x |= ((code >> (3 * i + 2)) & 1) << i
        y |= ((code >> (3 * i + 1)) & 1) << i
        z |= ((code >> (3 * i)) & 1) << i
    return x, y, z


def z_order_encode(grid: torch.Tensor, depth: int = DEFAULT_DEPTH) -> torch.Tensor:
    """(N, 3) integer voxel coords in [0, 2^depth) -> (N,) int64 Morton codes."""
    _check_coords(grid, depth)
    g = grid.long()
    return _interleave(g[:, 0], g[:, 1], g[:, 2], _used_bits(grid))  # zero high bits add nothing


def _used_bits(grid: torch.Tensor) -> int:
    """Bits needed for the largest coordinate (at least 1); coordinates are already checked to be >= 0."""
    return max(1, int(grid.max()).bit_length()) if grid.numel() else 1


def z_order_decode(code: torch.Tensor, depth: int = DEFAULT_DEPTH) -> torch.Tensor:
    """(N,) int64 Morton codes -> (N, 3) int64 voxel coords (inverse of z_order_encode)."""
    return torch.stack(_deinterleave(code.long(), depth), dim=1)


def hilbert_encode(grid: torch.Tensor, depth: int = DEFAULT_DEPTH) -> torch.Tensor:
    """(N, 3) integer voxel coords in [0, 2^depth) -> (N,) int64 Hilbert indices.

    Consecutive indices are face-adjacent voxels; every aligned 2^k-cube is one contiguous range.
    """
    _check_coords(grid, depth)
    used = _used_bits(grid)
    if used < depth:
        # Levels above the highest set bit only rotate the axes: with the q bit clear everywhere, one pass of
        # the loop below exchanges the low bits of X0 with X1, then with X2, i.e. (x, y, z) -> (z, x, y). So the
        # depth-`depth` code equals the depth-`used` code of the rotated coordinates (tested bit for bit), at
        # a fraction of the work: clouds span a few dozen voxels, not 2^16.
        rotation = ([0, 1, 2], [2, 0, 1], [1, 2, 0])[(depth - used) % 3]
        return hilbert_encode(grid[:, rotation], used)
    X = [grid[:, i].long().clone() for i in range(3)]
    # Inverse undo: walk the bits from the top, reflecting / exchanging the lower bits per axis.
    q = 1 << (depth - 1)
    while q > 1:
        p = q - 1
        for i in range(3):
            has = (X[i] & q) != 0
            # bit set: invert the low bits of X[0]; bit clear: exchange low bits of X[0] and X[i]
            t = (X[0] ^ X[i]) & p
            X0_inv = X[0] ^ p
            X0_ex = X[0] ^ t
            Xi_ex = X[i] ^ t
            if i == 0:
                X[0] = torch.where(has, X0_inv, X[0])  # exchange with itself is a no-op
            else:
                X[i] = torch.where(has, X[i], Xi_ex)
                X[0] = torch.where(has, X0_inv, X0_ex)
        q >>= 1
    # Gray encode.
    X[1] = X[1] ^ X[0]
    X[2] = X[2] ^ X[1]
    t = torch.zeros_like(X[0])
    q = 1 << (depth - 1)
    while q > 1:
        t = torch.where((X[2] & q) != 0, t ^ (q - 1), t)
        q >>= 1
    X = [x ^ t for x in X]
    return _interleave(X[0], X[1], X[2], depth)


def hilbert_decode(code: torch.Tensor, depth: int = DEFAULT_DEPTH) -> torch.Tensor:
    """(N,) int64 Hilbert indices -> (N, 3) int64 voxel coords (inverse of hilbert_encode)."""
    X = list(_deinterleave(code.long(), depth))
    n = 2 << (depth - 1)
    # Gray decode by H ^ (H / 2).
    t = X[2] >> 1
    X[2] = X[2] ^ X[1]
    X[1] = X[1] ^ X[0]
    X[0] = X[0] ^ t
    # Undo excess work, from the low bits up.
    q = 2
    while q != n:
        p = q - 1
        for i in (2, 1, 0):
            has = (X[i] & q) != 0
            t = (X[0] ^ X[i]) & p
            if i == 0:
                X[0] = torch.where(has, X[0] ^ p, X[0])
            else:
                new_i = torch.where(has, X[i], X[i] ^ t)
                X[0] = torch.where(has, X[0] ^ p, X[0] ^ t)
                X[i] = new_i
        q <<= 1
    return torch.stack(X, dim=1)


def encode(grid: torch.Tensor, order: str, depth: int = DEFAULT_DEPTH) -> torch.Tensor:
    """(N, 3) voxel coords -> (N,) int64 codes of one of ORDERS."""
    if order not in ORDERS:
        raise ValueError(f"order: expected one of {ORDERS}, got {order!r}")
    if order.endswith("-trans"):
        grid = grid[:, [1, 0, 2]]  # swap x and y
    return z_order_encode(grid, depth) if order.startswith("z") else hilbert_encode(grid, depth)


def serialize(
    grid: torch.Tensor,
    batch: torch.Tensor,
    orders: tuple[str, ...] | list[str],
    depth: int = DEFAULT_DEPTH,
    tie_keys: tuple[torch.Tensor, ...] = (),
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Serialize a packed cloud under several orders.

    grid: (N, 3) voxel coords; batch: (N,) int64 clip index; tie_keys: (N,) tensors that order points
    sharing a voxel (most significant first) so the result does not depend on the input order.
    Returns codes (O, N) int64 with the clip index in the high bits, order (O, N) with
    codes[o, order[o]] sorted, and inverse (O, N) with order[o, inverse[o]] = arange(N).
    """
    max_batch = 1 << (63 - 3 * depth)
    if batch.numel() and int(batch.max()) >= max_batch:
        raise ValueError(f"batch: at most {max_batch} clips fit with serialization depth {depth}")
    n = grid.shape[0]
    device = grid.device
    batch = batch.long()
    # Codes are a function of the (clip, voxel) only, and distinct voxels of a clip have distinct codes (both
    # curves are bijections): so encode and sort the occupied voxels, not the points (batched planning clouds
    # hold ~2.6 points per voxel: robot points of all steps), and lay each voxel's points out in tie-key order.
    # The result equals a stable sort of the point codes over the tie-key order.
    _check_coords(grid, depth)
    g = grid.long()
    key = (batch << (3 * depth)) | (g[:, 0] << (2 * depth)) | (g[:, 1] << depth) | g[:, 2]
    _, voxel = torch.unique(key, sorted=True, return_inverse=True)  # (N,) voxel of each point
    num_voxels = int(voxel.max()) + 1 if n else 0
    if num_voxels == n:  # one point per voxel: no ties, the tie keys change nothing
        codes = [encode(grid, name, depth) | (batch << (3 * depth)) for name in orders]
        code_t = torch.stack(codes)
        order_t = torch.sort(code_t, dim=1).indices  # codes are unique per point
    else:
        rep = torch.empty(num_voxels, dtype=torch.int64, device=device)
        rep.scatter_(0, voxel, torch.arange(n, device=device))  # one point of each voxel
        voxel_grid, voxel_batch = grid[rep], batch[rep]  # (V, 3), (V,)
        # points grouped by voxel (voxels ascending), each voxel's points in tie-key order
        by_voxel = torch.arange(n, device=device)
        for tie in (*reversed(tie_keys), voxel):
            by_voxel = by_voxel[torch.sort(tie[by_voxel], stable=True).indices]
        count = torch.bincount(voxel, minlength=num_voxels)  # (V,)
        start = torch.cumsum(count, 0) - count  # (V,) each voxel's first slot in by_voxel
        codes, perms = [], []
        for name in orders:
            voxel_code = encode(voxel_grid, name, depth) | (voxel_batch << (3 * depth))  # (V,)
            codes.append(voxel_code[voxel])
            ranked = torch.sort(voxel_code).indices  # (V,) voxels in curve order (codes unique per voxel)
            c = count[ranked]
            # slot p of the output is point (p - first output slot of its voxel) of that voxel's run in by_voxel
            shift = torch.repeat_interleave(start[ranked] - (torch.cumsum(c, 0) - c), c)  # (N,)
            perms.append(by_voxel[shift + torch.arange(n, device=device)])
        code_t, order_t = torch.stack(codes), torch.stack(perms)
    inverse_t = torch.empty_like(order_t)
    inverse_t.scatter_(1, order_t, _arange_like(order_t))
    return code_t, order_t, inverse_t


def _arange_like(order: torch.Tensor) -> torch.Tensor:
    return torch.arange(order.shape[1], device=order.device).expand_as(order)
