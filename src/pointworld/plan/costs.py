"""The A.9.2 planning costs, per candidate, each term kept separately.

    task          mean over task points of ½‖p_L,i − g_i‖² at the final step L (m²)
    task_all      the same averaged over every step 1..L (m²; weight 0 by default: the paper scores the end)
    proximity     min over frames of ½·max(0, d_t − r)² with d_t the TCP's distance to the nearest task point
                  at planning time (m²): a mild pull toward the object, whatever the contact pattern
    path_length   Σ_t ‖t_{t+1} − t_t‖ + ℓ_rot·∠(R_tᵀ R_{t+1}) over the TCP path (metres)
    reachability  an IK residual per candidate (metres) from a callable poses (K, L+1, 4, 4) -> (K,)

The total is Σ weight · term with CostWeights (pointworld.plan.config).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pointworld.plan.candidates import Candidates
from pointworld.plan.config import CostWeights

Reachability = Callable[[np.ndarray], np.ndarray]
"""poses (K, F, 4, 4) T_world_tcp, frame 0 the current pose, then the planned frames (all L, or every n-th:
MPPIConfig.ik_stride) -> (K,) IK residual, metres (0 = every pose reachable)."""

TERMS: tuple[str, ...] = ("task", "task_all", "proximity", "path_length", "reachability")


@dataclass(frozen=True)
class TaskPoints:
    """What the costs need from a task: indices (M,) of the task points in the scene, their targets (M, 3)
    and their positions at planning time start (M, 3)."""

    indices: np.ndarray
    targets: np.ndarray
    start: np.ndarray


@dataclass(frozen=True)
class CostBreakdown:
    """Per-candidate costs: terms[name] (K,) float64 unweighted, total (K,) weighted sum."""

    terms: dict[str, np.ndarray]
    total: np.ndarray

    def row(self, k: int) -> dict[str, float]:
        """Candidate k's terms and total as plain floats (for reports)."""
        return {**{n: float(v[k]) for n, v in self.terms.items()}, "total": float(self.total[k])}


def task_cost(positions: np.ndarray, task: TaskPoints) -> tuple[np.ndarray, np.ndarray]:
    """positions (K, L, N, 3) -> (final-step cost (K,), all-step cost (K,)), both mean ½‖p − g‖²."""
    p = positions[:, :, task.indices].astype(np.float64)  # (K, L, M, 3)
    per_step = 0.5 * ((p - task.targets[None, None]) ** 2).sum(-1).mean(-1)  # (K, L)
    return per_step[:, -1], per_step.mean(-1)


def proximity_cost(poses: np.ndarray, task: TaskPoints, radius: float) -> np.ndarray:
    """poses (K, L+1, 4, 4) -> (K,) min over frames of ½ max(0, d − radius)²."""
    tcp = poses[..., :3, 3]  # (K, T, 3)
    d = np.sqrt(((tcp[:, :, None] - task.start[None, None]) ** 2).sum(-1)).min(-1)  # (K, T) nearest task point
    return (0.5 * np.maximum(d - radius, 0.0) ** 2).min(-1)


def rotation_angles(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Angle (radians) of R_aᵀ R_b for rotations (..., 3, 3)."""
    cos = (np.einsum("...ji,...ji->...", R_a, R_b) - 1.0) / 2.0  # trace(R_aᵀ R_b) = Σ_ij R_a[j,i] R_b[j,i]
    return np.arccos(np.clip(cos, -1.0, 1.0))


def path_length_cost(poses: np.ndarray, rotation_length: float) -> np.ndarray:
    """poses (K, L+1, 4, 4) -> (K,) Σ_t ‖Δtranslation‖ + rotation_length · ∠ΔR (metres)."""
    step = np.linalg.norm(np.diff(poses[..., :3, 3], axis=1), axis=-1)  # (K, L)
    angle = rotation_angles(poses[:, :-1, :3, :3], poses[:, 1:, :3, :3])  # (K, L)
    return (step + rotation_length * angle).sum(-1)


def evaluate_costs(
    positions: np.ndarray,
    candidates: Candidates,
    task: TaskPoints,
    weights: CostWeights,
    reachability: Reachability | None = None,
) -> CostBreakdown:
    """All terms for K candidates: positions (K, L, N, 3) predicted at frames 1..L, candidates (K, L+1)."""
    K = candidates.num_candidates
    if positions.shape[0] != K or positions.ndim != 4:
        raise ValueError(f"positions: expected (K = {K}, L, N, 3), got {positions.shape}")
    final, all_steps = task_cost(positions, task)
    terms = {
        "task": final,
        "task_all": all_steps,
        "proximity": proximity_cost(candidates.poses, task, weights.proximity_radius),
        "path_length": path_length_cost(candidates.poses, weights.rotation_length),
        "reachability": np.zeros(K) if reachability is None else np.asarray(reachability(candidates.poses), float),
    }
    if terms["reachability"].shape != (K,):
        raise ValueError(f"reachability: the IK callable must return (K = {K},), got {terms['reachability'].shape}")
    total = (
        weights.task * terms["task"]
        + weights.task_all * terms["task_all"]
        + weights.proximity * terms["proximity"]
        + weights.path_length * terms["path_length"]
        + weights.reachability * terms["reachability"]
    )
    return CostBreakdown(terms=terms, total=total)
