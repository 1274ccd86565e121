"""The PointWorld predictor: one PTv3 pass over scene + robot points, a per-point head for H steps.

Scene points (Table 2 features, optionally fused with frozen 2D-encoder features as in A.7) and the
robot points of all T = H + 1 steps form ONE cloud per clip; each robot point of each step is its own
point at its own position (or, with ModelConfig.robot_token_cell, the robot points of one step sharing a
cell are one point, their mean: model.robot_tokens). The backbone's grid coordinates are the positions
divided by the grid size (1.5 cm), relative to each clip's minimum corner. A shared MLP head on every scene
point emits H displacements (3 each) and H log-variances; predicted positions are x0 + displacement.

Inputs are normalised by per-channel dataset statistics held in buffers (so they travel with the
weights in the checkpoint); `fit_normalization` estimates them from batches.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import torch
from torch import nn

from pointworld.config import ModelConfig
from pointworld.data.features import (
    ROBOT_FEATURE_DIM,
    SCENE_FEATURE_DIM,
    robot_features,
    robot_follow_displacements,
    robot_queries,
    scene_features,
)
from pointworld.model.encoders import ENCODER_DIMS
from pointworld.model.ptv3 import PointTransformerV3, full_resolution_level
from pointworld.model.robot_tokens import pool_robot_tokens
from pointworld.types import PackedBatch


def _features(batch: PackedBatch, follow: bool | torch.Tensor = False) -> tuple[torch.Tensor, torch.Tensor]:
    """Table 2 features: (sum N, 9 + 2T [+ 3H with `follow`]) scene, (T, sum R, 17) robot.

    follow: True (compute robot_follow_displacements), its (sum N, 3H) result already computed, or False."""
    if follow is True:  # the distances and the follow indices from the same nearest-robot-point search
        batch, nearest = robot_queries(batch)
        follow = robot_follow_displacements(batch, nearest)
    scene = scene_features(batch)
    if isinstance(follow, torch.Tensor):
        scene = torch.cat([scene, follow], dim=1)
    return scene, robot_features(batch)


GATE_INIT_BIAS = -6.0  # ModelConfig.robot_follow_gate starts nearly closed: sigmoid(-6) = 0.0025
# The gate logit is GATE_GAIN x the head's output: Adam moves a weight by ~lr per step whatever its gradient,
# so the gain lets a fine-tune of a few hundred steps open the gate from -6 to well above 0 where it should.
GATE_GAIN = 10.0
GATE_MLP_HIDDEN = 64  # ModelConfig.robot_follow_gate_inputs: hidden width of the gate's raw-feature MLP


def scene_input_dim(cfg: ModelConfig) -> int:
    """Width of the model's raw scene features: Table 2's 9 + 2T, plus 3H robot-follow channels if enabled."""
    return SCENE_FEATURE_DIM(cfg.horizon + 1) + (3 * cfg.horizon if cfg.robot_follow_features else 0)


def validate_batch(batch: PackedBatch, horizon: int) -> None:
    """Raise ValueError naming the field when a batch cannot go through the model."""
    T = horizon + 1
    n = batch.scene_points.shape[0]
    if batch.scene_points.ndim != 2 or batch.scene_points.shape[1] != 3:
        raise ValueError(f"scene_points: expected shape (sum N, 3), got {tuple(batch.scene_points.shape)}")
    if n == 0:
        raise ValueError("scene_points: no scene points in the batch")
    so, ro = batch.scene_offsets, batch.robot_offsets
    if so.ndim != 1 or so.numel() < 2 or int(so[0]) != 0 or int(so[-1]) != n:
        raise ValueError(f"scene_offsets: expected (B + 1,) from 0 to {n}, got {so.tolist()}")
    counts = so[1:] - so[:-1]
    if bool((counts <= 0).any()):
        empty = torch.nonzero(counts <= 0).flatten().tolist()
        raise ValueError(f"scene_offsets: clips {empty} have no scene points")
    if batch.robot_positions.ndim != 3 or batch.robot_positions.shape[2] != 3:
        raise ValueError(f"robot_positions: expected (T, sum R, 3), got {tuple(batch.robot_positions.shape)}")
    if batch.robot_positions.shape[0] != T:
        raise ValueError(
            f"robot_positions: expected T = horizon + 1 = {T} robot steps, got {batch.robot_positions.shape[0]}"
        )
    r = batch.robot_positions.shape[1]
    if ro.numel() != so.numel() or int(ro[0]) != 0 or int(ro[-1]) != r:
        raise ValueError(f"robot_offsets: expected (B + 1,) = {so.numel()} offsets from 0 to {r}, got {ro.tolist()}")
    if tuple(batch.robot_normals.shape) != tuple(batch.robot_positions.shape):
        raise ValueError(f"robot_normals: expected {tuple(batch.robot_positions.shape)}, got "
                         f"{tuple(batch.robot_normals.shape)}")  # fmt: skip
    if tuple(batch.robot_openness.shape) != (T, r):
        raise ValueError(f"robot_openness: expected ({T}, {r}), got {tuple(batch.robot_openness.shape)}")
    if tuple(batch.gripper_openness.shape) != (so.numel() - 1, T):
        raise ValueError(
            f"gripper_openness: expected ({so.numel() - 1}, {T}), got {tuple(batch.gripper_openness.shape)}"
        )
    for name, shape in (("robot_distance", (T, n)), ("robot_nearest", (n,))):  # precomputed by a data worker
        value = getattr(batch, name)
        if value is not None and tuple(value.shape) != shape:
            raise ValueError(f"{name}: expected {shape}, got {tuple(value.shape)}")
    for name in ("scene_points", "scene_colors", "scene_normals", "robot_positions", "robot_normals",
                 "robot_openness", "gripper_openness", "scene_features"):  # fmt: skip
        value = getattr(batch, name)
        if value is not None and not bool(torch.isfinite(value).all()):
            raise ValueError(f"{name}: contains NaN or inf values")


def _robot_clip_step(batch: PackedBatch) -> tuple[torch.Tensor, torch.Tensor]:
    """(T sum R,) clip index and step of every robot point of every step, flattened step-major."""
    T, r = batch.robot_positions.shape[:2]
    step = torch.arange(T, device=batch.robot_positions.device).repeat_interleave(r)
    return batch.robot_batch_index().repeat(T), step


def _clip_low(positions: torch.Tensor, clip: torch.Tensor, num_clips: int) -> torch.Tensor:
    """(B, 3) minimum corner of each clip's points: (M, 3) positions, (M,) clip index."""
    low = positions.new_full((num_clips, 3), float("inf"))
    return low.scatter_reduce(0, clip[:, None].expand(-1, 3), positions, "amin")


def _raw_feature_mlp(inputs: int, outputs: int) -> nn.Sequential:
    """inputs -> GATE_MLP_HIDDEN -> outputs MLP whose output layer starts at zero: added to a gate's logit, it
    leaves a warm-started gate where it was until it learns something."""
    mlp = nn.Sequential(nn.Linear(inputs, GATE_MLP_HIDDEN), nn.GELU(), nn.Linear(GATE_MLP_HIDDEN, outputs))
    nn.init.zeros_(mlp[2].weight)
    nn.init.zeros_(mlp[2].bias)
    return mlp


def _gate_logit(head: nn.Module, mlp: nn.Module | None, feat: torch.Tensor, scene_feat: torch.Tensor,
                dtype: torch.dtype) -> torch.Tensor:
    """(H, N) gate logits: GATE_GAIN x (head(backbone features) [+ mlp(normalised raw scene features)])."""
    logit = head(feat).to(dtype)  # (N, H)
    if mlp is not None:
        logit = logit + mlp(scene_feat).to(dtype)
    return GATE_GAIN * logit.T


class PointWorldModel(nn.Module):
    """forward(batch: PackedBatch) -> positions (H, sum N, 3), log_variance (H, sum N)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        if cfg.encoder not in ENCODER_DIMS:
            raise ValueError(f"encoder: expected one of {sorted(ENCODER_DIMS)}, got {cfg.encoder!r}")
        if cfg.horizon < 1:
            raise ValueError(f"horizon: expected >= 1, got {cfg.horizon}")
        self.cfg = cfg
        c0 = cfg.enc_channels[0]
        ds = scene_input_dim(cfg)
        self.register_buffer("scene_mean", torch.zeros(ds))
        self.register_buffer("scene_std", torch.ones(ds))
        self.register_buffer("robot_mean", torch.zeros(ROBOT_FEATURE_DIM))
        self.register_buffer("robot_std", torch.ones(ROBOT_FEATURE_DIM))
        self.register_buffer("displacement_scale", torch.ones(()))
        self.scene_embed = nn.Linear(ds, c0)
        self.scene_norm = nn.LayerNorm(c0)
        self.image_dim = ENCODER_DIMS[cfg.encoder]
        if self.image_dim:
            # A.7: LayerNorm on each projected stream, concatenate, one linear layer to the width.
            self.image_embed = nn.Linear(self.image_dim, c0)
            self.image_norm = nn.LayerNorm(c0)
            self.fuse = nn.Linear(2 * c0, c0)
        self.robot_embed = nn.Linear(ROBOT_FEATURE_DIM, c0)
        self.robot_norm = nn.LayerNorm(c0)
        self.backbone = PointTransformerV3(cfg)
        c = self.backbone.out_channels
        hidden = cfg.head_hidden or c
        self.head = nn.Sequential(nn.Linear(c, hidden), nn.GELU(), nn.Linear(hidden, 4 * cfg.horizon))
        if cfg.robot_follow_gate:
            # g = sigmoid(gate_head(feat)) per point and step; zero weights and a bias of -6 start it at 0.25 %,
            # so a warm-started model begins within 0.25 % of the nearest robot point's motion of its old output.
            self.gate_head = nn.Linear(c, cfg.horizon)
            nn.init.zeros_(self.gate_head.weight)
            nn.init.constant_(self.gate_head.bias, GATE_INIT_BIAS / GATE_GAIN)
        if cfg.robot_follow_mixture and not cfg.robot_follow_gate:
            raise ValueError("robot_follow_mixture: mixes by the follow gate, so it needs robot_follow_gate")
        if cfg.robot_follow_gate_inputs:
            if not cfg.robot_follow_gate:
                raise ValueError("robot_follow_gate_inputs: needs robot_follow_gate (it feeds that gate)")
            self.gate_mlp = _raw_feature_mlp(ds, cfg.horizon)
        if cfg.motion_gate:
            # m = sigmoid(logit) multiplies the head's displacement; a bias of +6 starts it open (99.75 %), so a
            # warm-started model begins within 0.25 % of its old output. Logits as the follow gate's.
            self.motion_head = nn.Linear(c, cfg.horizon)
            nn.init.zeros_(self.motion_head.weight)
            nn.init.constant_(self.motion_head.bias, -GATE_INIT_BIAS / GATE_GAIN)
            self.motion_mlp = _raw_feature_mlp(ds, cfg.horizon)
        # of the last training forward, for the auxiliary losses (train.loss): 'follow_logit' (H, N) and 'follow'
        # (H, N, 3) with robot_follow_gate, 'motion_logit' (H, N) with motion_gate
        self.gate_aux: dict[str, torch.Tensor] | None = None

    # ------------------------------------------------------------------------------------------
    def embed_scene(self, scene_feat: torch.Tensor, image_feat: torch.Tensor | None) -> torch.Tensor:
        """(sum N, Ds) normalised raw features (+ (sum N, D_img) 2D features) -> (sum N, C0) tokens."""
        x = self.scene_norm(self.scene_embed(scene_feat))
        if not self.image_dim:
            return x
        y = self.image_norm(self.image_embed(image_feat))
        return self.fuse(torch.cat([y, x], dim=1))

    def forward(self, batch: PackedBatch) -> tuple[torch.Tensor, torch.Tensor]:
        cfg = self.cfg
        H = cfg.horizon
        validate_batch(batch, H)
        image_feat = None
        if self.image_dim:
            image_feat = batch.scene_features
            if image_feat is None or tuple(image_feat.shape) != (batch.scene_points.shape[0], self.image_dim):
                got = None if image_feat is None else tuple(image_feat.shape)
                raise ValueError(
                    f"scene_features: encoder {cfg.encoder!r} needs (sum N, {self.image_dim}) 2D features, got "
                    f"{got}; fill them with pointworld.model.encoders.fill_scene_features"
                )
        follow = None
        if cfg.robot_follow_features or cfg.robot_follow_gate:
            batch, nearest = robot_queries(batch)  # d_t and step 0's nearest robot points from the same queries
            follow = robot_follow_displacements(batch, nearest)
        scene_feat, robot_feat = _features(batch, follow if cfg.robot_follow_features else False)
        n = batch.scene_points.shape[0]
        scene_feat = (scene_feat - self.scene_mean) / self.scene_std
        scene_tok = self.embed_scene(scene_feat, image_feat)
        robot_feat, robot_clip, robot_step = self.robot_tokens(batch, robot_feat)
        robot_tok = self.robot_norm(self.robot_embed((robot_feat - self.robot_mean) / self.robot_std))
        # the backbone's residual stream in the input's dtype (float32 also under bf16 autocast)
        tokens = torch.cat([scene_tok, robot_tok]).to(batch.scene_points.dtype)  # (N + P, C0)

        level = self.input_level(batch, robot_feat[:, :3], robot_clip, robot_step)
        feat = self.backbone(tokens, level, out_rows=n)  # scene points only (the first n rows)
        out = self.head(feat).to(batch.scene_points.dtype).view(n, H, 4)  # float32 outputs (and loss) under autocast
        displacement = out[..., :3].permute(1, 0, 2) * self.displacement_scale  # (H, N, 3)
        aux = {}
        if cfg.motion_gate:  # whether (and from which step) a point moves at all: still points get exactly zero
            aux["motion_logit"] = _gate_logit(self.motion_head, self.motion_mlp, feat, scene_feat, displacement.dtype)
            displacement = torch.sigmoid(aux["motion_logit"])[..., None] * displacement
        if cfg.robot_follow_gate:  # a learned gripper_follow: carried points copy their robot point's motion
            mlp = self.gate_mlp if cfg.robot_follow_gate_inputs else None
            aux["follow_logit"] = _gate_logit(self.gate_head, mlp, feat, scene_feat, displacement.dtype)
            aux["follow"] = follow.view(n, H, 3).permute(1, 0, 2)  # (H, N, 3)
            g = torch.sigmoid(aux["follow_logit"])[..., None]
            own = (1 - g) * displacement if cfg.robot_follow_mixture else displacement
            displacement = own + g * aux["follow"]
        self.gate_aux = aux if self.training and aux else None
        log_variance = out[..., 3].T.contiguous()  # (H, N)
        return batch.scene_points[None] + displacement, log_variance

    def robot_tokens(
        self, batch: PackedBatch, robot_feat: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(T, sum R, 17) raw robot features -> the backbone's robot tokens: (P, 17) raw features, (P,) clip,
        (P,) step; every robot point of every step (P = T sum R, step-major), or with cfg.robot_token_cell
        the means over (clip, step, cell) (model.robot_tokens)."""
        T, r = robot_feat.shape[:2]
        clip, step = _robot_clip_step(batch)
        robot_feat = robot_feat.reshape(T * r, -1)
        if not self.cfg.robot_token_cell:
            return robot_feat, clip, step
        positions = torch.cat([batch.scene_points, batch.robot_positions.reshape(T * r, 3)])
        low = _clip_low(positions, torch.cat([batch.scene_batch_index(), clip]), batch.batch_size)
        return pool_robot_tokens(robot_feat, clip, step, low, self.cfg.robot_token_cell)

    def input_level(self, batch: PackedBatch, robot_positions: torch.Tensor | None = None,
                    robot_clip: torch.Tensor | None = None, robot_step: torch.Tensor | None = None):
        """Serialize the joint cloud: scene points, then the robot tokens: (P, 3) positions, (P,) clip and step
        (default: every robot point of steps 0..T-1, flattened step-major)."""
        cfg = self.cfg
        if robot_positions is None:
            robot_positions = batch.robot_positions.reshape(-1, 3)
            robot_clip, robot_step = _robot_clip_step(batch)
        num_clips = batch.batch_size
        positions = torch.cat([batch.scene_points, robot_positions.to(batch.scene_points.dtype)])  # (M, 3)
        clip = torch.cat([batch.scene_batch_index(), robot_clip])  # (M,)
        low = _clip_low(positions, clip, num_clips)
        grid = torch.floor((positions - low[clip]) / cfg.grid_size).long()
        # Points sharing a voxel are ordered by what they are (scene, or robot at step t), then by
        # where exactly they are: both are properties of the point, not of its index.
        kind = torch.cat([positions.new_zeros(batch.scene_points.shape[0], dtype=torch.int64), robot_step + 1])
        within = (positions.double() - low[clip].double()) @ torch.tensor(
            [1.0, 1.6180339887, 2.7182818284], dtype=torch.float64, device=positions.device
        )
        return full_resolution_level(grid, clip, num_clips, cfg.orders, cfg.serialization_depth, (kind, within))

    # ------------------------------------------------------------------------------------------
    @torch.no_grad()
    def fit_normalization(
        self, batches: Iterable[PackedBatch], reduce: Callable[[torch.Tensor], torch.Tensor] | None = None
    ) -> dict[str, int]:
        """Set the input mean/std buffers (and the displacement scale) from dataset batches.

        Channels with (near) zero spread keep std 1, so a constant channel is only centred. The
        displacement scale is the RMS of visible ground-truth displacements (if batches carry them).
        reduce: sums the float64 vector of sufficient statistics (counts, sums, sums of squares) over
        processes, e.g. an all_reduce under DDP, so that every process sets the statistics of all
        processes' batches together (as one process fitting on the union would). Returns counts of the
        points used (over all processes).
        """
        ds = scene_input_dim(self.cfg)
        scene = torch.zeros(3, ds, dtype=torch.float64)  # rows: count, sum, sum of squares
        robot = torch.zeros(3, ROBOT_FEATURE_DIM, dtype=torch.float64)
        disp = torch.zeros(2, dtype=torch.float64)  # sum of squared displacement components, their count
        for batch in batches:
            validate_batch(batch, self.cfg.horizon)
            scene_feat, robot_feat = _features(batch, self.cfg.robot_follow_features)
            for acc, f in ((scene, scene_feat), (robot, robot_feat.reshape(-1, robot_feat.shape[-1]))):
                f = f.double()
                acc += torch.stack([f.new_full(f.shape[1:], f.shape[0]), f.sum(0), (f * f).sum(0)]).cpu()
            if batch.future_positions is not None:
                d = batch.future_positions - batch.scene_points[None]  # (H, N, 3)
                vis = batch.visibility
                if vis is None:
                    vis = torch.ones(d.shape[:2], dtype=torch.bool, device=d.device)
                disp[0] += (d.double() ** 2).sum(-1)[vis].sum().cpu()
                disp[1] += int(vis.sum()) * 3
        stats = torch.cat([scene.flatten(), robot.flatten(), disp])
        if reduce is not None:
            stats = reduce(stats).to(torch.float64).cpu()
        scene, robot = stats[: 3 * ds].view(3, ds), stats[3 * ds : -2].view(3, ROBOT_FEATURE_DIM)
        disp_sq, disp_n = stats[-2], stats[-1]
        if float(scene[0, 0]) == 0:
            raise ValueError("fit_normalization: no batches given")
        for key, (count, total, total_sq) in (("scene", scene), ("robot", robot)):
            mean = total / count.clamp_min(1)
            std = (total_sq / count.clamp_min(1) - mean * mean).clamp_min(0).sqrt()
            std = torch.where(std > 1e-6, std, torch.ones_like(std))
            getattr(self, f"{key}_mean").copy_(mean.float())
            getattr(self, f"{key}_std").copy_(std.float())
        if float(disp_n) > 0:
            self.displacement_scale.fill_(max(float((disp_sq / disp_n).sqrt()), 1e-4))
        return {"scene_points": int(scene[0, 0]), "robot_points": int(robot[0, 0])}


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
