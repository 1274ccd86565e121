"""Configuration of the released PointWorld architecture, and the PTv3 sizes the release names.

The release builds its backbone from a named size (`ptv3_size`) and a decoder width (`predictor_dim`),
where the size's stage list may say "channels" for "the decoder width". Attention heads are not visible
in a state dict, so a checkpoint whose size name is not in PTV3_SIZES cannot be rebuilt and is refused.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from pointworld.config import ModelConfig

CHANNELS = "channels"

# Sizes of the release's ptv3/ptv3_arch.yaml (small / base / large), plus the reduced size of the test
# fixture ("fixture_tiny", tests/fixtures/official/README.md). Strides are 2 and patch sizes the
# checkpoint's `ptv3_patch_size` at every stage in all of them.
PTV3_SIZES: dict[str, dict[str, Any]] = {
    "small": dict(
        channels_max=128,
        enc_depths=(2, 2, 2, 6, 2), enc_channels=(CHANNELS, CHANNELS, 128, 256, 512), enc_heads=(2, 4, 8, 16, 32),
        dec_depths=(2, 2, 2, 2), dec_channels=(CHANNELS, CHANNELS, 128, 256), dec_heads=(4, 4, 8, 16),
    ),
    "base": dict(
        channels_max=256,
        enc_depths=(4, 4, 4, 8, 8, 12, 4), enc_channels=(CHANNELS, CHANNELS, CHANNELS, 384, 384, 512, 768),
        enc_heads=(4, 4, 4, 8, 8, 16, 24),
        dec_depths=(2, 2, 2, 2, 2, 2), dec_channels=(CHANNELS, CHANNELS, 256, 384, 384, 512),
        dec_heads=(4, 4, 4, 8, 8, 16),
    ),
    "large": dict(
        channels_eq=256,
        enc_depths=(4, 4, 8, 8, 12, 12, 4), enc_channels=(256, 384, 384, 512, 512, 768, 1024),
        enc_heads=(8, 12, 12, 16, 16, 24, 32),
        dec_depths=(4, 4, 4, 4, 4, 4), dec_channels=(256, 384, 384, 512, 512, 768), dec_heads=(8, 12, 12, 16, 16, 24),
    ),
    "fixture_tiny": dict(
        channels_max=32,
        enc_depths=(1, 1, 1, 2, 1), enc_channels=(32, 32, 48, 64, 96), enc_heads=(2, 2, 3, 4, 6),
        dec_depths=(1, 1, 1, 1), dec_channels=(32, 32, 48, 64), dec_heads=(2, 2, 3, 4),
    ),
}  # fmt: skip

# The DINOv3 ViT-L/16 the release hard-wires (facebookresearch/dinov3 `dinov3_vitl16`).
VITL16 = dict(vit_embed_dim=1024, vit_depth=24, vit_heads=16)


@dataclass(frozen=True)
class OfficialConfig:
    """The released PointWorld model (BaseModel of NVlabs/PointWorld). Stage tuples run fine to coarse."""

    ptv3_size: str = "small"
    """Name of the PTv3 size in PTV3_SIZES the checkpoint was built with."""
    predictor_dim: int = 128
    """Width of the point tokens (scene/robot encoders, PTv3 input and output, FiLM)."""
    enc_depths: tuple[int, ...] = (2, 2, 2, 6, 2)
    """PTv3 blocks per encoder stage."""
    enc_channels: tuple[int, ...] = (128, 128, 128, 256, 512)
    """PTv3 width per encoder stage."""
    enc_heads: tuple[int, ...] = (2, 4, 8, 16, 32)
    """Attention heads per encoder stage."""
    dec_depths: tuple[int, ...] = (2, 2, 2, 2)
    """PTv3 blocks per decoder stage (one fewer stage than the encoder)."""
    dec_channels: tuple[int, ...] = (128, 128, 128, 256)
    """PTv3 width per decoder stage."""
    dec_heads: tuple[int, ...] = (4, 4, 8, 16)
    """Attention heads per decoder stage."""
    patch_size: int = 256
    """Serialized-attention patch size, the same at every stage (`ptv3_patch_size`)."""
    grid_size: float = 0.015
    """PTv3 voxel size at full resolution, metres."""
    depth_threshold: float = 0.003
    """A view sees a point if its depth lies within [-threshold/2, +threshold] of the depth image, metres."""
    horizon: int = 10
    """Predicted steps H (T = H + 1 frames; the release fixes 10)."""
    scene_feature_dim: int = 31
    """Raw scene feature width: xyz 3, rgb 3, normal 3, gripper open per frame T, distance to robot per frame T."""
    robot_feature_dim: int = 16
    """Raw robot feature width: xyz 3, colour 3, normal 3, gripper open 1, velocity 3, acceleration 3."""
    head_hidden: int = 128
    """Hidden width of the displacement and log-variance MLP heads."""
    domains: tuple[str, ...] = ("droid",)
    """Domains with normalisation statistics, in the order of the statistics buffers' first axis."""
    vit_embed_dim: int = 1024
    """DINOv3 width."""
    vit_depth: int = 24
    """DINOv3 blocks."""
    vit_heads: int = 16
    """DINOv3 attention heads."""
    vit_patch_size: int = 16
    """DINOv3 patch size, pixels."""
    vit_storage_tokens: int = 4
    """DINOv3 storage (register) tokens between the class token and the patch tokens."""
    vit_layers: tuple[int, ...] = (4, 11, 17, 23)
    """DINOv3 blocks whose (normed) patch tokens are concatenated as the 2D feature."""
    vit_rope_base: float = 100.0
    """Base of DINOv3's rotary position periods."""
    vit_ffn_ratio: float = 4.0
    """DINOv3 MLP hidden width relative to its width."""
    vit_norm_eps: float = 1e-5
    """Epsilon of DINOv3's LayerNorms ('layernormbf16')."""

    @property
    def frames(self) -> int:
        return self.horizon + 1

    def backbone_config(self) -> ModelConfig:
        """Our PTv3's config with the same stages (the parts both implementations share)."""
        n = len(self.enc_depths)
        return ModelConfig(
            grid_size=self.grid_size, horizon=self.horizon,
            enc_depths=self.enc_depths, enc_channels=self.enc_channels, enc_heads=self.enc_heads,
            enc_strides=(1,) + (2,) * (n - 1), enc_patch_size=(self.patch_size,) * n,
            dec_depths=self.dec_depths, dec_channels=self.dec_channels, dec_heads=self.dec_heads,
            dec_patch_size=(self.patch_size,) * (n - 1), mlp_ratio=4.0, qkv_bias=True, drop_path=0.3,
            orders=("z", "z-trans", "hilbert", "hilbert-trans"), shuffle_orders=False, pool_reduce="max",
        )  # fmt: skip


def official_config(ptv3_size: str, predictor_dim: int, patch_size: int, **fields: Any) -> OfficialConfig:
    """The OfficialConfig of a named release size, resolving "channels" to `predictor_dim`."""
    if ptv3_size not in PTV3_SIZES:
        raise ValueError(f"ptv3_size: unknown size {ptv3_size!r}; known: {sorted(PTV3_SIZES)}")
    size = PTV3_SIZES[ptv3_size]
    if "channels_max" in size and predictor_dim > size["channels_max"]:
        raise ValueError(
            f"predictor_dim: size {ptv3_size!r} allows at most {size['channels_max']}, got {predictor_dim}"
        )
    if "channels_eq" in size and predictor_dim != size["channels_eq"]:
        raise ValueError(f"predictor_dim: size {ptv3_size!r} needs {size['channels_eq']}, got {predictor_dim}")

    def resolve(items: tuple) -> tuple[int, ...]:
        return tuple(predictor_dim if v == CHANNELS else int(v) for v in items)

    return OfficialConfig(
        ptv3_size=ptv3_size, predictor_dim=predictor_dim, patch_size=patch_size,
        enc_depths=size["enc_depths"], enc_channels=resolve(size["enc_channels"]), enc_heads=size["enc_heads"],
        dec_depths=size["dec_depths"], dec_channels=resolve(size["dec_channels"]), dec_heads=size["dec_heads"],
        **fields,
    )  # fmt: skip


def config_to_dict(cfg: OfficialConfig) -> dict[str, Any]:
    return dataclasses.asdict(cfg)


def config_from_dict(data: dict[str, Any]) -> OfficialConfig:
    """The OfficialConfig of a JSON dict (lists back to tuples); unknown fields are an error."""
    names = {f.name for f in dataclasses.fields(OfficialConfig)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"official config: unknown fields {unknown}")
    return OfficialConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})
