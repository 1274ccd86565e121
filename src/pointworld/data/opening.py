"""Opening shard folders for a command: a random-access clip index, or a dataset of model-ready FlowClips.

Training, evaluation, the benchmarks and the viewer all open data here (data opening belongs in data/,
not in a command module of train/ or viz/).
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from pointworld.config import PreprocessConfig

if TYPE_CHECKING:  # the CLI imports this module to build its parser, before it needs torch
    from pointworld.data.distance_cache import DistanceCache
    from pointworld.types import FlowClip


def camera_count(value: str) -> int | str:
    """argparse type of --num-cameras: a positive integer or 'random'."""
    if value == "random":
        return value
    try:
        count = int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer or 'random', got {value!r}") from None
    if count < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer or 'random', got {value!r}")
    return count


def open_index(folder: str | os.PathLike):
    """A random-access index of the raw clips in `folder`: our shard format (ShardIndex), or the released
    PointWorld WDS layout (OfficialShardIndex, issue 12)."""
    from pointworld.data.dataset import ShardIndex

    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"data: no such folder {folder}")
    from pointworld.data.official_shards import OfficialShardIndex, is_official_layout

    if is_official_layout(folder):  # the released PointWorld WDS layout, read as RawClips (issue 12)
        return OfficialShardIndex(folder)
    return ShardIndex(folder)


def open_shards(folder: str, *, train: bool, seed: int, num_cameras: int | str | None, augment: bool = True,
                preprocess: PreprocessConfig | None = None, distance_cache: DistanceCache | None = None):
    """A ShardDataset over `folder`: shuffled + augmented for training, fixed order and no augmentation else.

    preprocess: the run's preprocessing (run_preprocess_config); default Table 1. distance_cache: give the clips their
    Table-2 robot distances through it (build_flow_clip).
    """
    from pointworld.data.dataset import ShardDataset

    if not Path(folder).is_dir():
        raise FileNotFoundError(f"--data: no such folder {folder}")
    cfg = preprocess if preprocess is not None else PreprocessConfig()
    transform = "flow" if num_cameras is None else CameraCountTransform(cfg, num_cameras, distance_cache=distance_cache)
    return ShardDataset(folder, cfg, transform=transform, augment=train and augment, shuffle=train, seed=seed,
                        drop_last=train, distance_cache=distance_cache)


class CameraCountTransform:
    """ShardDataset transform that fuses a chosen number of cameras (A.3 partial-observability ablation).

    count: an int k, or 'random' (a uniform draw of k in [1, min(max_random, V)] per sample). With a
    generator (training) the k views are a random subset; without one (evaluation) the first k stored
    views, so every model is evaluated on the same views. Pickle-able, for DataLoader workers.
    """

    def __init__(self, cfg: Any, count: int | str, max_random: int = 3,
                 distance_cache: DistanceCache | None = None) -> None:
        if count != "random" and (not isinstance(count, int) or count < 1):
            raise ValueError(f"num_cameras: expected a positive integer or 'random', got {count!r}")
        self.cfg, self.count, self.max_random = cfg, count, max_random
        self.distance_cache = distance_cache  # as build_flow_clip's

    def camera_names(self, names: Sequence[str], rng: np.random.Generator | None) -> list[str]:
        V = len(names)
        if self.count == "random":
            k = int(rng.integers(1, min(self.max_random, V) + 1)) if rng is not None else min(self.max_random, V)
        else:
            k = min(int(self.count), V)
        if rng is None:
            return list(names[:k])
        chosen = np.sort(rng.choice(V, size=k, replace=False))
        return [names[int(i)] for i in chosen]

    def __call__(self, raw: Any, rng: np.random.Generator | None) -> FlowClip:
        from pointworld.data.pipeline import build_flow_clip

        names = self.camera_names([c.name for c in raw.cameras], rng)
        return build_flow_clip(raw, self.cfg, rng, names, distance_cache=self.distance_cache)
