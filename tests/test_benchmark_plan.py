"""benchmarks/plan.py's alternated K comparison: the per-round ratios and the repeated candidates behind them."""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import load_benchmark

plan = load_benchmark("plan")


def test_larger_k_divides_each_round_by_the_same_round_of_the_next_smaller_k():
    rows = [{"K": 1, "candidates_per_cpu_s_by_round": [10.0, 5.0, 8.0]},
            {"K": 16, "candidates_per_cpu_s_by_round": [20.0, 10.0, 8.0]},
            {"K": 64, "candidates_per_cpu_s_by_round": [10.0, 12.0, 6.0]}]  # fmt: skip
    first, second = plan.larger_k(rows)
    assert (first["from_K"], first["to_K"]) == (1, 16)
    assert first["cpu_rate_ratio_by_round"] == pytest.approx([2.0, 2.0, 1.0])
    assert first["cpu_rate_ratio_median"] == pytest.approx(2.0)
    assert (second["from_K"], second["to_K"]) == (16, 64)
    # round by round, not best against best: the best rates (20 and 12) would give 0.6
    assert second["cpu_rate_ratio_by_round"] == pytest.approx([0.5, 1.2, 0.75])
    assert (second["cpu_rate_ratio_min"], second["cpu_rate_ratio_median"], second["cpu_rate_ratio_max"]) == \
        pytest.approx((0.5, 0.75, 1.2))  # fmt: skip


def test_a_larger_k_repeats_the_same_sampled_candidates():
    from pointworld.plan.config import mppi_profile
    from pointworld.plan.families import make_env

    env = make_env("push_box", 0, 0)
    try:
        cfg = mppi_profile("bench")
        base = plan._candidates(env, cfg, plan.BASE_CANDIDATES)
        few = plan._candidates(env, cfg, 5)
        many = plan._candidates(env, cfg, 2 * plan.BASE_CANDIDATES + 3)
    finally:
        env.close()
    n = plan.BASE_CANDIDATES
    assert many.num_candidates == 2 * n + 3 and few.num_candidates == 5
    np.testing.assert_array_equal(many.poses[:n], base.poses)
    np.testing.assert_array_equal(many.poses[n : 2 * n], base.poses)
    np.testing.assert_array_equal(many.poses[2 * n :], base.poses[:3])
    np.testing.assert_array_equal(many.openness[n : 2 * n], base.openness)
    # K below the base: K samples of their own, all different
    assert len({p.tobytes() for p in few.poses}) == 5


def test_the_ks_are_timed_growing_and_shrinking_in_turn():
    assert [plan.round_order(3, r) for r in range(4)] == [[0, 1, 2], [2, 1, 0], [0, 1, 2], [2, 1, 0]]
    assert plan.round_order(1, 1) == [0]
