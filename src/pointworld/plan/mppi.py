"""MPPI over spline-parameterised TCP trajectories (supplementary A.9.1), with warm-started replanning.

One plan (plan_mppi):
    nominal u ← 0 (num_knots, D) control points in normalised action units (or a warm start)
    for i in 0..iterations-1:
        σ_i from the schedule (σ_max → σ_min);  S samples u_k = u + σ_i ε_k (u_0 = u itself)
        candidates = splines(u_k) around the current TCP pose;  positions = dynamics(scene, candidates)
        J_k = Σ w · cost terms;  Ĵ = (J − min J) / (max J − min J);  ω ∝ exp(−Ĵ / β)
        u ← ema · Σ ω_k u_k + (1 − ema) · u
    the plan is the best of (every sample seen, the final nominal) by total cost.

The dynamics is any callable (scene, candidates) -> (K, L, N, 3) (pointworld.plan.dynamics); samples go
to it in batches of cfg.batch_size. Time is split into dynamics time and planner overhead (splines,
candidate poses, IK residuals, costs, weighting) and logged per iteration.

Replanning (run_episode with replan_every < horizon): execute the first steps, observe the task points
again, shift the nominal by the executed steps (refit by least squares on the spline basis) and replan
over the remaining steps (a shrinking horizon: every plan aims at the episode's last step, where success
is judged), with cfg.replan_iterations iterations.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from pointworld.plan.candidates import Candidates
from pointworld.plan.config import MPPIConfig
from pointworld.plan.costs import CostBreakdown, Reachability, TaskPoints, evaluate_costs
from pointworld.plan.dynamics import Dynamics
from pointworld.plan.splines import SplineBasis, offsets_to_candidates, sample_controls
from pointworld.types import SceneState


@dataclass
class PlanResult:
    """One MPPI plan.

    plan: the chosen trajectory as Candidates with K = 1 (frames 0..L); controls: (num_knots, D) its spline
    control points; nominal: (num_knots, D) the final nominal (what a warm start continues from);
    predicted: (L, N, 3) the dynamics' positions of the scene points under the plan; costs: its cost terms
    and total; log: one dict per iteration; timings: seconds in dynamics, planner overhead, total;
    dynamics_calls: calls of the dynamics' window function (model calls), when it counts them.
    """

    plan: Candidates
    controls: torch.Tensor
    nominal: torch.Tensor
    predicted: np.ndarray
    costs: dict[str, float]
    log: list[dict[str, Any]] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    dynamics_calls: int = 0
    candidates_evaluated: int = 0


def importance_weights(total: np.ndarray, beta: float) -> np.ndarray:
    """(K,) costs -> (K,) weights ∝ exp(−Ĵ/β), Ĵ = (J − min J) / (max J − min J) (see pointworld.plan.config)."""
    span = float(total.max() - total.min())
    normalised = (total - total.min()) / (span + 1e-12)
    w = np.exp(-normalised / beta)
    return w / w.sum()


def _count(dynamics: Dynamics) -> int:
    return int(getattr(dynamics, "calls", 0))


class _Evaluator:
    """Runs candidates through the IK residual (all at once: its cost is mostly per call), the dynamics (in
    batches of cfg.batch_size) and the costs, timing the dynamics apart from the planner's own work."""

    def __init__(self, scene: SceneState, dynamics: Dynamics, task: TaskPoints, cfg: MPPIConfig,
                 reachability: Reachability | None) -> None:  # fmt: skip
        self.scene, self.dynamics, self.task, self.cfg, self.reachability = scene, dynamics, task, cfg, reachability
        self.dynamics_s = 0.0
        self.planner_s = 0.0
        self.evaluated = 0

    def residuals(self, candidates: Candidates) -> np.ndarray | None:
        """(K,) IK residuals on every cfg.ik_stride-th frame after frame 0 (frame 0 is the current pose)."""
        if self.reachability is None:
            return None
        poses = candidates.poses[:, :: self.cfg.ik_stride]
        if (candidates.num_steps % self.cfg.ik_stride) != 0:
            poses = np.concatenate([poses, candidates.poses[:, -1:]], axis=1)  # always check the last frame
        return np.asarray(self.reachability(poses), dtype=np.float64)

    def __call__(self, candidates: Candidates):
        """Yield (slice, positions (k, L, N, 3), CostBreakdown) for consecutive batches of the candidates."""
        tic = time.perf_counter()
        residual = self.residuals(candidates)
        self.planner_s += time.perf_counter() - tic
        for s in range(0, candidates.num_candidates, self.cfg.batch_size):
            part = slice(s, s + self.cfg.batch_size)
            batch = candidates.select(part)
            tic = time.perf_counter()
            positions = self.dynamics(self.scene, batch)  # (k, L, N, 3)
            self.dynamics_s += time.perf_counter() - tic
            tic = time.perf_counter()
            reach = None if residual is None else (lambda _poses, r=residual[part]: r)
            costs = evaluate_costs(positions, batch, self.task, self.cfg.weights, reach)
            self.planner_s += time.perf_counter() - tic
            self.evaluated += batch.num_candidates
            yield part, positions, costs


def plan_mppi(
    scene: SceneState,
    start_pose: np.ndarray,
    start_openness: float,
    dynamics: Dynamics,
    task: TaskPoints,
    cfg: MPPIConfig,
    reachability: Reachability | None = None,
    nominal: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
) -> PlanResult:
    """Plan cfg.horizon steps from the TCP pose start_pose (4, 4) with openness start_openness.

    scene: the N captured points the dynamics rolls forward; task: task point indices/targets/start
    positions; reachability: an IK residual callable poses (K, L+1, 4, 4) -> (K,); nominal: (num_knots, D)
    warm start (default zeros); generator: the noise source (default: torch.Generator seeded cfg.seed).
    """
    tic_all = time.perf_counter()
    gen = generator if generator is not None else torch.Generator().manual_seed(cfg.seed)
    basis = SplineBasis.for_config(cfg)
    D = cfg.action_dims
    u = torch.zeros(cfg.num_knots, D, dtype=torch.float64) if nominal is None else nominal.to(torch.float64).clone()
    if tuple(u.shape) != (cfg.num_knots, D):
        raise ValueError(f"nominal: expected ({cfg.num_knots}, {D}) control points, got {tuple(u.shape)}")
    mask = torch.ones(D, dtype=torch.float64)
    if not cfg.rotate:
        mask[3:6] = 0.0  # no rotation noise: orientation held
    evaluate = _Evaluator(scene, dynamics, task, cfg, reachability)
    calls0 = _count(dynamics)
    best: tuple[float, torch.Tensor, np.ndarray, dict[str, float]] | None = None
    log = []

    def consider(controls: torch.Tensor, positions: np.ndarray, costs: CostBreakdown, k: int) -> None:
        nonlocal best
        if best is None or costs.total[k] < best[0]:
            best = (float(costs.total[k]), controls[k].clone(), positions[k].copy(), costs.row(k))

    for it in range(cfg.iterations):
        d0, p0 = evaluate.dynamics_s, evaluate.planner_s
        tic = time.perf_counter()
        sigma = cfg.sigma(it)
        controls = u[None] + (sample_controls(u, sigma, cfg.num_samples, gen) - u[None]) * mask  # (S, n, D)
        cands = offsets_to_candidates(basis.offsets(controls), start_pose, start_openness, cfg)
        evaluate.planner_s += time.perf_counter() - tic
        totals, rows = [], []
        for part, positions, costs in evaluate(cands):
            consider(controls[part], positions, costs, int(np.argmin(costs.total)))
            totals.append(costs.total)
            rows.append(costs.terms)
        tic = time.perf_counter()
        total = np.concatenate(totals)
        w = torch.as_tensor(importance_weights(total, cfg.beta))
        u = cfg.ema * torch.einsum("s,snd->nd", w, controls) + (1.0 - cfg.ema) * u
        terms = {n: np.concatenate([r[n] for r in rows]) for n in rows[0]}
        evaluate.planner_s += time.perf_counter() - tic
        best_k = int(np.argmin(total))
        log.append({
            "iteration": it,
            "sigma": sigma,
            "cost_min": float(total.min()),
            "cost_mean": float(total.mean()),
            "cost_nominal": float(total[0]),
            "terms_best": {n: float(v[best_k]) for n, v in terms.items()},
            "effective_samples": float(1.0 / (w**2).sum()),
            "dynamics_s": evaluate.dynamics_s - d0,
            "planner_s": evaluate.planner_s - p0,
        })  # fmt: skip

    # the final nominal is one more candidate (it has not been scored yet)
    tic = time.perf_counter()
    final = offsets_to_candidates(basis.offsets(u[None]), start_pose, start_openness, cfg)
    evaluate.planner_s += time.perf_counter() - tic
    for _, positions, costs in evaluate(final):
        consider(u[None], positions, costs, 0)
    assert best is not None
    _, controls_best, predicted, cost_row = best
    plan = offsets_to_candidates(basis.offsets(controls_best[None]), start_pose, start_openness, cfg)
    total_s = time.perf_counter() - tic_all
    return PlanResult(
        plan=plan,
        controls=controls_best,
        nominal=u,
        predicted=predicted,
        costs=cost_row,
        log=log,
        timings={"dynamics_s": evaluate.dynamics_s, "planner_s": evaluate.planner_s, "total_s": total_s},
        dynamics_calls=_count(dynamics) - calls0,
        candidates_evaluated=evaluate.evaluated,
    )


def shift_nominal(nominal: torch.Tensor, steps: int, cfg: MPPIConfig) -> torch.Tensor:
    """The warm start after executing `steps` of a plan of cfg.horizon steps: the nominal's offsets from frame
    `steps` to the end, re-based so that frame `steps` is the new zero, refit (least squares) to the control
    points of a plan over the remaining cfg.horizon − steps steps (a shrinking horizon, so every replan aims
    at the same final step as the first plan).

    Rotation offsets are re-based by subtracting rotation vectors (exact for rotations about one axis, a
    first-order approximation otherwise; the warm start only seeds the next plan)."""
    if not 0 < steps < cfg.horizon:
        raise ValueError(f"steps: must lie in [1, horizon - 1 = {cfg.horizon - 1}], got {steps}")
    off = SplineBasis.for_config(cfg).offsets(nominal[None].to(torch.float64))[0]  # (L + 1, D)
    tail = off[steps:] - off[steps]  # (L - steps + 1, D)
    remaining = SplineBasis.for_config(dataclasses.replace(cfg, horizon=cfg.horizon - steps))
    return remaining.fit(tail[None])[0]


# ------------------------------------------------------------------------------------------------
# episodes: plan, execute, (observe, replan)


@dataclass
class EpisodeResult:
    """What run_episode did: plans (one per (re)plan), executed TCP poses (L, 4, 4), execution reports,
    planning timings summed, and the dynamics calls summed."""

    plans: list[PlanResult]
    executed: list[dict]
    planning_s: float
    dynamics_calls: int


def run_episode(
    env,
    scene: SceneState,
    task: TaskPoints,
    dynamics: Dynamics,
    cfg: MPPIConfig,
    openness: float | None = None,
    reachability: Callable[[Any], Reachability | None] | None = None,
    replan_every: int | None = None,
    observe: Callable[[Any], tuple[SceneState, TaskPoints]] | None = None,
    progress: Callable[[str], None] | None = None,
) -> EpisodeResult:
    """Plan on `scene` and execute in `env` (anything with tcp_pose(), openness(), execute(poses, openness)).

    Open loop (replan_every None or >= horizon): one plan of cfg.horizon steps, all executed. Replanning:
    execute the first `replan_every` steps, call observe(env) -> (scene, task points) for the new state, and
    replan from the shifted nominal over the remaining steps (cfg.for_replan(): cfg.replan_iterations
    iterations), until cfg.horizon steps have been executed in total. reachability(env)
    gives the IK residual callable for the env's current joints (None: no reachability term). Each plan is
    seeded cfg.seed + its index, so episodes repeat exactly.
    """
    step = cfg.horizon if replan_every is None or replan_every >= cfg.horizon else int(replan_every)
    if step < 1:
        raise ValueError(f"replan_every: must be >= 1, got {replan_every}")
    if step < cfg.horizon and observe is None:
        raise ValueError("observe: replanning needs a function that observes the scene after each execution")
    plans, executed = [], []
    nominal = None
    done = 0
    plan_cfg = cfg
    while done < cfg.horizon:
        start_pose = env.tcp_pose()
        grip = env.openness() if openness is None else float(openness)
        ik = reachability(env) if reachability is not None else None
        gen = torch.Generator().manual_seed(cfg.seed + len(plans))
        result = plan_mppi(scene, start_pose, grip, dynamics, task, plan_cfg, ik, nominal, gen)
        plans.append(result)
        n = min(step, plan_cfg.horizon)
        executed.append(env.execute(result.plan.poses[0, 1 : n + 1], result.plan.openness[0, 1 : n + 1]))
        done += n
        if progress is not None:
            progress(f"plan {len(plans)}: cost {result.costs['total']:.5f}, {done}/{cfg.horizon} steps executed")
        if done < cfg.horizon:
            nominal = shift_nominal(result.controls, n, plan_cfg)
            # shrinking horizon: the replan ends where the episode ends
            plan_cfg = dataclasses.replace(cfg.for_replan(), horizon=cfg.horizon - done)
            scene, task = observe(env)
    return EpisodeResult(
        plans=plans,
        executed=executed,
        planning_s=sum(p.timings["total_s"] for p in plans),
        dynamics_calls=sum(p.dynamics_calls for p in plans),
    )
