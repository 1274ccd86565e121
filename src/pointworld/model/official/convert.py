"""Reading a released PointWorld checkpoint without running pickled code, and writing ours.

A release checkpoint is a `torch.save` dict: 'model' (state dict, DINOv3 included), 'optimizer', 'args'
(an argparse.Namespace, holding a set), counters, 'checkpoint_schema_version' (1), 'model_contract'
(the architecture choices) and 'data_contract' (the domains). It is read with
`torch.load(weights_only=True)` allowing only argparse.Namespace and set beyond the defaults, so a file
that pickles anything else is refused before any of it runs.
The conversion refuses, naming the problem, and writes nothing when: the schema version or a contract
field is unknown, the size is not one whose attention heads we know, a state-dict key is unknown or
missing, or a tensor's shape does not fit the architecture the contract describes.
Output: a folder with `model.safetensors` (our parameter names; the OfficialConfig JSON rides in its
metadata under 'official_config') and `config.json` (the same config plus the source contracts).
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import re
import zipfile
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open

from pointworld.atomic import atomic_write_bytes, atomic_write_text
from pointworld.errors import CorruptFileError, reading
from pointworld.model.official.config import (
    PTV3_SIZES,
    OfficialConfig,
    config_from_dict,
    config_to_dict,
    official_config,
)
from pointworld.model.official.model import OfficialPointWorld
from pointworld.model.tensor_digest import DIGEST_KEY, digest_problem, metadata_text, save_deterministic, tensor_digest

SCHEMA_VERSION = 1
TOP_LEVEL_KEYS = {"model", "optimizer", "args", "exp_name", "wandb_id", "batch_count", "epoch_count", "sample_count",
                  "checkpoint_schema_version", "model_contract", "data_contract"}  # fmt: skip
MODEL_CONTRACT_KEYS = {"ptv3_size", "ptv3_patch_size", "predictor_dim", "max_scene_points", "max_robot_points",
                       "grid_size", "depth_threshold", "norm_stats_path", "train_min_num_cameras",
                       "train_max_num_cameras", "eval_min_num_cameras", "eval_max_num_cameras"}  # fmt: skip
# Published schema-1 checkpoints predate the camera-count fields (the release fills them with defaults).
OPTIONAL_CONTRACT_KEYS = {
    "train_min_num_cameras",
    "train_max_num_cameras",
    "eval_min_num_cameras",
    "eval_max_num_cameras",
}
DATA_CONTRACT_KEYS = {"domains"}
KNOWN_DOMAINS = {"droid", "behavior"}
ALLOWED_GLOBALS = [argparse.Namespace, set]
WEIGHTS_FILE, CONFIG_FILE, META_KEY = "model.safetensors", "config.json", "official_config"
VIT_LAYERS = (4, 11, 17, 23)  # hard-wired by the release

_P = "dynamics_predictor.predictor_model."
_BLOCK = {"cpe.0.weight": "cpe_conv.weight", "cpe.0.bias": "cpe_conv.bias", "cpe.1.": "cpe_linear.",
          "cpe.2.": "cpe_norm.", "norm1.0.": "norm1.", "norm2.0.": "norm2.", "attn.qkv.": "attn.qkv.",
          "attn.proj.": "attn.proj.", "mlp.0.fc1.": "fc1.", "mlp.0.fc2.": "fc2."}  # fmt: skip
_UP = {"proj.0.": "proj.", "proj.1.": "norm.", "proj_skip.0.": "proj_skip.", "proj_skip.1.": "norm_skip."}
_PREFIX = {
    "scene_feature_encoder.scene_encoder.dinov3.": "vit.",
    "scene_feature_encoder.scene_encoder.feat_proj.": "image_proj.",
    "scene_feature_encoder.scene_raw_feat_proj.": "scene_raw_proj.",
    "scene_feature_encoder.scene_encoder_norm.": "image_norm.",
    "scene_feature_encoder.scene_raw_norm.": "scene_raw_norm.",
    "scene_feature_encoder.scene_proj.": "scene_fuse.",
    "robot_proj.fc1.": "robot_fc1.", "robot_proj.fc2.": "robot_fc2.",
    "time_embed.mlp.0.": "time_fc1.", "time_embed.mlp.2.": "time_fc2.",
    _P + "embedding.stem.linear.": "stem_linear.", _P + "embedding.stem.norm.": "stem_norm.",
    "dynamics_predictor.dynamics_head.0.fc1.": "disp_fc1.", "dynamics_predictor.dynamics_head.0.fc2.": "disp_fc2.",
    "dynamics_predictor.dynamics_head.1.": "disp_out.",
    "dynamics_predictor.log_var_head.0.fc1.": "logvar_fc1.", "dynamics_predictor.log_var_head.0.fc2.": "logvar_fc2.",
    "dynamics_predictor.log_var_head.1.": "logvar_out.",
}  # fmt: skip
_EXACT = {
    "robot_type_emb": "robot_type_emb", "time_steps": "time_steps",
    "norm_stats_per_step_mean": "step_mean", "norm_stats_per_step_var": "step_var",
    "robot_norm_mean": "robot_mean", "robot_norm_var": "robot_var",
    "scene_norm_mean": "scene_mean", "scene_norm_var": "scene_var",
    "dynamics_predictor.skip_film_gamma": "skip_film_gamma", "dynamics_predictor.skip_film_beta": "skip_film_beta",
    "dynamics_predictor.robot_film_gamma": "robot_film_gamma", "dynamics_predictor.robot_film_beta": "robot_film_beta",
}  # fmt: skip
_ENC = re.compile(re.escape(_P) + r"enc\.enc(\d+)\.(block(\d+)|down)\.(.+)$")
_DEC = re.compile(re.escape(_P) + r"dec\.dec(\d+)\.(block(\d+)|up)\.(.+)$")


class CheckpointError(ValueError):
    """A checkpoint this converter refuses (the message says what and why)."""


def _sub(rest: str, table: dict[str, str]) -> str | None:
    for old, new in table.items():
        if rest == old or (old.endswith(".") and rest.startswith(old)):
            return new + rest[len(old) :] if old.endswith(".") else new
    return None


def map_key(name: str) -> str | None:
    """Our parameter name of a release state-dict key, or None if the key is not one we know."""
    if name in _EXACT:
        return _EXACT[name]
    for old, new in _PREFIX.items():
        if name.startswith(old):
            return new + name[len(old) :]
    for pattern, kind in ((_ENC, "enc"), (_DEC, "dec")):
        m = pattern.match(name)
        if not m:
            continue
        stage, part, block, rest = int(m.group(1)), m.group(2), m.group(3), m.group(4)
        if block is not None:
            sub = _sub(rest, _BLOCK)
            return None if sub is None else f"backbone.{kind}_blocks.{stage}.{block}.{sub}"
        if part == "down" and stage > 0 and rest in ("proj.weight", "proj.bias", "norm.0.weight", "norm.0.bias"):
            return f"backbone.enc_pool.{stage - 1}." + rest.replace("norm.0.", "norm.")
        if part == "up":
            sub = _sub(rest, _UP)
            return None if sub is None else f"backbone.dec_unpool.{stage}.{sub}"
    return None


def map_tensor(our_name: str, value: torch.Tensor) -> torch.Tensor:
    """Release layout -> ours: spconv kernels (C_out, 3, 3, 3, C_in) -> (27, C_in, C_out); FiLM (1, 1, C) -> (1, C)."""
    if our_name.endswith("cpe_conv.weight"):
        if value.ndim != 5 or value.shape[1:4] != (3, 3, 3):
            raise CheckpointError(
                f"{our_name}: expected a (C_out, 3, 3, 3, C_in) spconv kernel, got {tuple(value.shape)}"
            )
        return value.permute(1, 2, 3, 4, 0).reshape(27, value.shape[4], value.shape[0]).contiguous()
    if "_film_" in our_name:
        if value.ndim != 3 or value.shape[:2] != (1, 1):
            raise CheckpointError(f"{our_name}: expected a (1, 1, C) FiLM parameter, got {tuple(value.shape)}")
        return value.reshape(1, -1).contiguous()
    return value.contiguous()


def load_release_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """The checkpoint dict, unpickled with weights_only=True (only Namespace and set allowed besides)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint: no file {path}")
    if not zipfile.is_zipfile(path):  # torch.save writes a zip archive; anything else is not a release file
        raise CheckpointError(f"checkpoint: {path} is not a readable torch.save file (not a zip archive)")
    try:
        with torch.serialization.safe_globals(ALLOWED_GLOBALS):
            # mmap: tensors stay in the file until used (a large checkpoint with its optimizer state is ~13 GB)
            ckpt = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except pickle.UnpicklingError as exc:
        first = str(exc).strip().splitlines()
        detail = next((line for line in first if "GLOBAL" in line or "Unsupported" in line), first[-1] if first else "")
        raise CheckpointError(
            f"checkpoint: {path} pickles an object outside the allowed types (argparse.Namespace, set, tensors, "
            f"containers); refusing to load it. torch says: {detail.strip()}"
        ) from None
    except (RuntimeError, EOFError, OSError) as exc:
        raise CheckpointError(f"checkpoint: {path} is not a readable torch.save file ({exc})") from None
    if not isinstance(ckpt, dict) or not isinstance(ckpt.get("model"), dict):
        raise CheckpointError(f"checkpoint: {path} is not a PointWorld release checkpoint (no 'model' state dict)")
    return ckpt


def _contracts(ckpt: dict[str, Any]) -> tuple[dict[str, Any], list[str]]:
    unknown = sorted(set(ckpt) - TOP_LEVEL_KEYS)
    if unknown:
        raise CheckpointError(
            f"checkpoint: unknown top-level keys {unknown}; this converter knows {sorted(TOP_LEVEL_KEYS)}"
        )
    version = ckpt.get("checkpoint_schema_version")
    if version != SCHEMA_VERSION:
        raise CheckpointError(f"checkpoint_schema_version: expected {SCHEMA_VERSION}, got {version!r}")
    model_c, data_c = ckpt.get("model_contract"), ckpt.get("data_contract")
    if not isinstance(model_c, dict) or not isinstance(data_c, dict):
        raise CheckpointError("model_contract/data_contract: missing; not a schema-1 release checkpoint")
    extra = sorted(set(model_c) - MODEL_CONTRACT_KEYS)
    missing = sorted(MODEL_CONTRACT_KEYS - OPTIONAL_CONTRACT_KEYS - set(model_c))
    if extra or missing:
        raise CheckpointError(f"model_contract: unknown fields {extra}, missing fields {missing}")
    if set(data_c) != DATA_CONTRACT_KEYS:
        raise CheckpointError(f"data_contract: expected fields {sorted(DATA_CONTRACT_KEYS)}, got {sorted(data_c)}")
    domains = list(data_c["domains"])
    if not domains or not set(domains) <= KNOWN_DOMAINS:
        raise CheckpointError(
            f"data_contract.domains: expected a non-empty subset of {sorted(KNOWN_DOMAINS)}, got {domains}"
        )
    if model_c["ptv3_size"] not in PTV3_SIZES:
        raise CheckpointError(
            f"model_contract.ptv3_size: unknown size {model_c['ptv3_size']!r} (attention heads are not in the "
            "weights); "
            f"known: {sorted(PTV3_SIZES)}"
        )
    return model_c, domains


def release_config(ckpt: dict[str, Any]) -> OfficialConfig:
    """The OfficialConfig a checkpoint's contracts and tensor shapes describe."""
    model_c, domains = _contracts(ckpt)
    sd = ckpt["model"]

    def shape(key: str) -> tuple[int, ...]:
        if key not in sd or not isinstance(sd[key], torch.Tensor):
            raise CheckpointError(f"model.{key}: missing from the state dict")
        return tuple(sd[key].shape)

    vit = "scene_feature_encoder.scene_encoder.dinov3."
    dim = shape(vit + "cls_token")[-1]
    depth = len({k.split(".")[4] for k in sd if k.startswith(vit + "blocks.")})
    head_dim = 4 * shape(vit + "rope_embed.periods")[0]
    if head_dim == 0 or dim % head_dim:
        raise CheckpointError(f"model.{vit}rope_embed.periods: head dim {head_dim} does not divide width {dim}")
    proj_in = shape(vit.replace("dinov3.", "") + "feat_proj.weight")[1]
    if proj_in != dim * len(VIT_LAYERS):
        raise CheckpointError(
            f"model.feat_proj.weight: expected {dim * len(VIT_LAYERS)} inputs (4 layers x {dim}), got {proj_in}"
        )
    step = shape("norm_stats_per_step_mean")
    if step[0] != len(domains):
        raise CheckpointError(
            f"model.norm_stats_per_step_mean: {step[0]} domains of statistics, contract names {domains}"
        )
    try:
        return official_config(
            str(model_c["ptv3_size"]), int(model_c["predictor_dim"]), int(model_c["ptv3_patch_size"]),
            grid_size=float(model_c["grid_size"]), depth_threshold=float(model_c["depth_threshold"]),
            horizon=step[1] - 1, scene_feature_dim=shape("scene_norm_mean")[1],
            robot_feature_dim=shape("robot_norm_mean")[1], domains=tuple(domains),
            vit_embed_dim=dim, vit_depth=depth, vit_heads=dim // head_dim,
            vit_storage_tokens=shape(vit + "storage_tokens")[1], vit_layers=VIT_LAYERS,
        )  # fmt: skip
    except ValueError as exc:
        raise CheckpointError(f"model_contract: {exc}") from None


def convert_state_dict(ckpt: dict[str, Any], cfg: OfficialConfig) -> dict[str, torch.Tensor]:
    """Our state dict for the release state dict, checked key by key and shape by shape."""
    with torch.device("meta"):  # shapes only: no memory for a 1B-parameter model
        expected = OfficialPointWorld(cfg).state_dict()
    out: dict[str, torch.Tensor] = {}
    unknown = []
    for name, value in ckpt["model"].items():
        ours = map_key(name)
        if ours is None or ours not in expected:
            unknown.append(name)
            continue
        if not isinstance(value, torch.Tensor):
            raise CheckpointError(f"model.{name}: expected a tensor, got {type(value).__name__}")
        value = map_tensor(ours, value)
        if tuple(value.shape) != tuple(expected[ours].shape):
            raise CheckpointError(
                f"model.{name}: shape {tuple(ckpt['model'][name].shape)} does not fit the contract's architecture "
                f"(expects {tuple(expected[ours].shape)} for {ours})"
            )
        out[ours] = value.to(dtype=expected[ours].dtype)
    if unknown:
        raise CheckpointError(f"model: {len(unknown)} unknown state-dict keys, e.g. {unknown[:5]}")
    missing = sorted(set(expected) - set(out))
    if missing:
        raise CheckpointError(f"model: {len(missing)} state-dict entries missing, e.g. {missing[:5]}")
    return out


def convert_checkpoint(path: str | os.PathLike, out_dir: str | os.PathLike) -> Path:
    """Convert a release checkpoint into out_dir (model.safetensors + config.json). Nothing is written on refusal."""
    ckpt = load_release_checkpoint(path)
    cfg = release_config(ckpt)
    state = convert_state_dict(ckpt, cfg)
    cfg_json = json.dumps(config_to_dict(cfg), sort_keys=True)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    # The tensor digest lets the loader find flipped bytes safetensors itself does not check (issue 15).
    meta = {META_KEY: cfg_json}
    meta[DIGEST_KEY] = tensor_digest(state, metadata_text(meta))
    atomic_write_bytes(out / WEIGHTS_FILE, save_deterministic(state, meta))
    record = {"official_config": config_to_dict(cfg), "source": str(path),
              "model_contract": ckpt["model_contract"], "data_contract": ckpt["data_contract"],
              "exp_name": ckpt.get("exp_name"), "batch_count": ckpt.get("batch_count")}  # fmt: skip
    atomic_write_text(out / CONFIG_FILE, json.dumps(record, indent=1, sort_keys=True, default=str) + "\n")
    return out


def is_converted_checkpoint(path: str | os.PathLike) -> bool:
    """True when `path` (a folder or its model.safetensors) holds a converted release checkpoint."""
    file = Path(path) / WEIGHTS_FILE if Path(path).is_dir() else Path(path)
    if not file.is_file() or file.suffix != ".safetensors":
        return False
    with reading(file, "safetensors checkpoint"):  # damaged: CorruptFileError naming the file (issue 15)
        with safe_open(str(file), framework="pt") as f:
            return META_KEY in (f.metadata() or {})


def load_converted(path: str | os.PathLike, device: str | torch.device = "cpu") -> OfficialPointWorld:
    """The OfficialPointWorld (eval mode) of a converted folder or its model.safetensors."""
    from safetensors.torch import load_file

    file = Path(path) / WEIGHTS_FILE if Path(path).is_dir() else Path(path)
    with reading(file, "converted release checkpoint"):  # damaged: CorruptFileError naming the file (issue 15)
        with safe_open(str(file), framework="pt") as f:
            meta = f.metadata() or {}
        if META_KEY not in meta:
            raise CorruptFileError(file, f"not a converted release checkpoint (no '{META_KEY}' metadata)")
        with torch.device("meta"):  # no random initialisation: every tensor comes from the file
            model = OfficialPointWorld(config_from_dict(json.loads(meta[META_KEY])))
        state = load_file(str(file))
    problem = digest_problem(state, meta.get(DIGEST_KEY), metadata_text(meta))
    if problem:
        raise CorruptFileError(file, problem)
    try:
        model.load_state_dict(state, assign=True)  # strict: every parameter and buffer must be in the file
    except RuntimeError as exc:  # missing, unexpected or mis-shaped tensors
        raise CorruptFileError(file, f"weights do not fit its config ({str(exc).splitlines()[0][:200]})") from exc
    return model.to(device).eval()
