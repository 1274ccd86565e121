"""benchmarks/sparse_conv.py: the PTv3 levels it times, its rows, and its refusal where spconv is missing (the project
does not install spconv, so the reference itself is not run here)."""

from __future__ import annotations

import importlib.util

import pytest
import torch

from tests.conftest import load_benchmark

sparse_conv = load_benchmark("sparse_conv")


def test_the_levels_are_the_ptv3_default_configs_grid_pooling_of_the_tabletop_cloud():
    levels = sparse_conv.ptv3_levels(600)
    assert len(levels) == len(sparse_conv.CHANNELS) == 5
    assert levels[0].num_points == 600
    for fine, coarse in zip(levels, levels[1:]):
        cells = torch.unique(fine.grid >> 1, dim=0)  # each coarse point is one occupied 2^3 cell of the finer level
        assert coarse.num_points == cells.shape[0]
        assert torch.equal(torch.unique(coarse.grid, dim=0), cells)


def test_a_level_row_has_both_paths_and_their_ratio():
    level = sparse_conv.ptv3_levels(300)[1]
    row = sparse_conv.time_level(level, 16, repeats=1, reference=False)
    assert row["points"] == level.num_points and row["channels"] == 16
    assert row["pairs"] == int(level.neighbours().src.numel()) > 0
    assert row["pair_ms"] > 0 and row["table_ms"] > 0
    assert row["table_over_pair"] == pytest.approx(row["table_ms"] / row["pair_ms"])
    assert "spconv_ms" not in row


def test_both_paths_it_times_compute_the_same_gradients():
    level = sparse_conv.ptv3_levels(300)[0]
    (w_pair, x_pair), (w_table, x_table) = (sparse_conv.pointworld_step(level, 8, t)() for t in (False, True))
    assert float(w_pair.abs().max()) > 0 and float(x_pair.abs().max()) > 0
    assert torch.allclose(w_pair, w_table, atol=1e-4)
    assert torch.allclose(x_pair, x_table, atol=1e-5)


@pytest.mark.skipif(importlib.util.find_spec("spconv") is not None, reason="spconv is installed here")
def test_the_reference_without_spconv_is_refused_by_name():
    level = sparse_conv.ptv3_levels(200)[0]
    with pytest.raises(SystemExit, match="spconv"):
        sparse_conv.spconv_step(level, 8)
