"""Loading the official-PointWorld fixture (tests/fixtures/official) for the tests in this folder."""

from __future__ import annotations

import io
import json
import tarfile
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file

from pointworld.model.official.model import OfficialInputs

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "official"
CHECKPOINT = FIXTURE / "checkpoint_tiny.pt"
SHARD = FIXTURE / "sample_shard-000000.tar"


@lru_cache(maxsize=1)
def reference() -> dict[str, torch.Tensor]:
    return load_file(str(FIXTURE / "outputs_subset.safetensors"))


@lru_cache(maxsize=1)
def meta() -> dict:
    return json.loads((FIXTURE / "outputs_meta.json").read_text())


def shard_array(name: str) -> np.ndarray:
    """One .npy member of the fixture shard, read with tarfile + numpy (independently of our reader)."""
    with tarfile.open(SHARD) as tar:
        return np.load(io.BytesIO(tar.extractfile(name).read()))


def clip_inputs(clip: str) -> OfficialInputs:
    """The inputs exactly as the official model was fed them for `clip` (camera order as it used)."""
    ref, m = reference(), meta()["clips"][clip]

    def g(name: str) -> torch.Tensor:
        return ref[f"{clip}/in/{name}"]

    if clip == "unique_voxel":
        depth = torch.stack([g(f"cam{c}_initial_depth") for c in (0, 1)])
    else:  # shard clips: the depth image is the shard's uint16 millimetres / 1000
        mm = [shard_array(f"{m['key']}.{s}_initial_depth.npy") for s in m["camera_order_serials"]]
        depth = torch.stack([torch.from_numpy(d.astype(np.float32) / 1000) for d in mm])
    return OfficialInputs(
        scene_coord0=g("scene_coord0"), scene_features=g("scene_features_raw"), scene_exists=g("scene_exists"),
        robot_flows=g("robot_flows"), robot_features=g("robot_features_raw"), robot_exists=g("robot_exists"),
        rgb=torch.stack([g(f"cam{c}_initial_rgb") for c in (0, 1)]), depth=depth,
        intrinsic=torch.stack([g(f"cam{c}_intrinsic") for c in (0, 1)]),
        extrinsic=torch.stack([g(f"cam{c}_extrinsic") for c in (0, 1)]),
    )  # fmt: skip
