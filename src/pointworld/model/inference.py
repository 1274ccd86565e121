"""Inference API used by evaluation, planning and the viewer, and the model checkpoint format.

A checkpoint is a folder with `model.safetensors` (weights and the normalisation buffers; the resolved
config also rides in its metadata) and `config.json` (the ModelConfig). Nothing is pickled.

    wm = WorldModel.from_checkpoint("runs/x/ckpt")
    positions, log_variance = wm.predict(scene, robot_flows)        # (H, N, 3), (H, N)
    positions, log_variance = wm.predict(scene, [flows_1, ...])     # (K, H, N, 3), (K, H, N)
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pointworld.atomic import atomic_write_bytes, atomic_write_text
from pointworld.config import ModelConfig
from pointworld.config import config_from_dict as dataclass_from_dict
from pointworld.data.collate import collate_clips
from pointworld.model.allocator import keep_freed_memory
from pointworld.model.pointworld import PointWorldModel
from pointworld.model.precision import autocast, resolve_precision
from pointworld.model.tensor_digest import (
    DIGEST_KEY,
    metadata_text,
    save_deterministic,
    tensor_digest,
)
from pointworld.parallel import split, thread_map
from pointworld.types import FlowClip, PackedBatch, RobotFlows, SceneState

WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"


def config_to_dict(cfg: ModelConfig) -> dict[str, Any]:
    """JSON-ready dict of a ModelConfig (tuples become lists)."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(cfg).items()}


def config_from_dict(data: dict[str, Any]) -> ModelConfig:
    """Inverse of config_to_dict; unknown keys raise ValueError (a checkpoint from another version)."""
    return dataclass_from_dict(ModelConfig, data)


def save_model(model: PointWorldModel, path: str | os.PathLike) -> Path:
    """Write model.safetensors + config.json into the folder `path` (atomically, file by file); the same
    model gives the same bytes."""
    folder = Path(path)
    folder.mkdir(parents=True, exist_ok=True)
    cfg_json = json.dumps(config_to_dict(model.cfg), indent=2)
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    meta = {"model_config": cfg_json}
    meta[DIGEST_KEY] = tensor_digest(state, metadata_text(meta))  # see model.tensor_digest
    atomic_write_bytes(folder / WEIGHTS_FILE, save_deterministic(state, meta))
    atomic_write_text(folder / CONFIG_FILE, cfg_json + "\n")
    return folder


def weights_file(path: str | os.PathLike) -> Path:
    """The weights file a checkpoint path names: a file itself; for a folder its model.safetensors, else the
    newest training checkpoint under folder/checkpoints (train/checkpoint.py's step_XXXXXXXX names).

    FileNotFoundError when there is none.
    """
    path = Path(path)
    if not path.is_dir():
        if not path.is_file():
            raise FileNotFoundError(f"checkpoint: no such file or folder {path}")
        return path
    if (path / WEIGHTS_FILE).is_file():
        return path / WEIGHTS_FILE
    steps = sorted((path / "checkpoints").glob("step_[0-9]*.safetensors"))
    if not steps:
        raise FileNotFoundError(f"checkpoint: no {WEIGHTS_FILE} (or checkpoints/step_*.safetensors) in {path}")
    return steps[-1]


def load_model(path: str | os.PathLike, device: str | torch.device = "cpu") -> PointWorldModel:
    """Read a checkpoint into an eval-mode PointWorldModel, through pointworld.model.checkpoints (the one loader).

    Accepts a folder written by save_model (or its model.safetensors), and the training checkpoints
    of pointworld.train (metadata key 'pointworld' with the model spec, tensors under 'model/').
    A file that does not decode, fails its tensor digest or does not fit its config raises
    CorruptFileError naming it; a checkpoint of another model, ValueError.
    """
    from pointworld.model.checkpoints import load_trained_model

    model, _ = load_trained_model(path, device, expect="pointworld")
    return model


def pick_device(device: str | torch.device | None = None) -> torch.device:
    """The requested device, or CUDA when available, else CPU."""
    if device is not None:
        return torch.device(device)
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


class WorldModel:
    """A trained PointWorld model ready to roll out scenes (eval mode, no gradients)."""

    def __init__(self, model: PointWorldModel, device: str | torch.device | None = None, bf16: bool = False,
                 max_batch: int = 16, precision: str | None = None, threads: int = 1) -> None:  # fmt: skip
        """precision: 'fp32', 'bf16' (autocast; a CPU needs AMX or AVX-512 BF16, else ValueError) or 'auto'
        (bf16 where the device runs it natively); None keeps the older `bf16` flag's meaning (bf16 on CUDA
        only). max_batch: candidates per forward in predict(); threads: predict()'s forwards run on this many
        threads at once, the candidates split so each has work (pointworld.parallel; 1: one after another)."""
        self.device = pick_device(device)
        if self.device.type == "cpu":
            keep_freed_memory()  # batched passes refault their large temporaries otherwise (model.allocator)
        self.model = model.to(self.device).eval()
        if precision is None:
            precision = "bf16" if bf16 and self.device.type == "cuda" else "fp32"
        self.precision = resolve_precision(precision, self.device)
        self.bf16 = self.precision == "bf16"
        if max_batch < 1:
            raise ValueError(f"max_batch: expected >= 1, got {max_batch}")
        if threads < 1:
            raise ValueError(f"threads: expected >= 1, got {threads}")
        self.max_batch, self.threads = max_batch, threads

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, device: str | torch.device | None = None, bf16: bool = False,
                        precision: str | None = None, max_batch: int = 16, threads: int = 1) -> WorldModel:  # fmt: skip
        return cls(load_model(path), device=device, bf16=bf16, precision=precision, max_batch=max_batch,
                   threads=threads)  # fmt: skip

    def save(self, path: str | os.PathLike) -> Path:
        return save_model(self.model, path)

    @property
    def cfg(self) -> ModelConfig:
        return self.model.cfg

    @property
    def horizon(self) -> int:
        return self.cfg.horizon

    def predict_batch(self, batch: PackedBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """Forward a packed batch: positions (H, sum N, 3) and log_variance (H, sum N), float32."""
        batch = batch.to(self.device)
        with torch.inference_mode(), autocast(self.precision, self.device):
            positions, log_variance = self.model(batch)
        return positions.float(), log_variance.float()

    def predict(
        self, scene: SceneState, robot_flows: RobotFlows | Sequence[RobotFlows]
    ) -> tuple[np.ndarray, np.ndarray]:
        """Roll one scene forward under one or K robot motions.

        scene: SceneState (scene.features filled when the model uses a 2D encoder); robot_flows: one
        RobotFlows with T = H + 1 frames, or a sequence of K of them. Returns float32 numpy arrays
        positions (H, N, 3) and log_variance (H, N), or (K, H, N, 3) and (K, H, N).
        """
        single = isinstance(robot_flows, RobotFlows)
        flows = [robot_flows] if single else list(robot_flows)
        if not flows:
            raise ValueError("robot_flows: no candidate motions given")
        T = self.horizon + 1
        for k, f in enumerate(flows):
            if not isinstance(f, RobotFlows):
                raise ValueError(f"robot_flows[{k}]: expected RobotFlows, got {type(f).__name__}")
            if f.num_frames != T:
                raise ValueError(f"robot_flows[{k}]: expected T = horizon + 1 = {T} frames, got {f.num_frames}")
        if self.model.image_dim and (scene.features is None or scene.features.shape[1] != self.model.image_dim):
            raise ValueError(
                f"scene.features: encoder {self.cfg.encoder!r} needs (N, {self.model.image_dim}) 2D features; "
                "fill them with pointworld.model.encoders.fill_scene_features"
            )
        if self.model.image_dim == 0 and scene.features is not None:
            scene = dataclasses.replace(scene, features=None)
        n = scene.num_points

        def forward(group: slice) -> tuple[torch.Tensor, torch.Tensor]:  # (k, H, N, 3), (k, H, N)
            positions, log_variance = self.predict_batch(pack_candidates(scene, flows[group]))
            k = group.stop - group.start
            return (positions.view(self.horizon, k, n, 3).transpose(0, 1).cpu(),
                    log_variance.view(self.horizon, k, n).transpose(0, 1).cpu())  # fmt: skip

        parts = thread_map(forward, split(len(flows), self.max_batch, self.threads), self.threads)
        positions = torch.cat([p for p, _ in parts]).numpy()
        log_variance = torch.cat([v for _, v in parts]).numpy()
        if single:
            return positions[0], log_variance[0]
        return positions, log_variance


def pack_candidates(scene: SceneState, flows: Sequence[RobotFlows]) -> PackedBatch:
    """One scene under K robot motions as a packed batch of K clips (what collate_clips would give).

    The robot arrays of all candidates are stacked once into (T, K R, 3) and the scene's arrays tiled
    K times, with no per-candidate FlowClip or concatenation. Candidates with different robot point
    counts take collate_clips' general path.
    """
    if len({f.positions.shape[1] for f in flows}) != 1:
        return collate_clips([FlowClip(scene=scene, robot=f, domain="real") for f in flows])
    K, R = len(flows), flows[0].positions.shape[1]
    T = flows[0].num_frames

    def robot(name: str) -> torch.Tensor:  # (T, K R, ...) from K (T, R, ...) arrays
        stacked = np.stack([getattr(f, name) for f in flows], axis=1)  # (T, K, R, ...)
        return torch.from_numpy(stacked.reshape(T, K * R, *stacked.shape[3:])).float()

    # each robot point carries its own gripper's openness (as collate_clips does)
    openness = np.stack([np.take_along_axis(f.gripper_openness, f.gripper_index[None, :], axis=1) for f in flows], 1)

    def tiled(a: np.ndarray, dtype: torch.dtype) -> torch.Tensor:  # (N, ...) -> (K N, ...)
        t = torch.from_numpy(np.ascontiguousarray(a)).to(dtype)
        return t.repeat(K, *([1] * (t.ndim - 1)))

    n = scene.num_points
    return PackedBatch(
        scene_points=tiled(scene.points, torch.float32), scene_colors=tiled(scene.colors, torch.float32),
        scene_normals=tiled(scene.normals, torch.float32), scene_depth_valid=tiled(scene.depth_valid, torch.bool),
        scene_offsets=torch.arange(K + 1, dtype=torch.int64) * n,
        robot_positions=robot("positions"), robot_normals=robot("normals"),
        robot_openness=torch.from_numpy(openness.reshape(T, K * R)).float(),
        robot_offsets=torch.arange(K + 1, dtype=torch.int64) * R,
        gripper_openness=torch.from_numpy(np.stack([f.gripper_openness.mean(axis=1) for f in flows])).float(),
        is_sim=torch.zeros(K, dtype=torch.bool),
        scene_features=None if scene.features is None else tiled(scene.features, torch.float32),
        clip_ids=("candidate",) * K,
    )  # fmt: skip
