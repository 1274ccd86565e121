"""Planner settings: MPPI (supplementary A.9.1) and the A.9.2 cost weights, with named profiles.

Action units. The planner's action is a 6-DoF offset of the gripper TCP from its pose at planning time
(translation in the world frame, rotation as a rotation vector about the TCP in the world frame), plus an
optional gripper-openness offset. One normalised action unit is `translation_unit` metres of translation
(0.15 m), `rotation_unit` radians of rotation (0.30 rad) and `openness_unit` of openness (1.0) at a spline
control point; σ_max = 0.5 therefore means 7.5 cm / 0.15 rad of noise per control point at the first
iteration and σ_min = 0.05 means 7.5 mm / 0.015 rad at the last.

Cost normalisation before β. The total costs J_k of one iteration's samples are min-shifted and divided by
their range, Ĵ_k = (J_k − min J) / (max J − min J + 1e-12) ∈ [0, 1], and the weights are
ω_k ∝ exp(−Ĵ_k / β). With β = 0.05 a sample whose cost is 5 % of the batch's range above the best gets
e^{-1} of the best sample's weight, independent of the task's cost scale (metres², which differs by
orders of magnitude between tasks).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass


@dataclass(frozen=True)
class CostWeights:
    """Weights of the A.9.2 cost terms (each term is also reported on its own, unweighted)."""

    task: float = 1.0
    """Task cost: mean over task points of ½‖p − g‖² (m²) at the final step."""
    task_all: float = 0.0
    """Extra weight of the same task cost averaged over all L steps (0 = final step only, as the paper)."""
    proximity: float = 1.0
    """End-effector proximity: min over frames of ½ d² (m²), d = TCP distance beyond `proximity_radius` from
    the nearest task point at planning time. Mild in effect: it vanishes once the TCP has come within the
    radius at any frame, and only orders the samples that have not (where the task cost is flat)."""
    proximity_radius: float = 0.03
    """Distances below this (metres) cost nothing in the proximity term."""
    path_length: float = 0.0005
    """SE(3) path-length penalty: Σ_steps ‖Δt‖ + rotation_length·‖Δθ‖ (metres)."""
    rotation_length: float = 0.1
    """Metres of path charged per radian of TCP rotation in the path length."""
    reachability: float = 1.0
    """IK reachability residual (metres, as the IK callable reports it); 0 when no IK callable is given."""


@dataclass(frozen=True)
class MPPIConfig:
    """MPPI over spline-parameterised TCP trajectories (A.9.1 values as defaults)."""

    num_knots: int = 4
    """Spline control points after the fixed zero at t = 0 (A.9.1: n_knots = 4)."""
    degree: int = 3
    """B-spline degree (A.9.1: cubic)."""
    sigma_max: float = 0.5
    """Noise standard deviation at the first iteration, normalised action units."""
    sigma_min: float = 0.05
    """Noise standard deviation at the last iteration, normalised action units."""
    schedule: str = "geometric"
    """How σ goes from sigma_max to sigma_min over the iterations: 'geometric' or 'linear'."""
    num_samples: int = 256
    """Samples per iteration (A.9.1: 256); the current nominal is always one of them."""
    beta: float = 0.05
    """Temperature of the importance weights exp(−Ĵ/β) over range-normalised costs Ĵ ∈ [0, 1]."""
    ema: float = 0.9
    """Nominal update: nominal ← ema · Σ ω_k u_k + (1 − ema) · nominal (weight of the new weighted mean)."""
    iterations: int = 20
    """Refinement iterations (A.9.1: 20)."""
    replan_iterations: int | None = None
    """Iterations of each warm-started replan (None = `iterations`); fewer continue the noise schedule from
    where a full plan would be at that point (σ_max of the replan = σ(iterations − replan_iterations))."""
    horizon: int = 30
    """Planned steps of 0.1 s (A.9.1: 30), rolled out in windows of the dynamics model's H."""
    window: int = 10
    """Steps per dynamics window (the world model's H = 10)."""
    batch_size: int = 16
    """Candidates per dynamics call (K); 16 is the fastest per candidate for the tiny model on a CPU
    (benchmarks/plan.py: 6.5 candidates/s at K = 16, 4.8 at K = 64, 2.6 at K = 256)."""
    translation_unit: float = 0.15
    """Metres of TCP translation per normalised action unit (0.10 left push_book 2.9 cm short with the
    oracle; 0.15 reaches it)."""
    rotation_unit: float = 0.30
    """Radians of TCP rotation per normalised action unit."""
    openness_unit: float = 1.0
    """Gripper openness per normalised action unit (used only when plan_gripper is on)."""
    plan_gripper: bool = False
    """Sample the gripper openness too (off: held at the task's openness, as the paper does)."""
    rotate: bool = True
    """Sample TCP rotations (off: translation-only plans, the orientation is held)."""
    ik_stride: int = 3
    """The IK reachability residual is computed on every n-th planned frame (and the last): it only has to
    flag unreachable paths, and a third of the frames costs a third of the IK time."""
    seed: int = 0
    """Seed of the planner's torch.Generator."""
    weights: CostWeights = dataclasses.field(default_factory=CostWeights)
    """Cost weights (A.9.2)."""

    def __post_init__(self) -> None:
        positive = ("num_knots", "num_samples", "iterations", "horizon", "window", "batch_size", "ik_stride")
        for name in positive:
            if int(getattr(self, name)) < 1:
                raise ValueError(f"mppi.{name}: must be >= 1, got {getattr(self, name)}")
        if self.replan_iterations is not None and not 1 <= self.replan_iterations <= self.iterations:
            raise ValueError(f"mppi.replan_iterations: must lie in [1, iterations = {self.iterations}] or be None, "
                             f"got {self.replan_iterations}")  # fmt: skip
        if not 1 <= self.degree <= self.num_knots:
            raise ValueError(f"mppi.degree: must lie in [1, num_knots = {self.num_knots}], got {self.degree}")
        if not 0 < self.sigma_min <= self.sigma_max:
            raise ValueError(f"mppi.sigma_min/sigma_max: need 0 < sigma_min <= sigma_max, got "
                             f"{self.sigma_min}, {self.sigma_max}")  # fmt: skip
        if self.schedule not in ("geometric", "linear"):
            raise ValueError(f"mppi.schedule: expected 'geometric' or 'linear', got {self.schedule!r}")
        if self.beta <= 0:
            raise ValueError(f"mppi.beta: must be positive, got {self.beta}")
        if not 0 < self.ema <= 1:
            raise ValueError(f"mppi.ema: must lie in (0, 1], got {self.ema}")
        for name in ("translation_unit", "rotation_unit", "openness_unit"):
            if getattr(self, name) <= 0:
                raise ValueError(f"mppi.{name}: must be positive, got {getattr(self, name)}")

    def sigma(self, iteration: int) -> float:
        """Noise scale of iteration `iteration` (0-based) in normalised action units."""
        if self.iterations == 1:
            return self.sigma_max
        s = iteration / (self.iterations - 1)
        if self.schedule == "linear":
            return self.sigma_max + s * (self.sigma_min - self.sigma_max)
        return self.sigma_max * (self.sigma_min / self.sigma_max) ** s

    def for_replan(self) -> MPPIConfig:
        """The config of a warm-started replan (see replan_iterations)."""
        r = self.replan_iterations
        if r is None or r == self.iterations:
            return self
        return dataclasses.replace(self, iterations=r, sigma_max=self.sigma(self.iterations - r),
                                   replan_iterations=None)  # fmt: skip

    @property
    def action_dims(self) -> int:
        """Entries per control point: 3 translation + 3 rotation (+ 1 openness when planned)."""
        return 6 + int(self.plan_gripper)


PAPER = MPPIConfig()
"""A.9.1 as written: 256 samples x 20 iterations, 30 steps in windows of 10."""
CPU = dataclasses.replace(PAPER, num_samples=32, iterations=8)
"""Reduced CPU profile used by `plan bench` by default: 32 samples x 8 iterations (~4 % of the paper's
dynamics calls), same horizon, knots and noise range."""
BENCH = dataclasses.replace(PAPER, num_samples=16, iterations=4, replan_iterations=2)
"""The benchmark's profile: 16 samples x 4 iterations, warm-started replans of 2 iterations."""
QUICK = dataclasses.replace(PAPER, num_samples=8, iterations=2, batch_size=8)
"""`plan bench --quick` (a smoke test of the whole loop): 8 samples x 2 iterations."""
PROFILES: dict[str, MPPIConfig] = {"paper": PAPER, "cpu": CPU, "bench": BENCH, "quick": QUICK}


def mppi_profile(name: str) -> MPPIConfig:
    """The named MPPI profile ('paper', 'cpu', 'bench' or 'quick')."""
    if name not in PROFILES:
        raise ValueError(f"profile: expected one of {list(PROFILES)}, got {name!r}")
    return PROFILES[name]
