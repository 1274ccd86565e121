"""Spline action space: clamped B-spline basis, sampling noise, refitting, candidate poses."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from scipy.interpolate import BSpline

from pointworld.plan.config import PAPER
from pointworld.plan.splines import SplineBasis, clamped_knots, offsets_to_candidates, sample_controls


def test_basis_has_the_configured_knots_and_degree_and_matches_scipy():
    basis = SplineBasis.for_config(PAPER)
    # 4 free knots + the fixed zero = 5 control points, cubic: 5 + 3 + 1 knots, clamped at both ends
    assert basis.degree == 3 and basis.matrix.shape == (PAPER.horizon + 1, PAPER.num_knots + 1)
    np.testing.assert_allclose(basis.knots, [0, 0, 0, 0, 0.5, 1, 1, 1, 1])
    c = np.random.default_rng(0).normal(size=5)
    times = np.linspace(0, 1, PAPER.horizon + 1)
    np.testing.assert_allclose(basis.matrix.numpy() @ c, BSpline(basis.knots, c, 3)(times), atol=1e-12)
    np.testing.assert_allclose(basis.matrix.sum(1).numpy(), 1.0, atol=1e-12)  # partition of unity
    quadratic = SplineBasis.for_config(dataclasses.replace(PAPER, degree=2))
    np.testing.assert_allclose(quadratic.knots, clamped_knots(5, 2))
    assert len(quadratic.knots) == 5 + 2 + 1


def test_samples_start_at_zero_end_at_last_knot_and_have_the_noise_scale():
    basis = SplineBasis.for_config(PAPER)
    nominal = torch.full((PAPER.num_knots, 6), 0.3, dtype=torch.float64)
    gen = torch.Generator().manual_seed(1)
    controls = sample_controls(nominal, 0.5, 4000, gen)  # (S, 4, 6)
    assert torch.equal(controls[0], nominal)  # sample 0 is the nominal itself
    noise = controls[1:] - nominal
    assert abs(float(noise.std()) - 0.5) < 0.01 and abs(float(noise.mean())) < 0.01
    offsets = basis.offsets(controls)  # (S, L + 1, 6)
    assert torch.all(offsets[:, 0] == 0)  # frame 0 is the current pose
    torch.testing.assert_close(offsets[:, -1], controls[:, -1])  # clamped: ends at the last control point
    again = sample_controls(nominal, 0.5, 4000, torch.Generator().manual_seed(1))
    assert torch.equal(again, controls)


def test_fit_recovers_controls():
    basis = SplineBasis.for_config(PAPER)
    controls = torch.randn(3, PAPER.num_knots, 7, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    torch.testing.assert_close(basis.fit(basis.offsets(controls)), controls)


def test_offsets_become_poses_in_action_units():
    cfg = PAPER
    T = cfg.horizon + 1
    off = torch.zeros(2, T, 6, dtype=torch.float64)
    off[0, :, 0] = torch.linspace(0, 1, T)  # 1 unit of +x translation at the end
    off[1, -1, 5] = 1.0  # 1 unit of rotation about world z at the last frame
    start = np.eye(4)
    start[:3, 3] = [0.4, 0.0, 0.2]
    cands = offsets_to_candidates(off, start, 0.7, cfg)
    np.testing.assert_allclose(cands.poses[0, -1, :3, 3], [0.4 + cfg.translation_unit, 0.0, 0.2])
    a = cfg.rotation_unit
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    np.testing.assert_allclose(cands.poses[1, -1, :3, :3], Rz, atol=1e-12)
    np.testing.assert_allclose(cands.poses[1, -1, :3, 3], start[:3, 3])  # rotation about the TCP
    assert np.all(cands.openness == 0.7)  # held: plan_gripper is off
