"""Datasets over a shard folder: random access by global clip index, and a streaming IterableDataset.

Every clip has a global index: its position in the manifest (shards in order, clips in record order).
One epoch of `ShardDataset` is a permutation of all global indices (seeded by (seed, epoch)), cut
into consecutive positions that are dealt to distributed ranks round-robin (rank r takes positions
r, r + W, r + 2W, ...) and, within a rank, dealt in chunks of `batch_size` (1 without batching) to
data-loader workers round-robin. So over all ranks and workers every clip comes exactly once per
epoch, also when there are fewer shards than workers, and a DataLoader delivers a rank's samples in
the same order for any number of workers (it collects workers round-robin too).

Resume: the trainer reports consumed samples with `advance(n)` (n = samples this rank consumed; all
ranks step together), saves `state_dict()` with its checkpoint and calls `load_state_dict` before
building the DataLoader iterator again; iteration then continues with the next unconsumed sample.
The position is global (all ranks), so a run may even resume with a different world size.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from pointworld.config import PreprocessConfig
from pointworld.data.shards import decode_record, load_manifest, read_fields, scan_shard
from pointworld.errors import CorruptFileError
from pointworld.types import RawClip

if TYPE_CHECKING:
    from pointworld.data.distance_cache import DistanceCache

# Leading words of the seed sequences, so shuffle and per-sample generators never coincide.
_SHUFFLE_STREAM = 0x5348_5546
_SAMPLE_STREAM = 0x5341_4D50


class ShardIndex:
    """Random access to every clip of a shard folder by global index (manifest order).

    Reads only the requested record's bytes (tar member offsets are scanned once per shard and
    cached) and checks them against the manifest's per-record digest before decoding, so a damaged
    shard raises CorruptFileError instead of yielding different numbers. Files are opened per read, so
    an index may be shared with forked worker processes.
    """

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)
        manifest = load_manifest(self.root)
        self.files: list[str] = [e["file"] for e in manifest["shards"]]
        self.clip_ids: list[str] = [cid for e in manifest["shards"] for cid in e["clip_ids"]]
        self.clip_domains: list[str] = [d for e in manifest["shards"] for d in e["clip_domains"]]
        counts = [e["num_clips"] for e in manifest["shards"]]
        # clip i lives in shard searchsorted(starts, i, 'right') - 1
        self._starts = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self._expected = {e["file"]: e["clip_ids"] for e in manifest["shards"]}
        # None for a shard listed by a manifest older than per-record digests: read unchecked.
        self.clip_digests: list[str | None] = [
            d for e in manifest["shards"] for d in e.get("clip_digests", [None] * e["num_clips"])
        ]
        for name in self.files:
            if not (self.root / name).is_file():
                raise CorruptFileError(self.root / name, f"listed in {self.root}/manifest.json but the file is missing")
        self._spans: dict[str, dict[str, dict[str, tuple[int, int]]]] = {}

    def __len__(self) -> int:
        return len(self.clip_ids)

    def locate(self, index: int) -> tuple[str, str]:
        """Global index -> (shard file name, clip id)."""
        if not 0 <= index < len(self.clip_ids):
            raise IndexError(f"clip index {index} out of range [0, {len(self.clip_ids)})")
        shard = int(np.searchsorted(self._starts, index, side="right")) - 1
        return self.files[shard], self.clip_ids[index]

    def _shard_spans(self, name: str) -> dict[str, dict[str, tuple[int, int]]]:
        if name not in self._spans:
            spans = scan_shard(self.root / name)
            if list(spans) != self._expected[name]:
                raise CorruptFileError(
                    self.root / name, "its records do not match the clip ids the manifest lists (a shard from "
                    "another folder, or a damaged manifest?)"
                )
            self._spans[name] = spans
        return self._spans[name]

    def read(self, index: int) -> RawClip:
        """Decode the clip at a global index."""
        name, clip_id = self.locate(index)
        path = self.root / name
        with open(path, "rb") as f:
            fields = read_fields(f, path, clip_id, self._shard_spans(name)[clip_id])
        return decode_record(path, clip_id, fields, self.clip_digests[index])

    def __getitem__(self, index: int) -> RawClip:
        return self.read(index)


# ----------------------------------------------------------------------------------------------
# partition (pure functions, so the exactly-once property is easy to check)


def epoch_order(num_clips: int, seed: int, epoch: int, shuffle: bool) -> np.ndarray:
    """(num_clips,) int64 global indices in this epoch's order."""
    if not shuffle:
        return np.arange(num_clips, dtype=np.int64)
    rng = np.random.default_rng([_SHUFFLE_STREAM, seed, epoch])
    return rng.permutation(num_clips).astype(np.int64)


def rank_positions(
    num_clips: int, consumed: int, rank: int, world_size: int, drop_last: bool = False
) -> np.ndarray:
    """Epoch positions (indices into the epoch order) rank `rank` still has to yield.

    Positions consumed..num_clips-1 are dealt round-robin. drop_last cuts the remainder to a multiple
    of world_size so every rank yields the same count (the dropped clips change every epoch).
    """
    stop = num_clips
    if drop_last:
        stop = consumed + (num_clips - consumed) // world_size * world_size
    return np.arange(consumed + rank, stop, world_size, dtype=np.int64)


def worker_chunks(positions: np.ndarray, chunk: int, worker: int, num_workers: int) -> list[np.ndarray]:
    """Chunks of `chunk` consecutive items of `positions` for this worker: chunks w, w + nw, ..."""
    chunks = [positions[i : i + chunk] for i in range(0, len(positions), chunk)]
    return chunks[worker::num_workers]


def _resolve_rank(rank: int | None, world_size: int | None) -> tuple[int, int]:
    if rank is None and world_size is None:
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            return torch.distributed.get_rank(), torch.distributed.get_world_size()
        return 0, 1
    if rank is None or world_size is None:
        raise ValueError("rank and world_size: give both or neither")
    if world_size < 1 or not 0 <= rank < world_size:
        raise ValueError(f"rank: must lie in [0, world_size={world_size}), got {rank}")
    return int(rank), int(world_size)


# ----------------------------------------------------------------------------------------------
# streaming dataset


class ShardDataset(torch.utils.data.IterableDataset):
    """Stream the clips of a shard folder, split over distributed ranks and DataLoader workers.

    transform: "flow" (default) builds FlowClips with pointworld.data.pipeline.build_flow_clip;
    None yields RawClips; a callable f(raw, rng) -> sample is applied as is (pickle-able for spawn).
    augment: give the transform a per-sample numpy Generator seeded by (seed, epoch, global index), so
    augmentation is reproducible and independent of how clips are split; False passes rng=None
    (deterministic evaluation). batch_size: None yields single samples; an int yields lists of up to
    that many samples (use DataLoader(batch_size=None, collate_fn=collate_clips)). rank/world_size:
    both explicit, or neither (then torch.distributed's, or 0/1 when it is not initialised).
    Build the DataLoader iterator after set_epoch / load_state_dict, with persistent_workers=False.
    distance_cache: the "flow" transform also gives each FlowClip its Table-2 robot distances, through this
    cache (pointworld.data.distance_cache); a callable transform takes its own.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        cfg: PreprocessConfig | None = None,
        *,
        transform: str | Callable[[RawClip, np.random.Generator | None], Any] | None = "flow",
        camera_names: list[str] | None = None,
        augment: bool = True,
        shuffle: bool = True,
        seed: int = 0,
        batch_size: int | None = None,
        drop_last: bool = False,
        rank: int | None = None,
        world_size: int | None = None,
        distance_cache: DistanceCache | None = None,
    ) -> None:
        super().__init__()
        if transform is not None and transform != "flow" and not callable(transform):
            raise ValueError(f"transform: expected 'flow', None or a callable, got {transform!r}")
        if seed < 0:
            raise ValueError(f"seed: must be >= 0, got {seed}")
        if batch_size is not None and batch_size < 1:
            raise ValueError(f"batch_size: must be >= 1 or None, got {batch_size}")
        from pointworld.data.official_shards import OfficialShardIndex, is_official_layout

        # A folder in the released PointWorld layout is read directly (issue 12), as RawClips.
        self.index = OfficialShardIndex(root) if is_official_layout(root) else ShardIndex(root)
        self.cfg = cfg if cfg is not None else PreprocessConfig()
        self.transform = transform
        self.camera_names = camera_names
        self.augment = augment
        self.shuffle = shuffle
        self.seed = int(seed)
        self.batch_size = batch_size
        self.drop_last = drop_last
        self.rank, self.world_size = _resolve_rank(rank, world_size)
        self.distance_cache = distance_cache
        self.epoch = 0
        self.samples_consumed = 0

    # -- position

    def set_epoch(self, epoch: int) -> None:
        """Start epoch `epoch` from its first sample (call before building each epoch's iterator)."""
        if epoch < 0:
            raise ValueError(f"epoch: must be >= 0, got {epoch}")
        self.epoch = int(epoch)
        self.samples_consumed = 0

    def advance(self, num_samples: int) -> None:
        """Record that this rank consumed `num_samples` more samples (every rank consumes as many)."""
        self.samples_consumed = min(len(self.index), self.samples_consumed + num_samples * self.world_size)

    def state_dict(self) -> dict[str, Any]:
        """{'epoch', 'samples_consumed' (all ranks together), and what the order depends on}."""
        return {
            "epoch": self.epoch,
            "samples_consumed": self.samples_consumed,
            "seed": self.seed,
            "shuffle": self.shuffle,
            "num_clips": len(self.index),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Continue from a saved position. The data, seed and shuffle flag must be those it was saved with."""
        for key in ("seed", "shuffle", "num_clips"):
            mine = self.state_dict()[key]
            if key in state and state[key] != mine:
                raise ValueError(f"dataset state: {key} was {state[key]!r} when saved, now {mine!r}")
        consumed = int(state["samples_consumed"])
        if not 0 <= consumed <= len(self.index):
            raise ValueError(f"dataset state: samples_consumed {consumed} outside [0, {len(self.index)}]")
        self.epoch = int(state["epoch"])
        self.samples_consumed = consumed

    # -- iteration

    def positions(self, worker: int = 0, num_workers: int = 1) -> list[np.ndarray]:
        """Global clip indices one worker of this rank yields from the current position, by chunk."""
        order = epoch_order(len(self.index), self.seed, self.epoch, self.shuffle)
        mine = self._rank_positions()
        return [order[c] for c in worker_chunks(mine, self.batch_size or 1, worker, num_workers)]

    def _rank_positions(self) -> np.ndarray:
        n = len(self.index)
        return rank_positions(n, self.samples_consumed, self.rank, self.world_size, self.drop_last)

    def __len__(self) -> int:
        """Samples (or batches, with batch_size) this rank yields from the current position."""
        n = len(self._rank_positions())
        return n if self.batch_size is None else -(-n // self.batch_size)

    def __iter__(self) -> Iterator[Any]:
        info = torch.utils.data.get_worker_info()
        worker, num_workers = (info.id, info.num_workers) if info is not None else (0, 1)
        for chunk in self.positions(worker, num_workers):
            items = [self.sample(int(i)) for i in chunk]
            yield items if self.batch_size is not None else items[0]

    def sample_rng(self, index: int) -> np.random.Generator:
        """The augmentation generator of global clip `index` in the current epoch."""
        return np.random.default_rng([_SAMPLE_STREAM, self.seed, self.epoch, index])

    def sample(self, index: int) -> Any:
        """Read global clip `index` and apply the transform."""
        raw = self.index.read(index)
        if self.transform is None:
            return raw
        rng = self.sample_rng(index) if self.augment else None
        if self.transform == "flow":
            from pointworld.data.pipeline import build_flow_clip  # lazy: preprocessing pulls in geometry

            return build_flow_clip(raw, self.cfg, rng, self.camera_names, distance_cache=self.distance_cache)
        return self.transform(raw, rng)
