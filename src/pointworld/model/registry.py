"""Building world models by name from JSON-able configs (what checkpoints store), and back.

Names: 'pointworld' (PointWorldModel with a ModelConfig, from MODEL_PRESETS[preset]) and 'gbnd' (GBND
with a GBNDConfig). Every model maps a PackedBatch to (positions (H, sum N, 3), log_variance (H, sum N)).
Training builds fresh models here; pointworld.model.checkpoints rebuilds them from a checkpoint's spec.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from torch import nn

from pointworld.config import MODEL_NAMES, GBNDConfig, config_from_dict, model_preset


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
    """The config dataclass of model `name`."""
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
    """A fresh model of the architecture a model_spec describes (unknown config keys raise ValueError)."""
    cfg = config_from_dict(model_config_class(spec["name"]), spec["config"])
    return build_model(spec["name"], cfg)
