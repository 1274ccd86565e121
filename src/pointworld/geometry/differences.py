"""Mid-point finite differences over time: velocity and acceleration of point trajectories (Table 2, A.7).

v_t = (p_{t+1} - p_{t-1}) / (2 dt) for 0 < t < T - 1 and v_0 = v_{T-1} = 0 (the robot is taken to be at
rest at the edges of a model window); the acceleration is the same rule applied to v.
"""

from __future__ import annotations

import numpy as np
import torch

DEFAULT_DT = 0.1
"""Seconds between frames of a model window (10 steps of 0.1 s)."""


def _mid_point(x, dt: float):
    """Central difference over axis 0 with zeros at both ends."""
    out = x * 0  # zeros of the same type, dtype and device (numpy or torch)
    if x.shape[0] >= 3:
        out[1:-1] = (x[2:] - x[:-2]) / (2.0 * dt)
    return out


def finite_differences(positions, dt: float = DEFAULT_DT):
    """Velocity and acceleration of point trajectories by mid-point finite differences.

    positions: (T, R, 3) numpy array or torch tensor -> (vel, acc), each (T, R, 3) of the same type,
    dtype and device, zero at t = 0 and t = T - 1 (see the module doc). Differentiable for torch input.
    """
    if not dt > 0:
        raise ValueError(f"dt: must be positive, got {dt}")
    if not isinstance(positions, (np.ndarray, torch.Tensor)) or positions.ndim != 3 or positions.shape[-1] != 3:
        raise ValueError(f"positions: expected a (T, R, 3) array, got {getattr(positions, 'shape', type(positions))}")
    vel = _mid_point(positions, dt)
    return vel, _mid_point(vel, dt)
