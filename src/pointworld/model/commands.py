"""`pointworld model ...` commands: `info` reports a preset's size and stage layout."""

from __future__ import annotations

import argparse
import dataclasses

from pointworld.config import ENCODER_DIMS, MODEL_PRESETS, model_preset
from pointworld.reporting import emit


def model_info(preset: str, encoder: str = "none") -> dict:
    """Parameter counts and stage layout of a preset (built on the meta device: no memory, no time)."""
    import torch

    from pointworld.model.pointworld import PointWorldModel, count_parameters

    cfg = model_preset(preset)
    if encoder not in ENCODER_DIMS:
        raise ValueError(f"encoder: expected one of {sorted(ENCODER_DIMS)}, got {encoder!r}")
    cfg = dataclasses.replace(cfg, encoder=encoder)
    with torch.device("meta"):
        model = PointWorldModel(cfg)
    backbone = count_parameters(model.backbone)
    head = count_parameters(model.head)
    total = count_parameters(model)
    stages = {
        "encoder": [
            {"depth": d, "channels": c, "heads": h, "stride": s, "patch_size": p}
            for d, c, h, s, p in zip(
                cfg.enc_depths, cfg.enc_channels, cfg.enc_heads, cfg.enc_strides, cfg.enc_patch_size
            )
        ],  # fmt: skip
        "decoder": [
            {"depth": d, "channels": c, "heads": h, "patch_size": p}
            for d, c, h, p in zip(cfg.dec_depths, cfg.dec_channels, cfg.dec_heads, cfg.dec_patch_size)
        ],
    }
    return {
        "preset": preset,
        "params": total,
        "params_millions": round(total / 1e6, 2),
        "backbone_params": backbone,
        "head_params": head,
        "embedding_params": total - backbone - head,
        "stages": stages,
        "grid_size": cfg.grid_size,
        "horizon": cfg.horizon,
        "encoder": encoder,
        "orders": list(cfg.orders),
        "mlp_ratio": cfg.mlp_ratio,
    }


def _info(args: argparse.Namespace) -> int:
    emit(model_info(args.preset, args.encoder), args.json)
    return 0


def register(sub) -> None:
    p = sub.add_parser("model", help="world model utilities (PTv3 backbone + PointWorld head)")
    msub = p.add_subparsers(dest="model_command", metavar="SUBCOMMAND")
    msub.required = True
    info = msub.add_parser("info", help="parameter count and stage layout of a model preset")
    info.add_argument("--preset", default="tiny", choices=sorted(MODEL_PRESETS))
    info.add_argument("--encoder", default="none", choices=sorted(ENCODER_DIMS))
    info.add_argument("--json", action="store_true", help="print one JSON object")
    info.set_defaults(func=_info)
