"""Training checkpoints: one self-contained, atomically written safetensors file per save.

Layout of `step_XXXXXXXX.safetensors`:
- tensors `model/<name>`: the model state dict (parameters and buffers);
- tensors `optim/<param index>/<key>`: every optimiser state tensor (AdamW: step, exp_avg, exp_avg_sq);
- tensors `rng/torch_cpu` and `rng/cuda/<i>`: torch random states (uint8);
- metadata key `pointworld`: a JSON object with everything else (format, step, configs, optimiser
  param_groups, data position, numpy/python RNG states, ...), and `tensor_digest`, a CRC-32 of every
  tensor above that loading checks (safetensors itself does not check tensor bytes).

A file that does not decode, or whose tensors do not match their digest, raises
pointworld.errors.CorruptFileError naming it; the trainer then resumes from the newest good checkpoint.
The reading side shared with inference (format check, digest) is pointworld.model.checkpoints.

Nothing is pickled, and loading never executes code. Atomic writes (temporary file, fsync, rename)
mean a `kill -9` leaves either the previous set of checkpoints or the new one, never a torn file.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import save as save_bytes

from pointworld.atomic import atomic_write_bytes
from pointworld.errors import reading
from pointworld.model.checkpoints import TRAIN_FORMAT as FORMAT
from pointworld.model.checkpoints import read_training_tensors
from pointworld.model.tensor_digest import DIGEST_KEY, payload_text, tensor_digest

_NAME = re.compile(r"^step_(\d{8})\.safetensors$")


def checkpoint_path(folder: str | Path, step: int) -> Path:
    return Path(folder) / f"step_{step:08d}.safetensors"


def list_checkpoints(folder: str | Path) -> list[tuple[int, Path]]:
    """(step, path) of the checkpoints in `folder`, oldest first (temporary files are ignored)."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in folder.iterdir() if (m := _NAME.match(p.name))]
    return sorted(found)


def latest_checkpoint(folder: str | Path) -> Path | None:
    found = list_checkpoints(folder)
    return found[-1][1] if found else None


def _flatten_optimizer(state: dict[str, Any]) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    tensors, scalars = {}, {}
    for index, entries in state["state"].items():
        for key, value in entries.items():
            if torch.is_tensor(value):
                tensors[f"optim/{index}/{key}"] = value
            else:
                scalars.setdefault(str(index), {})[key] = value
    return tensors, {"param_groups": state["param_groups"], "scalars": scalars}


def _unflatten_optimizer(tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> dict[str, Any]:
    state: dict[int, dict[str, Any]] = {}
    for name, value in tensors.items():
        if name.startswith("optim/"):
            _, index, key = name.split("/", 2)
            state.setdefault(int(index), {})[key] = value
    for index, entries in meta["scalars"].items():
        state.setdefault(int(index), {}).update(entries)
    return {"state": state, "param_groups": meta["param_groups"]}


def save_checkpoint(
    path: str | Path,
    model_state: dict[str, torch.Tensor],
    optimizer_state: dict[str, Any] | None,
    meta: dict[str, Any],
) -> None:
    """Write model + optimiser state + torch RNG states + `meta` (JSON-serialisable) atomically to `path`."""
    tensors = {f"model/{k}": v for k, v in model_state.items()}
    payload = dict(meta, format=FORMAT)
    if optimizer_state is not None:
        optim_tensors, payload["optimizer"] = _flatten_optimizer(optimizer_state)
        tensors.update(optim_tensors)
    tensors["rng/torch_cpu"] = torch.get_rng_state()
    if torch.cuda.is_available():
        for i, state in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"rng/cuda/{i}"] = state
    # Copies on the CPU, contiguous and unshared: safetensors refuses tensors that share storage.
    tensors = {k: v.detach().to("cpu").contiguous().clone() for k, v in tensors.items()}
    payload[DIGEST_KEY] = tensor_digest(tensors, payload_text(payload))
    data = save_bytes(tensors, metadata={"pointworld": json.dumps(payload)})
    atomic_write_bytes(path, data)


def load_checkpoint(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, Any] | None, dict[str, Any]]:
    """(model state dict, optimiser state dict or None, meta) from a checkpoint written by save_checkpoint.

    The torch RNG tensors come back in meta["torch_rng"] ({'cpu': tensor, 'cuda': [tensors]}).
    """
    tensors, meta = read_training_tensors(path)  # digest checked
    with reading(path, "training checkpoint"):
        model_state = {k[len("model/") :]: v for k, v in tensors.items() if k.startswith("model/")}
        optim = _unflatten_optimizer(tensors, meta["optimizer"]) if "optimizer" in meta else None
        cuda_keys = sorted((k for k in tensors if k.startswith("rng/cuda/")),
                           key=lambda k: int(k.rsplit("/", 1)[1]))
        cuda = [tensors[k] for k in cuda_keys]
    meta["torch_rng"] = {"cpu": tensors.get("rng/torch_cpu"), "cuda": cuda}
    return model_state, optim, meta


def restore_torch_rng(torch_rng: dict[str, Any]) -> None:
    """Set the torch CPU (and CUDA, where both sides have it) random states saved in a checkpoint."""
    if torch_rng.get("cpu") is not None:
        torch.set_rng_state(torch_rng["cpu"])
    if torch.cuda.is_available() and torch_rng.get("cuda"):
        states = torch_rng["cuda"][: torch.cuda.device_count()]
        torch.cuda.set_rng_state_all(states)


def prune_checkpoints(folder: str | Path, keep: int) -> None:
    """Delete all but the newest `keep` checkpoints in `folder`."""
    found = list_checkpoints(folder)
    for _, path in found[: max(0, len(found) - keep)]:
        path.unlink(missing_ok=True)
