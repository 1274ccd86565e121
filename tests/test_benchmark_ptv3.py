"""benchmarks/ptv3.py's side-by-side with Pointcept's PTv3: the ratio pairing, the reference loader's errors and the
DropPath stand-in (the reference itself needs spconv and torch_scatter, which the project does not install)."""

from __future__ import annotations

import pytest
import torch

from tests.conftest import load_benchmark

ptv3 = load_benchmark("ptv3")
ptv3_reference = load_benchmark("ptv3_reference")


def _case(points, mode, precision, threads, cpu_units, wall_units):
    return {"points": points, "mode": mode, "precision": precision, "threads": threads,
            "units_cpu_median": cpu_units, "units_wall_median": wall_units}  # fmt: skip


def test_each_case_is_divided_by_the_reference_of_its_own_points_mode_and_threads():
    cases = [
        _case(1000, "fwd", "fp32", 1, 0.4, 0.5),
        _case(1000, "fwd", "reference", 1, 0.8, 1.0),
        _case(1000, "fwd_bwd", "fp32", 1, 1.2, 1.2),
        _case(1000, "fwd_bwd", "reference", 1, 1.6, 2.4),
        _case(1000, "fwd", "bf16", 1, 0.2, 0.25),
        _case(3000, "fwd", "fp32", 1, 1.0, 1.0),  # no reference at 3k
        _case(1000, "fwd", "fp32", 2, 0.3, 0.3),  # no reference at 2 threads
    ]
    ptv3._add_measured_ratios(cases)
    assert cases[0]["ratio_to_measured_reference_cpu"] == pytest.approx(0.5)
    assert cases[0]["ratio_to_measured_reference_wall"] == pytest.approx(0.5)
    assert cases[2]["ratio_to_measured_reference_cpu"] == pytest.approx(0.75)
    assert cases[2]["ratio_to_measured_reference_wall"] == pytest.approx(0.5)
    assert cases[4]["ratio_to_measured_reference_cpu"] == pytest.approx(0.25)  # bf16 against the fp32 reference
    for c in (cases[1], cases[3], cases[5], cases[6]):
        assert "ratio_to_measured_reference_cpu" not in c


def test_a_folder_that_is_not_a_pointcept_checkout_is_refused_by_name(tmp_path):
    (tmp_path / "model.py").write_text("")  # no serialization/ beside it
    with pytest.raises(SystemExit, match="Pointcept/PointTransformerV3"):
        ptv3_reference.load_reference(tmp_path)


def test_the_drop_path_stand_in_drops_whole_points_and_rescales():
    torch.manual_seed(0)
    layer = ptv3_reference._DropPath(0.5)
    x = torch.ones(2000, 8)
    layer.eval()
    assert torch.equal(layer(x), x)
    layer.train()
    y = layer(x)
    rows = y[:, 0]
    assert set(torch.unique(rows).tolist()) == {0.0, 2.0}  # dropped, or kept and scaled by 1 / keep
    assert torch.equal(y, rows[:, None].expand_as(y))  # a point is dropped in all its channels
    assert 0.45 < float((rows > 0).float().mean()) < 0.55
