"""Mid-point finite differences (Table 2): reference values, zero ends, numpy and torch alike."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pointworld.geometry.differences import finite_differences


def test_finite_differences_match_reference(rng):
    pos = rng.normal(size=(9, 4, 3))
    ref_v = np.zeros_like(pos)
    ref_v[1:-1] = (pos[2:] - pos[:-2]) / 0.4
    ref_a = np.zeros_like(pos)
    ref_a[1:-1] = (ref_v[2:] - ref_v[:-2]) / 0.4
    vel, acc = finite_differences(pos, dt=0.2)
    np.testing.assert_allclose(vel, ref_v, atol=1e-12)
    np.testing.assert_allclose(acc, ref_a, atol=1e-12)
    tv, ta = finite_differences(torch.from_numpy(pos), dt=0.2)
    assert isinstance(tv, torch.Tensor) and tv.dtype == torch.float64
    np.testing.assert_allclose(tv.numpy(), ref_v, atol=1e-12)
    np.testing.assert_allclose(ta.numpy(), ref_a, atol=1e-12)


def test_constant_velocity_gives_exact_interior_velocity_and_zero_acc():
    T, R = 11, 4
    rng = np.random.default_rng(0)
    start, vel = rng.normal(size=(R, 3)), rng.normal(size=(R, 3))
    positions = start[None] + 0.1 * np.arange(T)[:, None, None] * vel[None]
    v, a = finite_differences(positions, dt=0.1)
    assert np.allclose(v[1:-1], vel[None]) and np.all(v[0] == 0) and np.all(v[-1] == 0)
    # Velocity jumps from 0 to vel at the ends, so acceleration is nonzero next to them and zero inside.
    assert np.allclose(a[2:-2], 0) and np.all(a[0] == 0) and np.all(a[-1] == 0)
    assert np.allclose(a[1], vel / 0.2)


def test_quadratic_motion_gives_constant_interior_acceleration():
    t = 0.1 * np.arange(11)
    positions = np.zeros((11, 1, 3))
    positions[:, 0, 0] = 0.5 * 3.0 * t**2  # acceleration 3 m/s^2
    v, a = finite_differences(torch.tensor(positions), dt=0.1)
    assert isinstance(v, torch.Tensor)
    assert torch.allclose(v[1:-1, 0, 0], torch.tensor(3.0 * t[1:-1], dtype=torch.float64))
    assert torch.allclose(a[2:-2, 0, 0], torch.full((7,), 3.0, dtype=torch.float64))


def test_two_frames_are_at_rest():
    v, a = finite_differences(np.array([[[0.0, 0, 0]], [[1.0, 2, 3]]]))
    assert np.all(v == 0) and np.all(a == 0)


def test_finite_differences_rejects_bad_input():
    with pytest.raises(ValueError, match="positions"):
        finite_differences(np.zeros((5, 3)))
    with pytest.raises(ValueError, match="dt"):
        finite_differences(np.zeros((5, 2, 3)), dt=0.0)
