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

from pointworld.config import GBNDConfig

MODEL_NAMES: tuple[str, ...] = ("pointworld", "gbnd")


def _tuples(value: Any) -> Any:
    return tuple(_tuples(v) for v in value) if isinstance(value, list) else value


def config_from_dict(cls: type, data: dict[str, Any]) -> Any:
    """Rebuild a (possibly nested) frozen dataclass config from dataclasses.asdict output."""
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(data) - set(names)
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown fields {sorted(unknown)}")
    kwargs = {}
    for name, value in data.items():
        f = names[name]
        default = f.default if f.default is not dataclasses.MISSING else None
        if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
            default = f.default_factory()  # type: ignore[misc]
        if dataclasses.is_dataclass(default) and isinstance(value, dict):
            kwargs[name] = config_from_dict(type(default), value)
        else:
            kwargs[name] = _tuples(value)
    return cls(**kwargs)


def default_model_config(name: str, preset: str = "tiny", horizon: int = 10) -> Any:
    """The config a fresh model of `name` gets: MODEL_PRESETS[preset] for pointworld, GBNDConfig for gbnd."""
    if name == "gbnd":
        return GBNDConfig(horizon=horizon)
    if name == "pointworld":
        from pointworld.config import MODEL_PRESETS  # the MODEL helper's section

        if preset not in MODEL_PRESETS:
            raise ValueError(f"preset: expected one of {sorted(MODEL_PRESETS)}, got {preset!r}")
        cfg = MODEL_PRESETS[preset]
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
    from pointworld.train.checkpoint import latest_checkpoint

    path = Path(path)
    if path.is_dir():
        if (path / "model.safetensors").is_file():
            return path / "model.safetensors"
        latest = latest_checkpoint(path / "checkpoints")
        if latest is None:
            raise FileNotFoundError(f"checkpoint: run folder {path} has no model.safetensors or checkpoints/")
        return latest
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint: no such file or folder {path}")
    return path


def load_trained_model(path: str | Path, device: str | torch.device = "cpu") -> tuple[nn.Module, dict[str, Any]]:
    """(model in eval mode on `device`, checkpoint meta) from a checkpoint file or run folder."""
    from pointworld.train.checkpoint import load_checkpoint

    model_state, _, meta = load_checkpoint(resolve_checkpoint(path))
    model = rebuild_model(meta["model"])
    model.load_state_dict(model_state)
    return model.to(device).eval(), meta
