"""Spline-parameterised TCP trajectories: the planner's action space (A.9.1: cubic splines, 4 knots).

A trajectory is a clamped B-spline of `degree` over the planning horizon whose control points are a fixed
zero at t = 0 followed by `num_knots` free control points, each a D-vector (D = 6: translation and rotation
vector, + 1 for openness) in normalised action units (see pointworld.plan.config). The clamped knot vector
makes the curve start exactly at the zero control point (the current pose) and end at the last one. The
basis matrix B (L + 1, num_knots + 1) is built once (Cox-de Boor); a batch of controls becomes offsets by
one matrix product.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from pointworld.geometry.se3 import axis_angle_to_matrix_torch
from pointworld.plan.candidates import Candidates
from pointworld.plan.config import MPPIConfig


def clamped_knots(num_control: int, degree: int) -> np.ndarray:
    """(num_control + degree + 1,) clamped uniform knot vector on [0, 1]."""
    interior = num_control - degree - 1
    if interior < 0:
        raise ValueError(f"degree: {degree} needs at least {degree + 1} control points, got {num_control}")
    inner = np.linspace(0.0, 1.0, interior + 2)[1:-1]
    return np.concatenate([np.zeros(degree + 1), inner, np.ones(degree + 1)])


def bspline_basis_matrix(times: np.ndarray, knots: np.ndarray, degree: int) -> np.ndarray:
    """(T, num_control) B-spline basis values N_{i,degree}(t) at `times` (T,) in [0, 1] (Cox-de Boor);
    the last span is closed so t = 1 gives the last control point exactly."""
    times = np.asarray(times, dtype=np.float64)
    num_control = len(knots) - degree - 1
    # degree 0: indicator of the span [k_i, k_{i+1}); t = 1 falls in the last non-empty span
    N = np.zeros((len(times), len(knots) - 1))
    for i in range(len(knots) - 1):
        if knots[i] < knots[i + 1]:
            N[:, i] = (times >= knots[i]) & (times < knots[i + 1])
    last = max(i for i in range(len(knots) - 1) if knots[i] < knots[i + 1])
    N[times >= knots[-1], last] = 1.0
    for p in range(1, degree + 1):
        nxt = np.zeros((len(times), len(knots) - 1 - p))
        for i in range(len(knots) - 1 - p):
            left = knots[i + p] - knots[i]
            right = knots[i + p + 1] - knots[i + 1]
            if left > 0:
                nxt[:, i] += (times - knots[i]) / left * N[:, i]
            if right > 0:
                nxt[:, i] += (knots[i + p + 1] - times) / right * N[:, i + 1]
        N = nxt
    return N[:, :num_control]


@dataclass(frozen=True)
class SplineBasis:
    """The spline of a planner config over `horizon` steps.

    knots: (num_knots + 1 + degree + 1,) knot vector; matrix: (L + 1, num_knots + 1) float64 tensor whose
    column 0 belongs to the fixed zero control point.
    """

    degree: int
    knots: np.ndarray
    matrix: torch.Tensor

    @classmethod
    def for_config(cls, cfg: MPPIConfig) -> SplineBasis:
        knots = clamped_knots(cfg.num_knots + 1, cfg.degree)
        times = np.linspace(0.0, 1.0, cfg.horizon + 1)
        return cls(cfg.degree, knots, torch.as_tensor(bspline_basis_matrix(times, knots, cfg.degree)))

    @property
    def num_frames(self) -> int:
        return int(self.matrix.shape[0])

    def offsets(self, controls: torch.Tensor) -> torch.Tensor:
        """controls (S, num_knots, D) -> offsets (S, L + 1, D); offsets[:, 0] = 0 (the fixed zero point)."""
        return torch.einsum("tc,scd->std", self.matrix[:, 1:].to(controls.dtype), controls)

    def fit(self, offsets: torch.Tensor) -> torch.Tensor:
        """Least-squares controls (S, num_knots, D) whose spline best matches offsets (S, L + 1, D)."""
        B = self.matrix[:, 1:].to(offsets.dtype)  # (L + 1, n)
        return torch.linalg.lstsq(B.expand(offsets.shape[0], -1, -1), offsets).solution


def sample_controls(
    nominal: torch.Tensor, sigma: float, num_samples: int, generator: torch.Generator, include_nominal: bool = True
) -> torch.Tensor:
    """nominal (n, D) + N(0, σ²) noise -> (S, n, D) controls; sample 0 is the nominal itself when asked."""
    noise = torch.randn((num_samples, *nominal.shape), generator=generator, dtype=nominal.dtype) * sigma
    if include_nominal:
        noise[0] = 0.0
    return nominal[None] + noise


def offsets_to_candidates(
    offsets: torch.Tensor, start_pose: np.ndarray, start_openness: float, cfg: MPPIConfig
) -> Candidates:
    """Offsets (S, L + 1, D) in action units around the TCP start pose (4, 4) -> Candidates.

    Translation offsets are added to the start position (world frame); rotation offsets are rotation vectors
    applied on the left of the start orientation (world-frame rotation about the TCP); openness is the start
    openness plus its offset, clipped to [0, 1] (held when cfg.plan_gripper is off).
    """
    S, T, _ = offsets.shape
    off = offsets.to(torch.float64)
    start = torch.as_tensor(start_pose, dtype=torch.float64)
    poses = start.expand(S, T, 4, 4).clone()  # (S, T, 4, 4)
    poses[..., :3, 3] += off[..., :3] * cfg.translation_unit
    if cfg.rotate:
        rotvec = off[..., 3:6] * cfg.rotation_unit  # (S, T, 3)
        # Rodrigues normalises the axis with a clamp, so a zero rotation vector gives the identity
        poses[..., :3, :3] = axis_angle_to_matrix_torch(rotvec, rotvec.norm(dim=-1)) @ start[:3, :3]
    openness = torch.full((S, T), float(start_openness), dtype=torch.float64)
    if cfg.plan_gripper:
        openness = openness + off[..., 6] * cfg.openness_unit
    return Candidates(poses=poses.numpy(), openness=openness.clamp(0.0, 1.0).numpy())
