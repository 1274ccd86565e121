"""The PointWorld training objective: movement-weighted Huber with heteroscedastic aleatoric uncertainty.

For clip b, step k and scene point i (supplementary A.7, walkthrough chapter 6):

    δ_{k,i}  = ‖P_{k,i} − x_{0,i}‖                         GT displacement from the t = 0 position
    m_{k,i}  = σ(κ (δ_{k,i} − τ)) · v_{k,i}                 soft "is moving", zero where unsupervised
    w_{k,i}  = m_{k,i} / Σ_{k,i ∈ b} m                      normalised over the clip's points and steps
    ρ_{k,i}  = Σ_xyz huber_δ((P̂ − P) / scale)              Huber on normalised 3D residuals
    L_b      = Σ_{k,i ∈ b} w_{k,i} ρ_{k,i} e^{−s_{k,i}} + w_{k,i} s_{k,i}
    L        = (1 / B) Σ_b L_b

Choices, each a LossConfig field:
- δ_{k,i} is the displacement from x_0 ("ground-truth displacement norm of point i at step k"); the
  walkthrough's snippet uses the step-to-step difference instead, but the text defines displacement, and
  the model itself predicts displacements from x_0.
- residuals are divided by a fixed `residual_scale` in metres (1 cm), so Table 3's δ = 5.0 means the Huber
  is quadratic up to 5 cm of error and linear beyond.
- the regulariser is w·s (A.7), not the walkthrough's ½s; the supplementary wins.
- v_{k,i} = visibility ∧ depth-valid on real clips; on simulation clips every depth-valid point is supervised
  (A.7), unless `sim_supervise_all` is off.
- on simulation clips s is replaced by one detached batch-wise constant: the log of the mean predicted
  variance e^s over the batch's supervised real points (all processes together under DDP), or
  `sim_log_var` when the batch has no real supervision.
- beyond the paper, two optional auxiliary BCE terms train the shipped model's gates (ModelConfig.robot_follow_gate
  and motion_gate): `gate_weight` x gate_loss and `motion_weight` x motion_gate_loss; both weights default to 0.
"""

from __future__ import annotations

import torch
import torch.distributed as dist
import torch.nn.functional as F

from pointworld.config import LossConfig
from pointworld.types import PackedBatch


def supervision_mask(batch: PackedBatch, cfg: LossConfig) -> torch.Tensor:
    """(H, sum N) bool: which ground-truth positions are supervised (visible ∧ depth-valid; A.7)."""
    if batch.future_positions is None or batch.visibility is None:
        raise ValueError("batch.future_positions: training needs ground truth and visibility")
    depth_ok = batch.scene_depth_valid[None, :]  # (1, sum N)
    mask = batch.visibility & depth_ok
    if cfg.sim_supervise_all:
        point_is_sim = batch.is_sim[batch.scene_batch_index()]  # (sum N,)
        mask = torch.where(point_is_sim[None, :], depth_ok.expand_as(mask), mask)
    return mask


def movement_likelihood(batch: PackedBatch, cfg: LossConfig) -> torch.Tensor:
    """(H, sum N) m = σ(κ(‖P_k − x_0‖ − τ)) from the ground truth."""
    displacement = (batch.future_positions - batch.scene_points[None]).norm(dim=-1)  # (H, sum N)
    return torch.sigmoid(cfg.move_kappa * (displacement - cfg.move_tau))


def per_clip_normalised(values: torch.Tensor, batch: PackedBatch) -> torch.Tensor:
    """(H, sum N) non-negative values divided by their clip's total over points and steps (zero in a clip whose
    total is zero), so every clip with any weight sums to 1."""
    clip = batch.scene_batch_index()
    per_clip = torch.zeros(batch.batch_size, dtype=values.dtype, device=values.device)
    denom = per_clip.index_add_(0, clip, values.sum(0))[clip]  # (sum N,) the clip's total, broadcast over steps
    return torch.where(denom > 0, values / denom.clamp_min(1e-12), torch.zeros_like(values))


def movement_weights(batch: PackedBatch, cfg: LossConfig) -> torch.Tensor:
    """(H, sum N) weights w, zero where unsupervised, summing to 1 over each clip with any supervision."""
    return per_clip_normalised(movement_likelihood(batch, cfg) * supervision_mask(batch, cfg), batch)


def sim_log_variance(
    log_variance: torch.Tensor, real_mask: torch.Tensor, cfg: LossConfig, group: object | None = None
) -> torch.Tensor:
    """Scalar detached constant log-variance for simulation clips.

    log_variance: (H, sum N) clamped predictions; real_mask: (H, sum N) supervised points of real clips.
    Returns log(mean e^s over real_mask), summed over all processes of `group` when torch.distributed is
    initialised (so the constant is the global batch's), or cfg.sim_log_var when there is no real point.
    """
    s = log_variance.detach().float()
    stats = torch.stack([(s.exp() * real_mask).sum(), real_mask.sum().to(s.dtype)])
    if dist.is_available() and dist.is_initialized():
        dist.all_reduce(stats, group=group)
    fixed = torch.tensor(cfg.sim_log_var, dtype=s.dtype, device=s.device)
    return torch.where(stats[1] > 0, (stats[0] / stats[1].clamp_min(1)).clamp_min(1e-30).log(), fixed)


def gate_targets(follow: torch.Tensor, batch: PackedBatch, cfg: LossConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """What the robot-follow gate should be, from the ground truth: (target (H, N) in [0, 1], eligible (H, N)).

    follow: (H, sum N, 3) the motion of each point's nearest robot point. The target is the share of that
    motion the true displacement follows, c = clamp(<P_k - x_0, f> / |f|^2, 0, 1): 1 for a carried point, 0 for
    one that stays while the robot moves. Eligible: supervised point-steps whose robot point moved at least
    cfg.gate_min_motion (elsewhere the gate multiplies nothing and has nothing to learn).
    """
    f = follow.float()
    f2 = (f * f).sum(-1)  # (H, N)
    share = ((batch.future_positions - batch.scene_points[None]).float() * f).sum(-1) / f2.clamp_min(1e-12)
    eligible = supervision_mask(batch, cfg) & (f2 >= cfg.gate_min_motion**2)
    return share.clamp(0.0, 1.0), eligible


def _balanced(positive: torch.Tensor, negative: torch.Tensor, batch: PackedBatch) -> torch.Tensor:
    """(H, sum N) weights from two non-negative (H, sum N) class weightings: each class sums to 1 per clip, and
    normalising their sum again halves both where a clip has both classes (all weight to one class otherwise)."""
    return per_clip_normalised(per_clip_normalised(positive, batch) + per_clip_normalised(negative, batch), batch)


def gate_loss(logit: torch.Tensor, follow: torch.Tensor, batch: PackedBatch, cfg: LossConfig) -> torch.Tensor:
    """Auxiliary gate loss: Σ_clips Σ_{k,i} w BCE(σ(logit), c) / B, with c, eligibility from gate_targets.

    logit: (H, sum N) gate logits (the gate is σ(logit)); w is the movement likelihood m restricted to eligible
    point-steps and normalised to sum 1 per clip, so moving points dominate as in the main loss, while the many
    still points near a moving robot (m ~ 0.27) teach the gate to stay shut. With cfg.gate_balanced the weights
    m c and m (1 - c) are normalised per clip apart and halved, as the motion gate's two classes are.
    """
    target, eligible = gate_targets(follow, batch, cfg)
    m = movement_likelihood(batch, cfg) * eligible
    if cfg.gate_balanced:
        w = _balanced(m * target, m * (1 - target), batch)
    else:
        w = per_clip_normalised(m, batch)
    bce = F.binary_cross_entropy_with_logits(logit.float(), target, reduction="none")
    return (w * bce).sum() / batch.batch_size


def motion_gate_loss(logit: torch.Tensor, batch: PackedBatch, cfg: LossConfig) -> torch.Tensor:
    """Auxiliary motion-gate loss: class-balanced BCE of σ(logit) against 'has moved by step k'.

    logit: (H, sum N). Target: ‖P_k − x_0‖ > cfg.motion_threshold, over supervised point-steps. Per clip the
    moving and the still point-steps each carry half the weight (all of it when the other class is empty), so the
    few movers are not outvoted by the still majority: closing the gate on a mover costs its whole displacement.
    Returns Σ_clips Σ w BCE / B.
    """
    mask = supervision_mask(batch, cfg).float()  # (H, sum N)
    moving = ((batch.future_positions - batch.scene_points[None]).norm(dim=-1) > cfg.motion_threshold).float()
    weights = _balanced(moving * mask, (1 - moving) * mask, batch)
    bce = F.binary_cross_entropy_with_logits(logit.float(), moving, reduction="none")
    return (weights * bce).sum() / batch.batch_size


def pointworld_loss(
    positions: torch.Tensor,
    log_variance: torch.Tensor,
    batch: PackedBatch,
    cfg: LossConfig,
    group: object | None = None,
    gate_aux: dict[str, torch.Tensor] | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """The training loss of a batch.

    positions: (H, sum N, 3) predicted positions P̂; log_variance: (H, sum N) predicted s;
    batch: PackedBatch with future_positions (H, sum N, 3) and visibility (H, sum N).
    Returns (scalar loss, parts) where parts holds floats: loss, huber (Σ w ρ, mean over clips),
    log_var (mean s over supervised real points, nan if none), sim_log_var (the constant used),
    supervised (fraction of supervised point-steps), and gate / motion (the auxiliary losses) when they are on.
    gate_aux: the forward's gate outputs (PointWorldModel.gate_aux: 'follow_logit' (H, sum N), 'follow'
    (H, sum N, 3), 'motion_logit' (H, sum N)); the loss adds cfg.gate_weight x gate_loss and cfg.motion_weight x
    motion_gate_loss where those weights are positive.
    """
    gt = batch.future_positions
    if positions.shape != gt.shape:
        raise ValueError(f"positions: expected shape {tuple(gt.shape)}, got {tuple(positions.shape)}")
    if log_variance.shape != gt.shape[:2]:
        raise ValueError(f"log_variance: expected shape {tuple(gt.shape[:2])}, got {tuple(log_variance.shape)}")
    positions, log_variance = positions.float(), log_variance.float()

    mask = supervision_mask(batch, cfg)
    weights = movement_weights(batch, cfg)  # (H, sum N)
    point_is_sim = batch.is_sim[batch.scene_batch_index()][None, :].expand_as(mask)  # (H, sum N)

    s = log_variance.clamp(cfg.log_var_min, cfg.log_var_max)
    s_sim = sim_log_variance(s, mask & ~point_is_sim, cfg, group)
    s = torch.where(point_is_sim, s_sim.to(s.dtype), s)

    scale = cfg.residual_scale
    rho = F.huber_loss(positions / scale, gt.float() / scale, reduction="none", delta=cfg.huber_delta).sum(-1)
    terms = weights * (rho * torch.exp(-s) + s)  # (H, sum N)
    loss = terms.sum() / batch.batch_size

    aux_parts = {}
    aux = gate_aux or {}
    if cfg.gate_weight > 0:
        if "follow_logit" not in aux:
            raise ValueError("loss.gate_weight: the model has no robot-follow gate output (train with "
                             "--robot-follow-gate, or set the gate loss weight to 0)")
        aux_parts["gate"] = gate_loss(aux["follow_logit"], aux["follow"], batch, cfg)
        loss = loss + cfg.gate_weight * aux_parts["gate"]
    if cfg.motion_weight > 0:
        if "motion_logit" not in aux:
            raise ValueError("loss.motion_weight: the model has no motion gate (train with --motion-gate, or set "
                             "the motion loss weight to 0)")
        aux_parts["motion"] = motion_gate_loss(aux["motion_logit"], batch, cfg)
        loss = loss + cfg.motion_weight * aux_parts["motion"]

    real_mask = mask & ~point_is_sim
    with torch.no_grad():
        parts = {
            "loss": float(loss.detach()),
            "huber": float((weights * rho).sum() / batch.batch_size),
            "log_var": float(s[real_mask].mean()) if real_mask.any() else float("nan"),
            "sim_log_var": float(s_sim),
            "supervised": float(mask.float().mean()),
        }
        parts.update({k: float(v.detach()) for k, v in aux_parts.items()})
    return loss, parts
