"""The shared per-point rules of eval/metrics.py that eval, the demo and the viewer all use."""

from __future__ import annotations

import dataclasses

import numpy as np

from pointworld.config import EvalConfig, LossConfig
from pointworld.eval.metrics import sigma_metres, valid_point_steps
from tests.conftest import random_flow_clip


def test_valid_point_steps_counts_all_depth_valid_sim_points_but_only_visible_real_ones(rng):
    sim = random_flow_clip(rng, num_points=50, horizon=4, domain="sim")
    depth = rng.random(50) > 0.3
    visibility = rng.random((4, 50)) > 0.5
    sim = dataclasses.replace(sim, scene=dataclasses.replace(sim.scene, depth_valid=depth), visibility=visibility)
    real = dataclasses.replace(sim, domain="real")
    cfg = EvalConfig()
    assert cfg.sim_use_all_points
    np.testing.assert_array_equal(valid_point_steps(sim, cfg), np.broadcast_to(depth, (4, 50)))
    np.testing.assert_array_equal(valid_point_steps(real, cfg), visibility & depth)
    only_visible = dataclasses.replace(cfg, sim_use_all_points=False)
    np.testing.assert_array_equal(valid_point_steps(sim, only_visible), visibility & depth)


def test_sigma_metres_is_the_residual_scale_times_exp_half_log_variance():
    scale = LossConfig().residual_scale
    got = sigma_metres(np.array([[0.0, 2 * np.log(2.0)]], dtype=np.float32))
    np.testing.assert_allclose(got, [[scale, 2 * scale]], rtol=1e-6)
    assert got.dtype == np.float64 and got.shape == (1, 2)


def test_sigma_metres_clamps_to_the_range_training_sees():
    cfg = LossConfig()
    got = sigma_metres(np.array([40.0, -40.0]))  # an untrained head's extremes
    np.testing.assert_allclose(got, cfg.residual_scale * np.exp(0.5 * np.array([cfg.log_var_max, cfg.log_var_min])))
