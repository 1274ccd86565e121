"""The one checkpoint loader: every checkpoint kind into an eval-mode model (eval, demo, plan, view).

Kinds, told apart by the safetensors metadata of the weights file (pointworld.model.inference.weights_file
finds it in a folder):
- the inference format (pointworld.model.inference.save_model, the shipped checkpoint): metadata
  'model_config', or bare weights with a config.json beside them -> PointWorldModel;
- training checkpoints (pointworld.train.checkpoint writes them): metadata 'pointworld', a JSON payload with
  format TRAIN_FORMAT, the model spec (pointworld.model.registry) and a tensor digest; weights under 'model/'
  -> any of MODEL_NAMES;
- converted release checkpoints (pointworld.model.official.convert): metadata 'official_config'.

A file that does not decode, fails its tensor digest or does not fit its config raises
pointworld.errors.CorruptFileError naming it; a whole checkpoint of another kind than the caller
asked for raises ValueError. Nothing is pickled.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

import torch
from torch import nn

from pointworld.errors import CorruptFileError, reading
from pointworld.model.inference import CONFIG_FILE, config_from_dict, weights_file
from pointworld.model.registry import model_spec, rebuild_model
from pointworld.model.tensor_digest import DIGEST_KEY, digest_problem, metadata_text, payload_text

TRAIN_FORMAT = "pointworld-train-v1"
"""The 'format' of a training checkpoint's JSON payload."""

TRAINING_RECORD = "training.json"
"""Beside the weights of the inference format (the shipped checkpoint): the run it came from, 'train_config'."""

KIND_LABELS = {"pointworld": "a PointWorld model", "gbnd": "a GBND baseline", "official": "a release model"}


def safetensors_metadata(file: str | os.PathLike) -> dict[str, str]:
    """The string metadata of a safetensors file, without reading its tensors (CorruptFileError if damaged)."""
    from safetensors import safe_open

    with reading(file, "safetensors checkpoint"):
        with safe_open(str(file), framework="pt") as f:
            return f.metadata() or {}


def read_training_meta(path: str | os.PathLike) -> dict[str, Any]:
    """The JSON payload of a training checkpoint, without its tensors. CorruptFileError if it does not decode."""
    with reading(path, "safetensors checkpoint"):
        meta = safetensors_metadata(path)
        if "pointworld" not in meta:
            raise CorruptFileError(path, "not a pointworld training checkpoint (no 'pointworld' metadata)")
        payload = json.loads(meta["pointworld"])
    if not isinstance(payload, dict) or payload.get("format") != TRAIN_FORMAT:
        got = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise CorruptFileError(path, f"unknown checkpoint format {got!r}, expected {TRAIN_FORMAT!r}")
    return payload


def read_training_tensors(path: str | os.PathLike) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """(every tensor, JSON payload) of a training checkpoint, its tensor digest checked (CorruptFileError)."""
    from safetensors.torch import load as load_bytes

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint: no such file {path}")
    meta = read_training_meta(path)
    with reading(path, "training checkpoint"):
        tensors = load_bytes(path.read_bytes())
        problem = digest_problem(tensors, meta.get(DIGEST_KEY), payload_text(meta))
    if problem:
        raise CorruptFileError(path, problem)
    return tensors, meta


def load_trained_model(path: str | os.PathLike, device: str | torch.device = "cpu",
                       expect: str | None = None) -> tuple[nn.Module, dict[str, Any]]:  # fmt: skip
    """(model in eval mode on `device`, checkpoint meta) from any checkpoint kind: a file or a run folder.

    meta holds 'model' (the spec {'name', 'config'}) and 'step' (None outside training checkpoints), plus
    the rest of a training checkpoint's payload ('train_config', ...). expect: a model name
    ('pointworld', 'gbnd', 'official'); a checkpoint of another model raises ValueError before its
    tensors are read.
    """
    file = weights_file(path)
    header = safetensors_metadata(file)
    if "official_config" in header:  # a converted release checkpoint (pointworld convert official, issue 12)
        _check_kind(file, "official", expect)
        from pointworld.model.official.convert import load_converted

        official = load_converted(file, device)
        return official, {"model": {"name": "official", "config": dataclasses.asdict(official.cfg)}, "step": None}
    if "pointworld" in header:
        meta = read_training_meta(file)
        with reading(file, "training checkpoint's model spec"):
            name = (meta.get("model") or {}).get("name")
        _check_kind(file, name, expect)
        return _load_training_checkpoint(file, device)
    _check_kind(file, "pointworld", expect)
    model = _load_inference_format(file, header)
    meta = {"model": model_spec("pointworld", model.cfg), "step": None}
    train_config = _recorded_train_config(file)
    if train_config is not None:  # eval then preprocesses as the run did, as the viewer does
        meta["train_config"] = train_config
    return model.to(device).eval(), meta


def checkpoint_train_config(path: str | os.PathLike) -> dict[str, Any] | None:
    """The training config (a TrainConfig as a dict) a checkpoint records, without loading its tensors: a
    training checkpoint's payload, else the training.json beside the inference format; None when neither
    has one (pointworld.config.run_preprocess_config then gives Table 1)."""
    file = weights_file(path)
    if "pointworld" in safetensors_metadata(file):
        return read_training_meta(file).get("train_config")
    return _recorded_train_config(file)


def _recorded_train_config(weights: Path) -> dict[str, Any] | None:
    record = weights.parent / TRAINING_RECORD
    if not record.is_file():
        return None
    with reading(record, "training record"):  # damaged: CorruptFileError naming it (issue 15)
        return json.loads(record.read_text(encoding="utf-8")).get("train_config")


def _check_kind(file: Path, name: str | None, expect: str | None) -> None:
    if expect is not None and name != expect:
        raise ValueError(f"checkpoint: {file} holds a {name!r} model, not {KIND_LABELS.get(expect, expect)}")


def _load_training_checkpoint(file: Path, device: str | torch.device) -> tuple[nn.Module, dict[str, Any]]:
    tensors, meta = read_training_tensors(file)
    with reading(file, "training checkpoint's model spec"):
        model = rebuild_model(meta["model"])
    state = {k[len("model/") :]: v for k, v in tensors.items() if k.startswith("model/")}
    try:
        model.load_state_dict(state)
    except RuntimeError as exc:  # missing, unexpected or mis-shaped tensors: not this spec's weights
        raise CorruptFileError(file, f"weights do not fit its model spec ({_first_line(exc)})") from exc
    return model.to(device).eval(), meta


def _load_inference_format(weights: Path, meta: dict[str, str]) -> nn.Module:
    """A PointWorldModel from save_model's format: config in the metadata, else in config.json beside."""
    from safetensors.torch import load_file

    from pointworld.model.pointworld import PointWorldModel

    config_path = weights.parent / CONFIG_FILE
    if "model_config" in meta:
        with reading(weights, "model checkpoint's model_config metadata"):
            cfg_data = json.loads(meta["model_config"])
    elif config_path.is_file():
        with reading(config_path, "model config JSON"):
            cfg_data = json.loads(config_path.read_text(encoding="utf-8"))
    else:
        raise CorruptFileError(weights, f"no model config in its metadata and no {CONFIG_FILE} beside it")
    with reading(weights, "model checkpoint's config"):
        model = PointWorldModel(config_from_dict(cfg_data))
    with reading(weights, "safetensors checkpoint"):
        tensors = load_file(str(weights), device="cpu")
    problem = digest_problem(tensors, meta.get(DIGEST_KEY), metadata_text(meta))
    if problem:
        raise CorruptFileError(weights, problem)
    try:
        missing, unexpected = model.load_state_dict(tensors, strict=False)
    except RuntimeError as exc:  # shape mismatches: weights of another model
        raise CorruptFileError(weights, f"weights do not fit the config ({str(exc).splitlines()[-1].strip()})") from exc
    if missing or unexpected:
        raise CorruptFileError(
            weights, f"weights do not match the config (missing {missing[:5]}, unexpected {unexpected[:5]})"
        )
    return model


def _first_line(exc: BaseException) -> str:
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    return " ".join(lines[:2])[:300]
