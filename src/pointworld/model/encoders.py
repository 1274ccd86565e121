"""Frozen 2D scene encoders that give each scene point an image feature (supplementary A.7).

For each view: run the encoder on the RGB image (multi-level feature maps), project the scene points
(`scene.source_points`, the views' world frame) into the view, keep the point-view pairs that pass the
depth-consistency test (a few mm), and sample the maps bilinearly at the projected pixel with token
centres aligned to pixel centres. Features are averaged over the contributing views (zeros where no view
sees a point). The model then projects them to the backbone width and fuses them with the raw features.

Encoders: "none"; "efficientnet_lite0" (real ImageNet weights from a PyPI wheel, offline); "dinov3"
(DINOv3 ViT-L/16 through `transformers` from a local weights folder). Feature maps are cached per clip
and encoder on disk (safetensors), so training runs each encoder once per clip, not once per epoch;
sampling at the (augmentation-dependent) points is cheap and redone every time.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from pointworld.atomic import atomic_write_bytes
from pointworld.config import ENCODER_DIMS
from pointworld.types import FlowClip, RGBDView

DINOV3_LAYERS = (-4, -3, -2, -1)  # hidden states concatenated as DINOv3's multi-layer feature


@dataclass(frozen=True)
class FeatureLevel:
    """Geometry of one feature map: token j's centre sits at pixel stride * j + centre_offset."""

    stride: int
    centre_offset: float


class SceneEncoder:
    """A frozen image encoder. feature_maps(rgb (V, 3, H, W) in [0, 1]) -> one (V, C_l, h_l, w_l) per level."""

    name: str = "none"
    dim: int = 0
    levels: tuple[FeatureLevel, ...] = ()

    def __init__(self, image_size: tuple[int, int]) -> None:
        self.image_size = tuple(image_size)  # (width, height) fed to the network

    def feature_maps(self, rgb: torch.Tensor) -> list[torch.Tensor]:
        raise NotImplementedError


class EfficientNetLite0Encoder(SceneEncoder):
    """EfficientNet-Lite0, levels at strides 4/8/16/32 (24 + 40 + 112 + 320 = 496 channels)."""

    name = "efficientnet_lite0"
    dim = ENCODER_DIMS["efficientnet_lite0"]
    # 'same'-style padding (k - 1) / 2 puts output j of a stride-s conv over input s * j.
    levels = tuple(FeatureLevel(s, 0.0) for s in (4, 8, 16, 32))

    def __init__(self, image_size: tuple[int, int] = (320, 180)) -> None:
        super().__init__(image_size)
        from pointworld.model.efficientnet_lite import load_pretrained

        self.net = load_pretrained()

    @torch.inference_mode()
    def feature_maps(self, rgb: torch.Tensor) -> list[torch.Tensor]:
        return self.net(rgb)


class Dinov3Encoder(SceneEncoder):
    """DINOv3 ViT-L/16 patch tokens of the last four layers (4 x 1024 channels) at stride 16."""

    name = "dinov3"
    dim = ENCODER_DIMS["dinov3"]
    levels = (FeatureLevel(16, 7.5),)  # patch j covers pixels [16 j, 16 j + 16)
    MEAN = (0.485, 0.456, 0.406)
    STD = (0.229, 0.224, 0.225)

    def __init__(self, weights_path: str, image_size: tuple[int, int] = (320, 180)) -> None:
        # ViT inputs must tile into 16-pixel patches: round the size up to a multiple of 16.
        super().__init__(tuple(-(-s // 16) * 16 for s in image_size))
        if not weights_path or not Path(weights_path).is_dir():
            raise ValueError(
                f"encoder_weights: the 'dinov3' encoder needs a local DINOv3 ViT-L/16 weights folder "
                f"(transformers format, with config.json), got {weights_path!r}; weights cannot be downloaded here"
            )
        try:
            from transformers import DINOv3ViTModel
        except ImportError as exc:
            raise ValueError(
                "encoder 'dinov3' needs the transformers package: pip install transformers "
                f"(weights are read from {weights_path})"
            ) from exc
        self.net = DINOv3ViTModel.from_pretrained(weights_path, local_files_only=True).eval().requires_grad_(False)
        self.skip_tokens = 1 + int(getattr(self.net.config, "num_register_tokens", 0))

    @torch.inference_mode()
    def feature_maps(self, rgb: torch.Tensor) -> list[torch.Tensor]:
        mean = rgb.new_tensor(self.MEAN)[:, None, None]
        std = rgb.new_tensor(self.STD)[:, None, None]
        out = self.net(pixel_values=(rgb - mean) / std, output_hidden_states=True)
        v, _, h, w = rgb.shape
        tokens = torch.cat([out.hidden_states[i][:, self.skip_tokens :] for i in DINOV3_LAYERS], dim=-1)
        return [tokens.transpose(1, 2).reshape(v, -1, h // 16, w // 16)]  # (V, 4096, h/16, w/16)


def build_encoder(name: str, weights_path: str = "", image_size: tuple[int, int] = (320, 180)) -> SceneEncoder | None:
    """The encoder called `name` (None for 'none'); ValueError for unknown names or missing weights."""
    if name == "none":
        return None
    if name == "efficientnet_lite0":
        return EfficientNetLite0Encoder(image_size)
    if name == "dinov3":
        return Dinov3Encoder(weights_path, image_size)
    raise ValueError(f"encoder: expected one of {sorted(ENCODER_DIMS)}, got {name!r}")


# ----------------------------------------------------------------------------------------------
# sampling


def sample_maps(maps: list[torch.Tensor], levels: tuple[FeatureLevel, ...], uv: torch.Tensor) -> torch.Tensor:
    """Bilinearly sample every level at pixel coordinates.

    maps: per level (V, C_l, h_l, w_l); uv: (V, N, 2) pixel coords (column, row) in the encoder image.
    Returns (V, N, sum C_l). Outside the map the border value is used (callers mask those points).
    """
    out = []
    for fmap, level in zip(maps, levels):
        h, w = fmap.shape[-2:]
        j = (uv - level.centre_offset) / level.stride  # token coordinates, token centres at integers
        # align_corners=True: -1 and +1 are the centres of the first and last tokens.
        gx = 2 * j[..., 0] / max(w - 1, 1) - 1 if w > 1 else torch.zeros_like(j[..., 0])
        gy = 2 * j[..., 1] / max(h - 1, 1) - 1 if h > 1 else torch.zeros_like(j[..., 1])
        grid = torch.stack([gx, gy], -1)[:, :, None, :].to(fmap.dtype)  # (V, N, 1, 2)
        sampled = F.grid_sample(fmap, grid, mode="bilinear", padding_mode="border", align_corners=True)
        out.append(sampled[..., 0].transpose(1, 2))  # (V, N, C_l)
    return torch.cat(out, dim=-1)


def _resize_rgb(view: RGBDView, size: tuple[int, int]) -> torch.Tensor:
    rgb = torch.from_numpy(np.ascontiguousarray(view.rgb)).permute(2, 0, 1).float() / 255.0  # (3, H, W)
    if (view.intrinsics.width, view.intrinsics.height) != size:
        rgb = F.interpolate(rgb[None], size=(size[1], size[0]), mode="bilinear", align_corners=False)[0]
    return rgb


def point_features(
    points_world: np.ndarray,
    views: tuple[RGBDView, ...],
    maps: list[torch.Tensor],
    encoder: SceneEncoder,
    depth_tolerance: float = 0.005,
) -> np.ndarray:
    """(N, 3) world points -> (N, D) float32 features averaged over the depth-consistent views."""
    from pointworld.geometry.cameras import depth_consistent, intrinsics_matrix_torch, project_points_torch

    pts = torch.from_numpy(np.asarray(points_world, dtype=np.float64))
    K = intrinsics_matrix_torch([v.intrinsics for v in views], dtype=torch.float64)
    T = torch.as_tensor(np.stack([v.T_world_cam for v in views]), dtype=torch.float64)
    uv, _ = project_points_torch(pts, K, T)  # (V, N, 2) in each view's own pixels
    # The encoder image is the view resized; pixel centres map as (u + 0.5) * scale - 0.5.
    sx = torch.tensor([encoder.image_size[0] / v.intrinsics.width for v in views], dtype=torch.float64)
    sy = torch.tensor([encoder.image_size[1] / v.intrinsics.height for v in views], dtype=torch.float64)
    uv_enc = torch.stack([(uv[..., 0] + 0.5) * sx[:, None] - 0.5, (uv[..., 1] + 0.5) * sy[:, None] - 0.5], -1)
    mask = torch.from_numpy(np.stack([depth_consistent(points_world, v, depth_tolerance) for v in views]))
    feats = sample_maps([m.float() for m in maps], encoder.levels, uv_enc.float())  # (V, N, D)
    m = mask[..., None].float()
    mean = (feats * m).sum(0) / m.sum(0).clamp_min(1.0)  # (N, D)
    return mean.numpy().astype(np.float32)


# ----------------------------------------------------------------------------------------------
# per-clip cache of feature maps


class FeatureCache:
    """Feature maps on disk: <root>/<encoder>/<clip_id>.safetensors, one tensor per level (float16)."""

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)

    def path(self, clip_id: str, encoder: str) -> Path:
        if not clip_id or any(c in clip_id for c in "/\\") or clip_id.startswith("."):
            raise ValueError(f"clip_id: cannot key the feature cache with {clip_id!r}")
        return self.root / encoder / f"{clip_id}.safetensors"

    def load(self, clip_id: str, encoder: SceneEncoder, view_names: list[str]) -> list[torch.Tensor] | None:
        from safetensors import safe_open

        from pointworld.errors import undecodable_errors
        from pointworld.model.tensor_digest import DIGEST_KEY, digest_problem, metadata_text

        path = self.path(clip_id, encoder.name)
        if not path.exists():
            return None
        try:
            with safe_open(str(path), framework="pt") as f:
                meta = f.metadata() or {}
                if json.loads(meta.get("views", "[]")) != view_names or json.loads(
                    meta.get("image_size", "[]")
                ) != list(encoder.image_size):
                    return None  # stale entry (other views or size): recompute
                maps = {f"level{i}": f.get_tensor(f"level{i}") for i in range(len(encoder.levels))}
        except (*undecodable_errors(), KeyError):
            return None  # a damaged entry (torn copy, other file): recompute it, the save replaces it
        if digest_problem(maps, meta.get(DIGEST_KEY), metadata_text(meta)):
            return None  # flipped bytes in the stored maps: recompute
        return [maps[f"level{i}"].float() for i in range(len(encoder.levels))]

    def save(self, clip_id: str, encoder: SceneEncoder, view_names: list[str], maps: list[torch.Tensor]) -> None:
        from pointworld.model.tensor_digest import DIGEST_KEY, metadata_text, save_deterministic, tensor_digest

        tensors = {f"level{i}": m.to(torch.float16).contiguous() for i, m in enumerate(maps)}
        meta = {"views": json.dumps(view_names), "image_size": json.dumps(list(encoder.image_size))}
        meta[DIGEST_KEY] = tensor_digest(tensors, metadata_text(meta))
        atomic_write_bytes(self.path(clip_id, encoder.name), save_deterministic(tensors, meta))


def view_feature_maps(
    views: tuple[RGBDView, ...], encoder: SceneEncoder, clip_id: str = "", cache: FeatureCache | None = None
) -> list[torch.Tensor]:
    """Encoder maps of all views of a clip, from the cache when present (computed and stored otherwise)."""
    names = [v.name for v in views]
    if cache is not None and clip_id:
        hit = cache.load(clip_id, encoder, names)
        if hit is not None:
            return hit
    rgb = torch.stack([_resize_rgb(v, encoder.image_size) for v in views])  # (V, 3, H, W)
    maps = [m.float() for m in encoder.feature_maps(rgb)]
    if cache is not None and clip_id:
        cache.save(clip_id, encoder, names, maps)
        maps = [m.to(torch.float16).float() for m in maps]  # same values as a later cache hit
    return maps


def fill_scene_features(
    clip: FlowClip, encoder: SceneEncoder, cache: FeatureCache | None = None, depth_tolerance: float = 0.005
) -> FlowClip:
    """A copy of `clip` whose scene.features holds (N, encoder.dim) 2D features from clip.views."""
    if not clip.views:
        raise ValueError(f"views: clip {clip.clip_id!r} has no RGB-D views to compute 2D features from")
    if clip.scene.source_points is None:
        raise ValueError(
            f"scene.source_points: clip {clip.clip_id!r} lacks world-frame positions to project into its views"
        )
    maps = view_feature_maps(clip.views, encoder, clip.clip_id, cache)
    feats = point_features(clip.scene.source_points, clip.views, maps, encoder, depth_tolerance)
    scene = dataclasses.replace(clip.scene, features=feats)
    return dataclasses.replace(clip, scene=scene)
