"""Building world models by name from JSON-able configs (what checkpoints store), and back.

Names: 'pointworld' (PointWorldModel with a ModelConfig, from MODEL_PRESETS[preset]) and 'gbnd' (GBND
with a GBNDConfig). Every model maps a PackedBatch to (positions (H, sum N, 3), log_variance (H, sum N)).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import torch
from torch import nn

from pointworld.config import GBNDConfig, config_from_dict, model_preset

MODEL_NAMES: tuple[str, ...] = ("pointworld", "gbnd")


def default_model_config(name: str, preset: str = "tiny", horizon: int = 10) -> Any:
    """The config a fresh model of `name` gets: MODEL_PRESETS[preset] for pointworld, GBNDConfig for gbnd."""
    if name == "gbnd":
        return GBNDConfig(horizon=horizon)
    if name == "pointworld":
        cfg = model_preset(preset)
        if getattr(cfg, "horizon", horizon) != horizon:
            cfg = dataclasses.replace(cfg, horizon=horizon)
        return cfg
    raise ValueError(f"model: expected one of {MODEL_NAMES}, got {name!r}")


def build_model(name: str, cfg: Any) -> nn.Module:
    """A fresh (randomly initialised, under the caller's torch seed) model `name` with config `cfg`."""
    if name == "gbnd":
        from pointworld.model.baselines import GBND

        return GBND(cfg)
    if name == "pointworld":
        from pointworld.model.pointworld import PointWorldModel

        return PointWorldModel(cfg)
    raise ValueError(f"model: expected one of {MODEL_NAMES}, got {name!r}")


def model_config_class(name: str) -> type:
    if name == "gbnd":
        return GBNDConfig
    if name == "pointworld":
        from pointworld.config import ModelConfig

        return ModelConfig
    raise ValueError(f"model: expected one of {MODEL_NAMES}, got {name!r}")


def model_spec(name: str, cfg: Any) -> dict[str, Any]:
    """JSON-able {'name', 'config'} that rebuild_model turns back into the same architecture."""
    return {"name": name, "config": dataclasses.asdict(cfg)}


def rebuild_model(spec: dict[str, Any]) -> nn.Module:
    cfg = config_from_dict(model_config_class(spec["name"]), spec["config"])
    return build_model(spec["name"], cfg)


def resolve_checkpoint(path: str | Path) -> Path:
    """A checkpoint file, or a run folder (its model.safetensors, else its newest training checkpoint)."""
    from pointworld.model.inference import weights_file

    return weights_file(path)


def load_trained_model(path: str | Path, device: str | torch.device = "cpu") -> tuple[nn.Module, dict[str, Any]]:
    """(model in eval mode on `device`, checkpoint meta) from a checkpoint file or run folder.

    Reads training checkpoints (pointworld.train.checkpoint) and the inference format that
    pointworld.model.inference.save_model writes (the shipped checkpoint); for the latter meta holds only
    'model' (the spec) and 'step' (None).
    """
    from safetensors import safe_open

    from pointworld.errors import CorruptFileError, reading
    from pointworld.train.checkpoint import load_checkpoint

    file = resolve_checkpoint(path)
    with reading(file, "safetensors checkpoint"):
        with safe_open(str(file), framework="pt") as f:
            header = f.metadata() or {}
    if "official_config" in header:  # a converted release checkpoint (pointworld convert official, issue 12)
        from pointworld.model.official.convert import load_converted

        official = load_converted(file, device)
        return official, {"model": {"name": "official", "config": dataclasses.asdict(official.cfg)}, "step": None}
    if "pointworld" not in header and "model_config" in header:
        from pointworld.model.inference import load_model

        model = load_model(file, device)
        return model, {"model": model_spec("pointworld", model.cfg), "step": None}
    model_state, _, meta = load_checkpoint(file)
    with reading(file, "training checkpoint's model spec"):
        model = rebuild_model(meta["model"])
    try:
        model.load_state_dict(model_state)
    except RuntimeError as exc:  # missing, unexpected or mis-shaped tensors: not this spec's weights
        raise CorruptFileError(file, f"weights do not fit its model spec ({_first_line(exc)})") from exc
    return model.to(device).eval(), meta


def _first_line(exc: BaseException) -> str:
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    return " ".join(lines[:2])[:300]
