"""Training data streams: endless per-source clip streams with a resumable position, mixed by weight.

A source is any iterable of FlowClips whose order depends only on its seed and epoch (`set_epoch(e)`,
as ShardDataset and ClipListDataset do) and that yields this process's share under DDP. A stream's
position is (epoch, clips consumed in that epoch); resuming re-opens the epoch and skips that many clips,
which reproduces the exact sequence for any such source, whatever its internals (workers included).
"""

from __future__ import annotations

import dataclasses
import functools
import os
import signal
import sys
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from pointworld.data.features import with_robot_distance
from pointworld.types import FlowClip


def _identity(item: Any) -> Any:
    return item


def _die_with_parent(parent: int, worker_id: int) -> None:
    """DataLoader worker_init_fn: on Linux, have the kernel kill this worker when its training process dies.

    A training process killed with SIGKILL runs no cleanup, and its DataLoader worker was found still alive
    35 s later (for minutes in a test), holding the run's stdout and stderr open: a caller waiting for them
    waited for ever.
    The kernel watches the thread that started the worker: ClipStream opens its loader in the training thread."""
    if sys.platform.startswith("linux"):
        import ctypes

        pr_set_pdeathsig = 1
        ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGKILL)
    if os.getppid() != parent:  # the parent died before the request above took effect
        os._exit(1)


def worker_clip(clip: FlowClip, robot_distance: bool) -> FlowClip:
    """What a training DataLoader worker hands the training process (ClipStream's `prepare`): the clip without
    its RGB-D views, and with its Table-2 robot distances when `robot_distance` (PointWorld's scene features).

    Nothing in a training step reads the views (2D features come in scene.features), and a simulated clip's
    three 320 x 180 views are ~2 MB of its ~2.8 MB pickle: the worker's pipe carried them for nothing.
    """
    clip = dataclasses.replace(clip, views=())
    return with_robot_distance(clip) if robot_distance else clip


class ClipListDataset(IterableDataset):
    """In-memory FlowClips, reshuffled each epoch from (seed, epoch), split over ranks then workers.

    Rank r of W takes positions r, r + W, ... of the epoch's order (the last n mod W positions are dropped
    so every rank's epoch has the same length). When W divides the number of clips, W processes with batch
    b therefore see, per step, the same clips as one process with batch W·b (the DDP equivalence).
    """

    def __init__(
        self,
        clips: Sequence[FlowClip],
        seed: int = 0,
        shuffle: bool = True,
        rank: int | None = None,
        world_size: int | None = None,
    ) -> None:
        if not clips:
            raise ValueError("clips: the dataset is empty")
        self.clips = list(clips)
        self.seed, self.shuffle, self.epoch = seed, shuffle, 0
        self.rank, self.world_size = rank, world_size  # None: torch.distributed's, looked up when iterating

    def _place(self) -> tuple[int, int]:
        initialised = dist.is_available() and dist.is_initialized()
        rank = self.rank if self.rank is not None else (dist.get_rank() if initialised else 0)
        world = self.world_size if self.world_size is not None else (dist.get_world_size() if initialised else 1)
        return rank, world

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.clips)

    def __iter__(self) -> Iterator[FlowClip]:
        order = np.arange(len(self.clips))
        if self.shuffle:
            order = np.random.default_rng([self.seed, self.epoch]).permutation(len(self.clips))
        rank, world = self._place()
        order = order[: len(order) - len(order) % world][rank::world]
        worker = get_worker_info()
        if worker is not None:
            order = order[worker.id :: worker.num_workers]
        for i in order:
            yield self.clips[int(i)]


class _Epochs(IterableDataset):
    """A source's epochs one after another from its position (epoch, first clip after `skip` consumed ones), every
    clip tagged with its epoch: what one DataLoader worker iterates for a whole run. A new worker per epoch cost
    the training process a ~0.27 s wait for the worker's start and first clip at every epoch (2-core Zen 1)."""

    def __init__(self, source: Iterable[FlowClip], epoch: int, skip: int) -> None:
        self.source, self.epoch, self.skip = source, epoch, skip

    def __iter__(self) -> Iterator[tuple[int, FlowClip]]:
        epoch, skip = self.epoch, self.skip  # the source is at that position already (ClipStream._open)
        while True:
            count = 0
            for clip in self.source:
                count += 1
                yield epoch, clip
            if count == 0 and skip == 0:
                raise ValueError("data: a training source yielded no clips")
            epoch, skip = epoch + 1, 0
            if hasattr(self.source, "set_epoch"):
                self.source.set_epoch(epoch)


def _tagged(prepare: Callable[[FlowClip], FlowClip], item: tuple[int, FlowClip]) -> tuple[int, FlowClip]:
    return item[0], prepare(item[1])


class ClipStream:
    """An endless stream over one source: epochs follow each other; position = (epoch, consumed).

    prepare: an optional picklable FlowClip -> FlowClip that DataLoader workers apply to every clip (work moved
    off the training process, e.g. worker_clip); unused without workers. One worker serves every epoch (_Epochs);
    several are started again for each epoch, so that their shares of an epoch end together.
    """

    def __init__(self, source: Iterable[FlowClip], num_workers: int = 0,
                 prepare: Callable[[FlowClip], FlowClip] | None = None) -> None:
        self.source = source
        self.num_workers = num_workers
        self.prepare = prepare
        self.epoch, self.consumed = 0, 0
        self._iter: Iterator[FlowClip] | Iterator[tuple[int, FlowClip]] | None = None

    def _open(self, skip: int = 0) -> Iterator[FlowClip] | Iterator[tuple[int, FlowClip]]:
        if hasattr(self.source, "set_epoch"):
            self.source.set_epoch(self.epoch)
        if skip:
            self.source.advance(skip)
        if self.num_workers > 0:
            # Starting a worker iterator draws the workers' base seed from the generator it is given, by default
            # torch's global one. The trainer seeds that per step for the model's own randomness (order
            # shuffling, DropPath), so the draw would shift the model's random numbers on every step that opens
            # an epoch: step 1 trained differently with --workers 1 than with 0. The clips themselves are
            # seeded by index (ShardDataset.sample_rng), so the workers' torch seed does not matter to them.
            prepare = self.prepare or _identity  # applied in the worker, clip by clip
            tagged = self._tagged_stream()
            loader = DataLoader(_Epochs(self.source, self.epoch, skip) if tagged else self.source, batch_size=None,
                                num_workers=self.num_workers,
                                collate_fn=functools.partial(_tagged, prepare) if tagged else prepare,
                                generator=torch.Generator().manual_seed(self.epoch),
                                worker_init_fn=functools.partial(_die_with_parent, os.getpid()))
            return iter(loader)
        return iter(self.source)

    def _tagged_stream(self) -> bool:
        """Whether the iterator is one worker's _Epochs: (epoch, clip) pairs, endless."""
        return self.num_workers == 1

    def next(self) -> FlowClip:
        if self._iter is None:
            if hasattr(self.source, "advance"):
                # Sources that can seek (ShardDataset) jump to the saved position without reading.
                self._iter = self._open(skip=self.consumed)
            else:
                self._iter = self._open()
                for _ in range(self.consumed):  # resume: replay the epoch up to the saved position
                    next(self._iter)
        if self._tagged_stream():  # endless: the tag says when an epoch began
            epoch, clip = next(self._iter)
            if epoch != self.epoch:
                self.epoch, self.consumed = epoch, 0
            self.consumed += 1
            return clip
        try:
            clip = next(self._iter)
        except StopIteration:
            if self.consumed == 0:
                raise ValueError("data: a training source yielded no clips") from None
            self.epoch, self.consumed = self.epoch + 1, 0
            self._iter = self._open()
            try:
                clip = next(self._iter)
            except StopIteration:
                raise ValueError("data: a training source yielded no clips") from None
        self.consumed += 1
        return clip

    def state_dict(self) -> dict[str, int]:
        return {"epoch": self.epoch, "consumed": self.consumed}

    def load_state_dict(self, state: dict[str, int]) -> None:
        self.epoch, self.consumed = int(state["epoch"]), int(state["consumed"])
        self._iter = None


class MixedClipSource:
    """Draws each clip from one of several streams with the given weights (mixed-domain sampling)."""

    def __init__(self, streams: Sequence[ClipStream], weights: Sequence[float] | None, seed: int) -> None:
        if not streams:
            raise ValueError("data: at least one training source is needed")
        w = np.ones(len(streams)) if not weights else np.asarray(weights, dtype=np.float64)
        if w.shape != (len(streams),) or (w < 0).any() or w.sum() <= 0:
            raise ValueError(
                f"domain_weights: need {len(streams)} non-negative weights with a positive sum, got {weights}"
            )
        self.streams = list(streams)
        self.p = w / w.sum()
        self.rng = np.random.default_rng(seed)

    def next_clips(self, n: int) -> list[FlowClip]:
        picks = self.rng.choice(len(self.streams), size=n, p=self.p) if len(self.streams) > 1 else [0] * n
        return [self.streams[int(i)].next() for i in picks]

    def state_dict(self) -> dict[str, Any]:
        return {"rng": self.rng.bit_generator.state, "streams": [s.state_dict() for s in self.streams]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if len(state["streams"]) != len(self.streams):
            raise ValueError(f"data: checkpoint has {len(state['streams'])} sources, this run {len(self.streams)}")
        self.rng.bit_generator.state = state["rng"]
        for stream, s in zip(self.streams, state["streams"]):
            stream.load_state_dict(s)
