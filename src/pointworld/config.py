"""Frozen dataclass configs and named presets.

Each section belongs to one subsystem; add a section by appending, keep one docstring line per field.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

# ----------------------------------------------------------------------------------------------
# data preprocessing and augmentation (supplementary Table 1)


@dataclass(frozen=True)
class PreprocessConfig:
    """Table 1 of the supplementary. Augmentations apply only when a random generator is given."""

    workspace_half_extent: float = 3.0
    """Points that ever leave the cube [-a, a]^3 (world frame) during the clip are dropped."""
    voxel_size: float = 0.015
    """Voxel-grid downsampling at t = 0, metres (1.5 cm)."""
    max_scene_points: int = 12_000
    """Random subsampling cap on scene points after cropping."""
    max_robot_points: int = 500
    """Robot surface points sampled per step (a cap by construction)."""
    crop_max_spheres: int = 3
    """Multi-sphere cropping: at most this many spheres removed."""
    crop_radius_range: tuple[float, float] = (0.10, 0.80)
    """Radius range of each removed sphere, metres."""
    crop_buffer: float = 0.25
    """Sphere centres are chosen at least this far from every robot point, metres."""
    image_size: tuple[int, int] = (320, 180)
    """(width, height) RGB-D images are resized to."""
    yaw_range: float = 3.141592653589793
    """Random yaw uniform in [-yaw_range, yaw_range] about the vertical (z) axis."""
    scale_range: tuple[float, float] = (0.9, 1.1)
    """Isotropic scaling factor range."""
    reflect_prob: float = 0.5
    """Probability of reflecting across the x- or y-axis."""
    autocontrast_prob: float = 0.2
    """Probability of chromatic auto-contrast."""
    autocontrast_blend_max: float = 0.2
    """Largest blend factor of auto-contrast."""
    color_translate_prob: float = 0.95
    """Probability of a global RGB offset."""
    color_translate_ratio: float = 0.02
    """Magnitude of the global RGB offset (fraction of full range)."""
    color_jitter_prob: float = 0.95
    """Probability of per-point RGB noise."""
    color_jitter_std: float = 0.02
    """Standard deviation of per-point RGB noise (fraction of full range)."""
    num_cameras: int | None = None
    """Camera subsampling: with a generator, fuse this many randomly chosen views (None = all views)."""


# ----------------------------------------------------------------------------------------------
# training and evaluation (walkthrough chapter 6, supplementary A.7 Tables 3/5, A.8)


@dataclass(frozen=True)
class LossConfig:
    """The weighted, uncertainty-regularised Huber objective (A.7 form: w·ρ·e^{-s} + w·s)."""

    huber_delta: float = 5.0
    """Huber threshold δ, in units of `residual_scale` (Table 3: δ = 5.0)."""
    residual_scale: float = 0.01
    """Metres per normalised unit: residuals are divided by this before the Huber (0.01 → quadratic below 5 cm)."""
    move_tau: float = 0.01
    """Movement threshold τ of m = σ(κ(δ − τ)), metres of GT displacement from the t = 0 position."""
    move_kappa: float = 100.0
    """Movement sharpness κ, 1/metres."""
    log_var_min: float = -8.0
    """Lower clamp on predicted log-variance s (keeps e^{-s} bounded)."""
    log_var_max: float = 8.0
    """Upper clamp on predicted log-variance s."""
    sim_log_var: float = 0.0
    """Fixed log-variance for simulation clips when the batch has no real clips (0 = σ of one residual_scale)."""
    sim_supervise_all: bool = True
    """A.7: on simulation clips all scene points contribute (visibility ignored; depth validity still applies)."""
    gate_weight: float = 0.0
    """Weight of the auxiliary gate loss (ModelConfig.robot_follow_gate): BCE of the gate against the share of
    the nearest robot point's motion the ground truth follows (train.loss.gate_loss). 0 = off (the paper's loss)."""
    gate_min_motion: float = 0.005
    """Gate loss: only point-steps whose nearest robot point moved at least this far (metres) are supervised."""
    gate_balanced: bool = False
    """Gate loss: per clip, the follow share c and its complement 1 - c each carry half the weight, so the few carried
    points are not outvoted by the ~100x more still points near a moving robot (which held stage 3's gate at
    ~0.8 where c ~ 0.97). False = every eligible point-step weighted by its movement likelihood alone."""
    motion_weight: float = 0.0
    """Weight of the auxiliary motion-gate loss (ModelConfig.motion_gate): class-balanced BCE of the gate against
    'has moved more than motion_threshold by this step' (train.loss.motion_gate_loss). 0 = off."""
    motion_threshold: float = 0.001
    """Motion-gate loss: a point-step counts as moving when its ground-truth displacement exceeds this, metres."""


MODEL_NAMES: tuple[str, ...] = ("pointworld", "gbnd")
"""The world models `pointworld train --model` builds (pointworld.model.registry)."""

ROLLOUTS: tuple[str, ...] = ("chunked", "teacher_forcing", "self_feeding")
"""Training rollouts of supplementary A.2 (pointworld.train.rollout)."""

ENCODER_DIMS: dict[str, int] = {"none": 0, "efficientnet_lite0": 496, "dinov3": 4 * 1024}
"""Feature width each 2D scene encoder adds per point (pointworld.model.encoders)."""

DISTANCE_CACHE_MB = 2048
"""`pointworld train`'s default disk budget of a run's robot-distance cache (the recipe's 320 clips take ~100 MiB)."""


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation and bookkeeping of `pointworld train` (defaults follow Tables 3 and 5 where they apply)."""

    model: str = "pointworld"
    """World model to train: 'pointworld' (PTv3 predictor, uses `preset`) or 'gbnd' (graph baseline)."""
    preset: str = "tiny"
    """Model preset name for 'pointworld' (MODEL_PRESETS key)."""
    steps: int = 1000
    """Total optimiser steps."""
    batch_size: int = 4
    """Global batch size in clips (split evenly over processes)."""
    lr: float = 1e-4
    """Peak AdamW learning rate."""
    weight_decay: float = 1e-2
    """AdamW weight decay."""
    betas: tuple[float, float] = (0.9, 0.999)
    """AdamW betas."""
    grad_clip: float = 5.0
    """Global ℓ2 gradient-norm cap."""
    warmup_steps: int = 50
    """Linear warm-up steps from 0 to `lr`."""
    min_lr_ratio: float = 0.01
    """Cosine decay floor as a fraction of `lr`."""
    domain_weights: tuple[float, ...] = ()
    """Sampling weight per data source (one per --data folder); empty = equal weights."""
    seed: int = 0
    """Seed of model initialisation, data order and domain sampling."""
    amp: bool = True
    """bf16 autocast when training on a GPU (ignored on CPU)."""
    precision: str = "fp32"
    """'fp32', or 'bf16' autocast on any device (a CPU needs AMX or AVX-512 BF16); with 'fp32' GPUs follow `amp`."""
    num_workers: int = 0
    """DataLoader worker processes per training process."""
    distance_cache_mb: int = 0
    """Disk budget (MiB) of the run's robot-distance cache (<out>/cache/robot_distance,
    pointworld.data.distance_cache); 0: no cache, the distances are computed at every visit of a clip.
    `pointworld train` defaults to DISTANCE_CACHE_MB."""
    log_every: int = 10
    """Steps between CSV/TensorBoard rows."""
    checkpoint_every: int = 100
    """Steps between checkpoints (a final one is always written)."""
    keep_checkpoints: int = 3
    """How many recent checkpoints to keep on disk."""
    eval_every: int = 0
    """Steps between evaluations on --eval-data (0 = only at the end, when eval data is given)."""
    eval_max_clips: int = 64
    """Clips used by each periodic evaluation."""
    rollout: str = "chunked"
    """Training rollout (A.2): 'chunked' (one forward for H steps), 'teacher_forcing' or 'self_feeding'."""
    self_feeding_warmup: int = 10_000
    """Steps of teacher forcing before self-feeding starts (A.2: 10k)."""
    normalization_clips: int = 64
    """Clips a fresh run passes to the model's fit_normalization (input statistics), 0 = skip."""
    displacement_scale: float | None = None
    """Fixed output scale of the displacement head, metres (None = fitted: RMS of visible GT displacements)."""
    voxel_size: float | None = None
    """Preprocessing override (PreprocessConfig.voxel_size) for training and evaluating this run; None = Table 1."""
    max_scene_points: int | None = None
    """Preprocessing override (PreprocessConfig.max_scene_points) for training and evaluating this run."""
    init_from: str | None = None
    """Warm start: checkpoint (file or run folder) whose weights a fresh run starts from (train.warm_start)."""
    loss: LossConfig = LossConfig()
    """Loss settings."""


@dataclass(frozen=True)
class GBNDConfig:
    """Graph-based neural dynamics baseline: k-NN particle graph over scene + robot points, message passing."""

    hidden: int = 64
    """Node/edge embedding width."""
    rounds: int = 3
    """Message-passing rounds."""
    k_scene: int = 8
    """Scene-to-scene neighbours per scene point."""
    k_robot: int = 8
    """Robot neighbours per scene point (over robot points of all steps)."""
    robot_points_per_step: int = 64
    """Robot points kept per step (evenly strided) to bound the graph size."""
    horizon: int = 10
    """Prediction steps H."""


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation protocol of A.8 (per-point, per-step ℓ2 on all / moved / static points)."""

    move_threshold: float = 0.01
    """A point is a mover if its GT displacement from t = 0 exceeds this at any valid step, metres."""
    sim_use_all_points: bool = True
    """On simulation clips every depth-valid point is valid (noiseless GT); real clips use visibility."""
    gripper_follow_radius: float = 0.05
    """gripper_follow baseline: scene points within this distance of a robot point at t = 0 move with it."""
    expert_keep_quantile: float = 0.8
    """Expert filter: points whose expert variance exceeds this quantile (over all points) are low-confidence."""
    expert_voxel_size: float = 0.015
    """Voxel size of the cached low-confidence sets, metres (the training grid, 1.5 cm)."""
    batch_size: int = 4
    """Clips per evaluation forward pass."""


# ----------------------------------------------------------------------------------------------
# world model: PTv3 backbone + PointWorld predictor (supplementary Tables 4 and 6, A.7)


@dataclass(frozen=True)
class ModelConfig:
    """PointWorld model. Stage tuples are ordered from the finest (full resolution) stage down."""

    grid_size: float = 0.015
    """Voxel size of the backbone's grid coordinates, metres (1.5 cm)."""
    horizon: int = 10
    """Prediction steps H; robot flows carry T = H + 1 frames."""
    enc_depths: tuple[int, ...] = (4, 4, 4, 8, 8, 12, 4)
    """Transformer blocks per encoder stage."""
    enc_channels: tuple[int, ...] = (256, 256, 256, 384, 384, 512, 768)
    """Feature width per encoder stage."""
    enc_heads: tuple[int, ...] = (4, 4, 4, 8, 8, 16, 24)
    """Attention heads per encoder stage."""
    enc_strides: tuple[int, ...] = (1, 2, 2, 2, 2, 2, 2)
    """Grid-pooling stride entering each encoder stage (1 = no pooling; powers of 2)."""
    enc_patch_size: tuple[int, ...] = (256, 256, 256, 256, 256, 256, 256)
    """Serialized attention patch size per encoder stage."""
    dec_depths: tuple[int, ...] = (2, 2, 2, 2, 2, 2)
    """Transformer blocks per decoder stage (one fewer stage than the encoder)."""
    dec_channels: tuple[int, ...] = (256, 256, 256, 384, 384, 512)
    """Feature width per decoder stage."""
    dec_heads: tuple[int, ...] = (4, 4, 4, 8, 8, 16)
    """Attention heads per decoder stage."""
    dec_patch_size: tuple[int, ...] = (256, 256, 256, 256, 256, 256)
    """Serialized attention patch size per decoder stage."""
    mlp_ratio: float = 4.0
    """Hidden width of each block's MLP relative to its channels."""
    qkv_bias: bool = True
    """Bias on the attention's qkv projection."""
    drop_path: float = 0.3
    """Largest stochastic-depth rate (rates grow linearly over the encoder blocks, decoder mirrored)."""
    orders: tuple[str, ...] = ("z", "z-trans", "hilbert", "hilbert-trans")
    """Serialization orders; block i of a stage uses orders[i % len(orders)]."""
    shuffle_orders: bool = True
    """Shuffle the order list per stage during training (never in eval)."""
    pool_reduce: str = "max"
    """Grid pooling reduction of features: 'max' or 'mean'."""
    serialization_depth: int = 16
    """Bits per axis of the serialization codes (clouds up to 2^16 voxels wide)."""
    head_hidden: int = 0
    """Hidden width of the per-point output MLP; 0 = the decoder's output width."""
    encoder: str = "none"
    """2D scene encoder: 'none', 'efficientnet_lite0' or 'dinov3'."""
    encoder_weights: str = ""
    """Local weights folder of the 'dinov3' encoder (transformers format); unused by the others."""
    encoder_image_size: tuple[int, int] = (320, 180)
    """(width, height) images are resized to before the 2D encoder."""
    depth_tolerance: float = 0.005
    """A view contributes 2D features to a point only if depths agree within this, metres."""
    robot_follow_features: bool = False
    """Append to each scene point's features the motion of its nearest robot point at t = 0 over the H steps
    (data.features.robot_follow_displacements, 3H channels): the grasp/contact signal. False = Table 2 only."""
    robot_follow_gate: bool = False
    """Add g * (that nearest-robot-point motion) to each predicted displacement, g = sigmoid of a per-point,
    per-step head output: a learned gripper_follow for grasped and carried points. False = the paper's head."""
    robot_follow_gate_inputs: bool = False
    """With robot_follow_gate: the gate's logit also gets a small MLP of the point's raw normalised scene
    features (distances to the robot at every step, gripper openness, the follow motion), so whether and when a
    point is carried need not pass through the backbone first. False = the gate reads backbone features only."""
    robot_follow_mixture: bool = False
    """With robot_follow_gate: the displacement is the mixture g * follow + (1 - g) * head instead of the sum
    head + g * follow, so a carried point (g ~ 1) copies its robot point's motion and the head's mm-level noise is
    damped by 1 - g there; with the sum the head had to make up the gate's last few per cent of a 10 cm lift.
    False = the sum."""
    motion_gate: bool = False
    """Multiply the head's displacement by a per-point, per-step gate m = sigmoid(logit) read like the follow gate
    (backbone features + raw-feature MLP), trained by an auxiliary BCE on whether the point has moved yet
    (LossConfig.motion_weight): still points, and moving ones before their motion starts, get exactly zero."""
    robot_token_cell: float = 0.0
    """Robot points of one clip and step sharing a cell of this edge (metres) enter the backbone as one token, the
    mean of their raw features (model.robot_tokens); scene features still use every robot point. A clip's 5,500
    robot tokens become ~1,900 at 1.5 cm (the grid) and ~600 at 3 cm (the shipped model). 0 = one token per robot
    point (the paper)."""


def _stages(depths, channels, heads, patch=256):
    return dict(depths=tuple(depths), channels=tuple(channels), heads=tuple(heads), patch=(patch,) * len(depths))


def _model_preset(enc: dict, dec: dict, strides: tuple[int, ...], **kw) -> ModelConfig:
    return ModelConfig(
        enc_depths=enc["depths"], enc_channels=enc["channels"], enc_heads=enc["heads"],
        enc_patch_size=enc["patch"], enc_strides=strides,
        dec_depths=dec["depths"], dec_channels=dec["channels"], dec_heads=dec["heads"],
        dec_patch_size=dec["patch"], **kw,
    )  # fmt: skip


MODEL_PRESETS: dict[str, ModelConfig] = {
    # Scaling-study sizes below tiny (recipes/scaling.sh): 0.22 M and 1.0 M parameters, same layout.
    "nano": _model_preset(
        _stages((1, 1, 1, 1), (16, 24, 32, 40), (2, 2, 4, 4), 128),
        _stages((1, 1, 1), (16, 24, 32), (2, 2, 4), 128),
        (1, 2, 2, 2),
        drop_path=0.0,
    ),
    "micro": _model_preset(
        _stages((1, 1, 1, 1), (32, 48, 64, 96), (2, 4, 4, 6), 128),
        _stages((1, 1, 1), (32, 48, 64), (2, 4, 4), 128),
        (1, 2, 2, 2),
        drop_path=0.0,
    ),
    # CPU-sized: trains on 2 CPU cores (2.3 M parameters).
    "tiny": _model_preset(
        _stages((1, 1, 2, 1), (32, 64, 96, 128), (2, 4, 6, 8), 128),
        _stages((1, 1, 1), (48, 64, 96), (2, 4, 6), 128),
        (1, 2, 2, 2),
        drop_path=0.0,
    ),
    # CPU-sized, a step up for longer runs.
    "small": _model_preset(
        _stages((2, 2, 2, 4, 2), (64, 96, 128, 192, 320), (4, 6, 8, 12, 20)),
        _stages((1, 1, 1, 2), (64, 96, 128, 192), (4, 6, 8, 12)),
        (1, 2, 2, 2, 2),
        drop_path=0.1,
    ),
    # PointWorld-411M, supplementary Table 6.
    "base": ModelConfig(),
    # PointWorld-1B, supplementary Table 4.
    "large": _model_preset(
        _stages((4, 4, 8, 8, 12, 12, 4), (256, 384, 384, 512, 512, 768, 1024), (8, 12, 12, 16, 16, 24, 32)),
        _stages((4, 4, 4, 4, 4, 4), (256, 384, 384, 512, 512, 768), (8, 12, 12, 16, 16, 24)),
        (1, 2, 2, 2, 2, 2, 2),
    ),
}


def model_preset(name: str) -> ModelConfig:
    """The ModelConfig of a named preset; ValueError naming the choices otherwise."""
    if name not in MODEL_PRESETS:
        raise ValueError(f"preset: expected one of {sorted(MODEL_PRESETS)}, got {name!r}")
    return MODEL_PRESETS[name]


# ----------------------------------------------------------------------------------------------
# configs back from JSON (checkpoints store dataclasses.asdict output)


def config_from_dict(cls: type, data: dict) -> Any:
    """Rebuild a (possibly nested) frozen dataclass config `cls` from dataclasses.asdict / JSON output.

    Lists become tuples; a field whose default is a dataclass is rebuilt from its dict; unknown keys raise
    ValueError (a checkpoint from another version).
    """
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown keys {unknown}")
    kwargs = {}
    for name, value in data.items():
        f = fields[name]
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        if dataclasses.is_dataclass(default) and isinstance(value, dict):
            kwargs[name] = config_from_dict(type(default), value)
        else:
            kwargs[name] = _tuples(value)
    return cls(**kwargs)


def _tuples(value: Any) -> Any:
    return tuple(_tuples(v) for v in value) if isinstance(value, list) else value


def run_preprocess_config(train_config: dict | None) -> PreprocessConfig:
    """The preprocessing a run trains and is evaluated with: Table 1 plus the run's overrides.

    train_config: the run's TrainConfig as a dict (dataclasses.asdict, as checkpoints store it; keys a run
    predates count as unset), or None for a checkpoint that records no training run (the shipped inference
    format): Table 1 as it is.
    """
    overrides = {k: v for k, v in (train_config or {}).items() if k in ("voxel_size", "max_scene_points")}
    return dataclasses.replace(PreprocessConfig(), **{k: v for k, v in overrides.items() if v is not None})
