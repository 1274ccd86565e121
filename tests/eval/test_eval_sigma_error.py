"""Uncertainty metric: Spearman(predicted σ, actual error) over the valid point-steps of real-domain clips."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from scipy.stats import spearmanr
from torch import nn

from pointworld.config import EvalConfig
from pointworld.eval.metrics import sigma_metres, spearman
from pointworld.eval.runner import evaluate_models
from tests.conftest import random_flow_clip


def test_spearman_hand_cases_and_ties():
    # ranks (1, 2, 3, 4) vs (1, 3, 2, 4): 1 - 6 * 2 / (4 * 15) = 0.8
    assert spearman(np.array([1.0, 2, 3, 4]), np.array([10.0, 30, 20, 40])) == pytest.approx(0.8)
    assert spearman(np.arange(5.0), -np.arange(5.0) ** 3) == pytest.approx(-1.0)
    rng = np.random.default_rng(0)
    a, b = rng.integers(0, 4, 300).astype(float), rng.normal(size=300)  # many ties in a
    assert spearman(a, b) == pytest.approx(spearmanr(a, b).statistic, abs=1e-12)
    assert np.isnan(spearman(np.ones(5), np.arange(5.0)))  # constant σ: no ranking
    assert np.isnan(spearman(np.ones(1), np.ones(1)))
    with pytest.raises(ValueError, match="different sizes"):
        spearman(np.ones(3), np.ones(4))


class _Shaky(nn.Module):
    """Stand-in world model: moves every point by a known per-point-step offset and predicts log-variances
    that rank those offsets imperfectly (noise added)."""

    def __init__(self, offsets: torch.Tensor, log_var: torch.Tensor) -> None:
        super().__init__()
        self.offsets, self.log_var = offsets, log_var

    def forward(self, batch):
        H = batch.horizon
        return batch.scene_points[None].expand(H, -1, -1) + self.offsets, self.log_var


def test_eval_reports_sigma_error_spearman_on_real_clips_only(rng):
    real = random_flow_clip(rng, num_points=60, horizon=3, domain="real")
    vis = real.visibility.copy()
    vis[1, :20] = False  # occluded point-steps must not count
    real = dataclasses.replace(real, visibility=vis, clip_id="r")
    sim = dataclasses.replace(random_flow_clip(rng, num_points=40, horizon=3, domain="sim"), clip_id="s")
    n = 60 + 40
    offsets = torch.as_tensor(rng.normal(scale=0.02, size=(3, n, 3)), dtype=torch.float32)
    log_var = torch.as_tensor(rng.normal(size=(3, n)), dtype=torch.float32)
    res = evaluate_models({"m": _Shaky(offsets, log_var)}, iter([real, sim]), EvalConfig(batch_size=2))["m"]
    # direct computation on the real clip (first in the batch: points 0..59)
    pred = real.scene.points[None] + offsets[:, :60].numpy()
    err = np.linalg.norm(pred.astype(np.float64) - real.future_positions, axis=-1)
    valid = real.visibility & real.scene.depth_valid[None]
    sigma = sigma_metres(log_var[:, :60].numpy())
    got = res["sigma_error_real"]
    assert got["clips"] == 1 and got["pairs"] == int(valid.sum()) < 180
    assert got["spearman"] == pytest.approx(spearmanr(sigma[valid], err[valid]).statistic, abs=1e-9)
    # a σ that follows the error exactly scores 1; sim-only evaluation reports nothing
    exact = torch.as_tensor(np.log(np.concatenate([err, np.ones((3, 40))], 1) ** 2 + 1e-12), dtype=torch.float32)
    exact = exact.clamp(-8, 4)  # inside the loss's log-variance range: no ties from the clamp
    res = evaluate_models({"m": _Shaky(offsets, exact)}, iter([real, sim]), EvalConfig(batch_size=2))["m"]
    assert res["sigma_error_real"]["spearman"] > 0.99
    res = evaluate_models({"m": _Shaky(offsets[:, 60:], log_var[:, 60:])}, iter([sim]), EvalConfig())["m"]
    assert "sigma_error_real" not in res
