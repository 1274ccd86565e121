"""Serialization codes: hand-computed cases, bijectivity, locality, invertible orderings."""

from __future__ import annotations

import itertools

import pytest
import torch

from pointworld.model.serialization import (
    encode,
    hilbert_decode,
    hilbert_encode,
    serialize,
    z_order_decode,
    z_order_encode,
)


def cube(side: int) -> torch.Tensor:
    return torch.tensor(list(itertools.product(range(side), repeat=3)), dtype=torch.int64)  # (side^3, 3)


def test_z_order_hand_computed():
    g = torch.tensor([[0, 0, 0], [0, 0, 1], [0, 1, 0], [1, 0, 0], [1, 1, 1], [3, 0, 0], [0, 3, 0], [2, 1, 3]])
    # code bit 3i+2 = x_i, 3i+1 = y_i, 3i = z_i
    # (2,1,3): x=10 y=01 z=11 -> bits i=0: x0=0,y0=1,z0=1 -> 011; i=1: x1=1,y1=0,z1=1 -> 101 => 0b101011 = 43
    assert z_order_encode(g, depth=2).tolist() == [0, 1, 2, 4, 7, 36, 18, 43]


def test_hilbert_2x2x2_is_the_gray_code_walk():
    g = cube(2)
    # at one bit per axis the Hilbert index is the Gray-code rank: (x, x^y, x^y^z) read as binary
    expected = [(x << 2) | ((x ^ y) << 1) | (x ^ y ^ z) for x, y, z in g.tolist()]
    assert hilbert_encode(g, depth=1).tolist() == expected
    walk = g[torch.argsort(hilbert_encode(g, depth=1))].tolist()
    assert walk == [[0, 0, 0], [0, 0, 1], [0, 1, 1], [0, 1, 0], [1, 1, 0], [1, 1, 1], [1, 0, 1], [1, 0, 0]]


def test_hilbert_4x4x4_hand_computed_start_and_end():
    g = cube(4)
    walk = g[torch.argsort(hilbert_encode(g, depth=2))]
    # the curve starts at the origin, first fills the octant x<2,y<2,z<2, and ends at (3, 0, 0)
    assert walk[0].tolist() == [0, 0, 0]
    assert (walk[:8] < 2).all()
    assert walk[-1].tolist() == [3, 0, 0]
    # Skilling's algorithm worked by hand at b = 2 (see the module doc for the bit layout):
    # (0,1,0) -> transpose (0,0,1) -> 0b000_001 = 1; (1,0,0) -> (0,1,1) -> 3; (0,0,1) -> (1,1,1) -> 7
    pts = torch.tensor([[0, 0, 0], [0, 1, 0], [1, 0, 0], [0, 0, 1], [3, 0, 0]])
    assert hilbert_encode(pts, depth=2).tolist() == [0, 1, 3, 7, 63]


@pytest.mark.parametrize("depth", [1, 2, 3])
def test_hilbert_is_a_face_adjacent_bijection(depth):
    g = cube(1 << depth)
    code = hilbert_encode(g, depth)
    assert sorted(code.tolist()) == list(range(len(g)))
    walk = g[torch.argsort(code)]
    assert (walk[1:] - walk[:-1]).abs().sum(1).eq(1).all()  # every step moves to a face neighbour
    assert torch.equal(hilbert_decode(code, depth), g)


@pytest.mark.parametrize("depth", [2, 3, 16])
def test_codes_are_hierarchical(depth):
    g = torch.randint(0, 1 << min(depth, 5), (300, 3))
    for order in ("z", "z-trans", "hilbert", "hilbert-trans"):
        code = encode(g, order, depth)
        same_cell = (code >> 3)[:, None] == (code >> 3)[None]
        same_parent = ((g >> 1)[:, None] == (g >> 1)[None]).all(-1)
        assert torch.equal(same_cell, same_parent), order


def test_z_order_decode_inverts_and_transposed_swaps_axes():
    g = torch.randint(0, 1 << 16, (500, 3))
    assert torch.equal(z_order_decode(z_order_encode(g, 16), 16), g)
    assert torch.equal(encode(g, "z-trans", 16), z_order_encode(g[:, [1, 0, 2]], 16))
    assert torch.equal(encode(g, "hilbert-trans", 16), hilbert_encode(g[:, [1, 0, 2]], 16))


def test_serialize_orders_are_inverse_permutations_and_keep_clips_contiguous():
    g = torch.randint(0, 40, (400, 3))
    batch = torch.randint(0, 3, (400,))
    codes, order, inverse = serialize(g, batch, ("z", "hilbert"), depth=16)
    for o in range(2):
        assert torch.equal(order[o][inverse[o]], torch.arange(400))
        assert (codes[o][order[o]].diff() >= 0).all()
        assert (batch[order[o]].diff() >= 0).all()  # clip index lives in the high bits


def test_serialize_breaks_ties_by_key_not_by_index():
    g = torch.zeros(6, 3, dtype=torch.int64)  # all in one voxel
    batch = torch.zeros(6, dtype=torch.int64)
    key = torch.tensor([5.0, 1.0, 3.0, 0.0, 4.0, 2.0])
    _, order, _ = serialize(g, batch, ("z",), tie_keys=(key,))
    assert key[order[0]].tolist() == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]


def test_bad_coordinates_raise():
    with pytest.raises(ValueError, match="grid_coord"):
        z_order_encode(torch.tensor([[0, 0, 4]]), depth=2)
    with pytest.raises(ValueError, match="grid_coord"):
        hilbert_encode(torch.tensor([[-1, 0, 0]]), depth=2)
    with pytest.raises(ValueError, match="order"):
        encode(torch.zeros(1, 3, dtype=torch.int64), "peano")


def test_codes_of_small_coordinates_equal_the_full_depth_algorithm():
    # hilbert_encode skips the levels above the highest set bit (they only rotate the axes); a reference
    # run of the loop at full depth on coordinates with zero high bits must give the same integers.
    import pointworld.model.serialization as ser

    torch.manual_seed(0)
    for used in (1, 2, 5, 7, 11):
        grid = torch.randint(0, 1 << used, (500, 3))
        grid[0] = (1 << used) - 1  # the largest coordinate sets the used bits
        fast = ser.hilbert_encode(grid, 16)
        orig = ser._used_bits
        try:
            ser._used_bits = lambda g: 16  # force the full 16-level loop
            full = ser.hilbert_encode(grid, 16)
            full_z = ser.z_order_encode(grid, 16)
        finally:
            ser._used_bits = orig
        assert torch.equal(fast, full)
        assert torch.equal(ser.z_order_encode(grid, 16), full_z)


def test_serialize_of_shared_voxels_equals_a_stable_sort_of_point_codes():
    # serialize() encodes and sorts occupied voxels, then lays out each voxel's points in tie-key order; the
    # reference is the direct definition: stable sort of the point codes over the tie-key order.
    gen = torch.Generator().manual_seed(3)
    n = 3000
    g = torch.randint(0, 6, (n, 3), generator=gen)  # ~14 points per voxel
    batch = torch.randint(0, 3, (n,), generator=gen)
    kind = torch.randint(0, 4, (n,), generator=gen)
    within = torch.rand(n, generator=gen, dtype=torch.float64)
    orders = ("z", "z-trans", "hilbert", "hilbert-trans")
    codes, order, inverse = serialize(g, batch, orders, depth=16, tie_keys=(kind, within))
    base = torch.arange(n)
    for key in (within, kind):
        base = base[torch.sort(key[base], stable=True).indices]
    for o, name in enumerate(orders):
        code = encode(g, name, 16) | (batch << 48)
        assert torch.equal(codes[o], code)
        assert torch.equal(order[o], base[torch.sort(code[base], stable=True).indices])
        assert torch.equal(order[o][inverse[o]], torch.arange(n))
