"""The released PointWorld model (NVlabs/PointWorld `BaseModel`) for inference, one clip per forward.

Data flow (N scene points, R robot points per frame, T = H + 1 frames, V views, C = predictor_dim):
- scene: raw features (N, 31) normalised by the checkpoint's statistics -> Linear -> LayerNorm, and
  DINOv3 patch tokens of layers (4, 11, 17, 23) sampled at the points' pixels (camera-averaged, (N, 4D))
  -> Linear -> LayerNorm; both concatenated -> Linear = scene tokens (N, C);
- robot: raw features (T, R, 16) normalised -> MLP(16, C, C) + MLP(sincos(t in [0, 1])) + a robot-type
  embedding = robot tokens (T, R, C);
- backbone: scene points then the robot points of frames 0..T-1 as one cloud; stem Linear -> LayerNorm ->
  GELU, then PTv3 (our blocks, the release's serialization: see ptv3.py);
- head input per scene point: backbone output + FiLM of its scene token (gamma * x + beta) + FiLM of the
  max over all robot points' backbone outputs; two MLP(C, 128, 128) -> Linear heads give H displacements
  (normalised) and H log-variances; frame 0 is zero;
- outputs: positions = x0 + displacement * sqrt(var[t]) + mean[t] (the per-step statistics; frame 0's
  mean need not be zero).
Batching clips changes the release's result (its grid origin is the batch minimum): `forward` takes one
clip (the release's B=1 evaluation), `forward_batch` several (the release's collated batch).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from pointworld.model.official.config import OfficialConfig
from pointworld.model.official.dinov3 import DinoV3
from pointworld.model.official.image_features import normalise_images, point_image_features
from pointworld.model.official.ptv3 import (
    grid_coordinates,
    official_level,
    use_official_pooling,
    use_spconv_convolution,
)
from pointworld.model.ptv3 import PointTransformerV3

VAR_FLOOR, VAR_CEILING = 1e-6, 1e2


@dataclass
class OfficialInputs:
    """One clip as the released model receives it (coordinates in one frame, metres).

    scene_coord0: (N, 3); scene_features: (N, 9 + 2T) raw (features.scene_features); scene_exists: (N,) bool;
    robot_flows: (T, R, 3); robot_features: (T, R, 16) raw; robot_exists: (T, R) bool;
    rgb: (V, H, W, 3) uint8; depth: (V, H, W) metres; intrinsic: (V, 3, 3); extrinsic: (V, 4, 4) world->camera;
    domain: name of the statistics row to use.
    """

    scene_coord0: torch.Tensor
    scene_features: torch.Tensor
    scene_exists: torch.Tensor
    robot_flows: torch.Tensor
    robot_features: torch.Tensor
    robot_exists: torch.Tensor
    rgb: torch.Tensor
    depth: torch.Tensor
    intrinsic: torch.Tensor
    extrinsic: torch.Tensor
    domain: str = "droid"


def sincos_embedding(pos: torch.Tensor, dim: int, min_period: float = 4e-3, max_period: float = 4.0) -> torch.Tensor:
    """(T,) -> (T, dim): sin then cos of pos / period * 2 pi, periods log-spaced from min to max."""
    frac = torch.linspace(0, 1, dim // 2, device=pos.device)
    period = min_period * (max_period / min_period) ** frac
    x = pos[:, None] / period * 2 * math.pi
    return torch.cat([torch.sin(x), torch.cos(x)], dim=-1)


class OfficialPointWorld(nn.Module):
    """forward(OfficialInputs) -> dict of pred_norm (T, N, 3), log_var (T, N, 1), scene_flows (T, N, 3)."""

    def __init__(self, cfg: OfficialConfig) -> None:
        super().__init__()
        self.cfg = cfg
        c, T, D = cfg.predictor_dim, cfg.frames, len(cfg.domains)
        if cfg.enc_channels[0] != c or cfg.dec_channels[0] != c:
            raise ValueError(f"enc_channels/dec_channels: stage 0 must have predictor_dim {c} channels")
        if cfg.scene_feature_dim != 9 + 2 * T:
            raise ValueError(f"scene_feature_dim: expected 9 + 2T = {9 + 2 * T}, got {cfg.scene_feature_dim}")
        for name, width in (("step", 3), ("robot", cfg.robot_feature_dim), ("scene", cfg.scene_feature_dim)):
            shape = (D, T, 3) if name == "step" else (D, width)
            self.register_buffer(f"{name}_mean", torch.zeros(shape))
            self.register_buffer(f"{name}_var", torch.ones(shape))
        self.register_buffer("time_steps", torch.linspace(0, 1, T))
        self.vit = DinoV3(cfg.vit_embed_dim, cfg.vit_depth, cfg.vit_heads, cfg.vit_patch_size, cfg.vit_storage_tokens,
                          cfg.vit_rope_base, cfg.vit_ffn_ratio, cfg.vit_norm_eps)  # fmt: skip
        self.vit.requires_grad_(False)
        self.vit_dtype: torch.dtype | None = None
        """None: the ViT runs in float32 (exact); torch.bfloat16: under autocast (~3.7x less CPU time with AMX)."""
        self.image_proj = nn.Linear(cfg.vit_embed_dim * len(cfg.vit_layers), c)
        self.image_norm = nn.LayerNorm(c)
        self.scene_raw_proj = nn.Linear(cfg.scene_feature_dim, c)
        self.scene_raw_norm = nn.LayerNorm(c)
        self.scene_fuse = nn.Linear(2 * c, c)
        self.robot_fc1, self.robot_fc2 = nn.Linear(cfg.robot_feature_dim, c), nn.Linear(c, c)
        self.time_fc1, self.time_fc2 = nn.Linear(c, c), nn.Linear(c, c)
        self.robot_type_emb = nn.Parameter(torch.zeros(1, c))
        self.stem_linear, self.stem_norm = nn.Linear(c, c), nn.LayerNorm(c)
        self.backbone = PointTransformerV3(cfg.backbone_config())
        use_official_pooling(self.backbone)
        use_spconv_convolution(self.backbone)
        for name in ("skip_film", "robot_film"):
            self.register_parameter(f"{name}_gamma", nn.Parameter(torch.ones(1, c)))
            self.register_parameter(f"{name}_beta", nn.Parameter(torch.zeros(1, c)))
        hidden, H = cfg.head_hidden, cfg.horizon
        self.disp_fc1, self.disp_fc2, self.disp_out = (
            nn.Linear(c, hidden),
            nn.Linear(hidden, hidden),
            nn.Linear(hidden, 3 * H),
        )
        self.logvar_fc1, self.logvar_fc2 = nn.Linear(c, hidden), nn.Linear(hidden, hidden)
        self.logvar_out = nn.Linear(hidden, H)

    # ------------------------------------------------------------------------------------------
    @property
    def real_domain(self) -> str:
        """The statistics row for real DROID-style data: 'droid' when the checkpoint has it, else its first."""
        return "droid" if "droid" in self.cfg.domains else self.cfg.domains[0]

    def domain_index(self, domain: str) -> int:
        if domain not in self.cfg.domains:
            raise ValueError(f"domain: {domain!r} has no statistics in this checkpoint (has {list(self.cfg.domains)})")
        return self.cfg.domains.index(domain)

    def image_tokens(self, rgb: torch.Tensor) -> torch.Tensor:
        """(V, H, W, 3) uint8 -> (V, h, w, 4 D) concatenated patch tokens of the chosen layers."""
        low = self.vit_dtype is not None
        with torch.no_grad(), torch.autocast(rgb.device.type, dtype=self.vit_dtype, enabled=low):
            layers = self.vit.intermediate_patch_tokens(normalise_images(rgb), self.cfg.vit_layers)
        p = self.cfg.vit_patch_size
        return torch.cat(layers, dim=-1).float().view(rgb.shape[0], rgb.shape[1] // p, rgb.shape[2] // p, -1)

    def point_image_features(self, x: OfficialInputs) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Camera-averaged DINOv3 features (N, 4 D) of the clip's points, whether any view gave one (N,),
        and the views' patch tokens (V, h, w, 4 D)."""
        tokens = self.image_tokens(x.rgb)
        image, has = point_image_features(x.scene_coord0, tokens, x.depth, x.intrinsic, x.extrinsic,
                                          self.cfg.vit_patch_size, self.cfg.depth_threshold)  # fmt: skip
        return image, has, tokens

    def encode_scene(self, x: OfficialInputs, d: int, capture: dict | None,
                     image_features: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:  # fmt: skip
        raw = (x.scene_features - self.scene_mean[d]) / self.scene_var[d].sqrt()
        if image_features is None:
            image, has, tokens = self.point_image_features(x)
        else:
            (image, has), tokens = image_features, None
        image_feat = self.image_proj(image) * x.scene_exists[:, None]
        out = self.scene_fuse(
            torch.cat([self.image_norm(image_feat), self.scene_raw_norm(self.scene_raw_proj(raw))], 1)
        )
        if capture is not None:
            capture.update(scene_features_norm=raw, dino_aggregated=image, dino_point_has_feature=has,
                           scene_encoder2d_out=image_feat, scene_feat0=out)  # fmt: skip
            if tokens is not None:
                v, h, w, _ = tokens.shape
                capture["dino_patch_tokens"] = tokens.view(v, h * w, len(self.cfg.vit_layers), -1).permute(2, 0, 1, 3)
        return out

    def encode_robot(self, x: OfficialInputs, d: int, capture: dict | None) -> torch.Tensor:
        raw = (x.robot_features - self.robot_mean[d]) / self.robot_var[d].sqrt()
        time = self.time_fc2(F.silu(self.time_fc1(sincos_embedding(self.time_steps, self.cfg.predictor_dim))))
        out = self.robot_fc2(F.gelu(self.robot_fc1(raw))) + time[:, None] + self.robot_type_emb
        if capture is not None:
            capture.update(robot_features_norm=raw, robot_feat=out)
        return out

    def run_backbone(self, coord: torch.Tensor, feat: torch.Tensor, batch: torch.Tensor, num_clips: int,
                     capture: dict | None) -> torch.Tensor:  # fmt: skip
        """(M, 3) coordinates, (M, C) tokens and (M,) clip index (clips contiguous) -> (M, C) features.

        The grid origin is the minimum over all clips of the batch, as in the release."""
        level = official_level(grid_coordinates(coord, self.cfg.grid_size), batch, num_clips)
        feat = F.gelu(self.stem_norm(self.stem_linear(feat)))
        if capture is None:
            return self.backbone(feat, level)
        capture.update(ptv3_in_coord=coord, ptv3_embedding_out=feat, ptv3_enc0_level=level)
        hooks = [
            self._capture_hook(capture, f"ptv3_enc{s}_out", blocks[-1])
            for s, blocks in enumerate(self.backbone.enc_blocks)
        ]
        hooks += [
            self._capture_hook(capture, f"ptv3_dec{s}_out", blocks[-1])
            for s, blocks in enumerate(self.backbone.dec_blocks)
        ]
        hooks += [p.register_forward_hook(lambda m, a, out, s=s: capture.__setitem__(f"ptv3_enc{s}_level", out[1]))
                  for s, p in enumerate(self.backbone.enc_pool, start=1)]  # fmt: skip
        try:
            out = self.backbone(feat, level)
        finally:
            for h in hooks:
                h.remove()
        capture["ptv3_out"] = out
        return out

    @staticmethod
    def _capture_hook(capture: dict, name: str, module: nn.Module):
        return module.register_forward_hook(lambda m, a, out: capture.__setitem__(name, out))

    def forward(
        self,
        x: OfficialInputs,
        capture: dict | None = None,
        image_features: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> dict[str, torch.Tensor]:
        """One clip (the release's B=1 result).

        capture: a dict to receive the intermediate tensors (names as in the fixture's mid/ group);
        image_features: precomputed (point_image_features' first two results) to skip the ViT, e.g. when a
        planner scores many robot motions on one captured scene."""
        return self.forward_batch([x], capture, None if image_features is None else [image_features])[0]

    def forward_batch(
        self,
        clips: list[OfficialInputs],
        capture: dict | None = None,
        image_features: list[tuple[torch.Tensor, torch.Tensor]] | None = None,
    ) -> list[dict[str, torch.Tensor]]:
        """Several clips in one backbone pass, as the release's collated batch (its results depend on the
        batch: one grid origin for all clips). Returns one dict per clip: pred_norm (T, N, 3), log_var
        (T, N, 1), scene_flows (T, N, 3)."""
        for x in clips:
            if not isinstance(x, OfficialInputs):
                raise ValueError(
                    f"inputs: the released model takes OfficialInputs (points, features and camera images of one "
                    f"clip), got {type(x).__name__}; evaluate it with `pointworld eval --checkpoint CONVERTED`"
                )
            validate_inputs(x, self.cfg)
        coords, feats, index, tokens = [], [], [], []
        for b, x in enumerate(clips):
            d = self.domain_index(x.domain)
            T, R = x.robot_flows.shape[:2]
            pre = image_features[b] if image_features is not None else None
            scene_tok = self.encode_scene(x, d, capture, pre)  # (N, C)
            robot_tok = self.encode_robot(x, d, capture)  # (T, R, C)
            exists = torch.cat([x.scene_exists, x.robot_exists.reshape(-1)])  # (N + T R,)
            coords.append(torch.cat([x.scene_coord0, x.robot_flows.reshape(T * R, 3)])[exists])
            feats.append(torch.cat([scene_tok, robot_tok.reshape(T * R, -1)])[exists])
            index.append(torch.full((int(exists.sum()),), b, dtype=torch.long))
            tokens.append(scene_tok)
        out = self.run_backbone(torch.cat(coords), torch.cat(feats), torch.cat(index), len(clips), capture)
        results, start = [], 0
        for x, scene_tok, c in zip(clips, tokens, coords):
            results.append(self._heads(x, scene_tok, out[start : start + c.shape[0]], capture))
            start += c.shape[0]
        return results

    def _heads(self, x: OfficialInputs, scene_tok: torch.Tensor, out: torch.Tensor, capture: dict | None) -> dict:
        """One clip's outputs from its backbone rows `out` (existing scene points, then robot points)."""
        d = self.domain_index(x.domain)
        n = x.scene_coord0.shape[0]
        n_scene = int(x.scene_exists.sum())
        scene_out = out.new_zeros(n, out.shape[1])
        scene_out[x.scene_exists] = out[:n_scene]
        summary = out[n_scene:].max(0).values  # every robot point of every frame
        head_in = scene_out + (scene_tok * self.skip_film_gamma + self.skip_film_beta)
        head_in = head_in + (summary * self.robot_film_gamma + self.robot_film_beta)
        H = self.cfg.horizon
        disp = self.disp_out(self.disp_fc2(F.gelu(self.disp_fc1(head_in)))).view(n, H, 3).permute(1, 0, 2)
        log_var = self.logvar_out(self.logvar_fc2(F.gelu(self.logvar_fc1(head_in)))).T[..., None]  # (H, N, 1)
        pred_norm = torch.cat([disp.new_zeros(1, n, 3), disp])  # (T, N, 3)
        log_var = torch.cat([log_var.new_zeros(1, n, 1), log_var])
        relative = pred_norm * self.step_var[d].sqrt()[:, None] + self.step_mean[d][:, None]
        if capture is not None:
            capture["head_in"] = head_in
        return {"pred_norm": pred_norm, "log_var": log_var, "scene_flows": x.scene_coord0[None] + relative}


def confidence(log_var: torch.Tensor) -> torch.Tensor:
    """The release's per-point confidence in [0, 1] from its log-variance (clamped to [1e-6, 1e2])."""
    var = log_var.clamp(math.log(VAR_FLOOR), math.log(VAR_CEILING)).exp()
    return 1.0 - (var - VAR_FLOOR) / (VAR_CEILING - VAR_FLOOR)


def validate_inputs(x: OfficialInputs, cfg: OfficialConfig) -> None:
    """Raise ValueError naming the field when a clip cannot go through the released model."""
    T = cfg.frames
    n = x.scene_coord0.shape[0]
    expect = {
        "scene_coord0": (n, 3), "scene_features": (n, cfg.scene_feature_dim), "scene_exists": (n,),
        "robot_flows": (T, x.robot_flows.shape[1], 3),
        "robot_features": (T, x.robot_flows.shape[1], cfg.robot_feature_dim),
        "robot_exists": (T, x.robot_flows.shape[1]),
    }  # fmt: skip
    for name, shape in expect.items():
        got = tuple(getattr(x, name).shape)
        if got != shape:
            raise ValueError(f"{name}: expected shape {shape}, got {got}")
    v = x.rgb.shape[0]
    if x.rgb.ndim != 4 or x.rgb.shape[-1] != 3 or x.rgb.dtype != torch.uint8:
        raise ValueError(f"rgb: expected (V, H, W, 3) uint8, got {tuple(x.rgb.shape)} {x.rgb.dtype}")
    for name, shape in (("depth", (v, *x.rgb.shape[1:3])), ("intrinsic", (v, 3, 3)), ("extrinsic", (v, 4, 4))):
        if tuple(getattr(x, name).shape) != shape:
            raise ValueError(f"{name}: expected shape {shape}, got {tuple(getattr(x, name).shape)}")
    if n == 0 or not bool(x.scene_exists.any()):
        raise ValueError("scene_exists: the clip has no scene points")
    if not bool(x.robot_exists.any()):
        raise ValueError("robot_exists: the clip has no robot points (the model's robot summary needs some)")
    for name in ("scene_coord0", "scene_features", "robot_flows", "robot_features", "depth"):
        if not bool(torch.isfinite(getattr(x, name)).all()):
            raise ValueError(f"{name}: contains NaN or inf values")
