"""ClipStream: epochs, positions and resumes are the same with a data worker as without one."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import pointworld.train.data as train_data
from pointworld.train.data import ClipListDataset, ClipStream
from tests.conftest import random_flow_clip


def _clips(n: int):
    rng = np.random.default_rng(0)
    return [random_flow_clip(rng, num_points=8, num_robot=3, horizon=2) for _ in range(n)]


def _draw(stream: ClipStream, n: int) -> list[tuple[str, int, int]]:
    """(clip id, epoch, consumed) after each of n draws."""
    out = []
    for _ in range(n):
        clip = stream.next()
        out.append((clip.clip_id, stream.epoch, stream.consumed))
    return out


class _Seekable(torch.utils.data.IterableDataset):
    """A source that seeks (advance) like ShardDataset, over a fixed per-epoch order."""

    def __init__(self, clips):
        self.clips, self.epoch, self.start = clips, 0, 0

    def set_epoch(self, epoch):
        self.epoch, self.start = epoch, 0

    def advance(self, n):
        self.start += n

    def __iter__(self):
        order = np.random.default_rng(self.epoch).permutation(len(self.clips))
        for i in order[self.start :]:
            yield self.clips[int(i)]


@pytest.mark.parametrize("source", ["list", "seekable"])
def test_one_worker_serves_every_epoch_with_the_same_clips_and_positions(monkeypatch, source):
    clips = _clips(4)
    make = (lambda: ClipListDataset(clips, seed=2)) if source == "list" else (lambda: _Seekable(clips))
    want = _draw(ClipStream(make()), 11)  # in-process: one iterator per epoch
    loaders = []
    real = train_data.DataLoader
    monkeypatch.setattr(train_data, "DataLoader", lambda *a, **k: loaders.append(1) or real(*a, **k))
    assert _draw(ClipStream(make(), num_workers=1), 11) == want
    assert want[-1][1:] == (2, 3) and len(loaders) == 1  # three epochs, one worker
    if source == "list":  # it splits each epoch between workers (the seekable one would repeat it per worker)
        assert _draw(ClipStream(make(), num_workers=2), 11) == want
        assert len(loaders) == 4  # two workers: started again per epoch, so their shares of an epoch end together


@pytest.mark.parametrize("source", ["list", "seekable"])
def test_a_resumed_stream_with_a_worker_continues_where_it_stopped(source):
    clips = _clips(5)
    make = (lambda: ClipListDataset(clips, seed=7)) if source == "list" else (lambda: _Seekable(clips))
    whole = _draw(ClipStream(make()), 17)
    for stop in (3, 5, 10):  # mid-epoch, at an epoch's end, in a later epoch
        first = ClipStream(make(), num_workers=1)
        assert _draw(first, stop) == whole[:stop]
        resumed = ClipStream(make(), num_workers=1)
        resumed.load_state_dict(first.state_dict())
        assert _draw(resumed, 17 - stop) == whole[stop:]


class _Empty(torch.utils.data.IterableDataset):
    def set_epoch(self, epoch):
        pass

    def __iter__(self):
        return iter(())


@pytest.mark.parametrize("workers", [0, 1])
def test_a_source_without_clips_is_named(workers):
    with pytest.raises(ValueError, match="yielded no clips"):
        ClipStream(_Empty(), num_workers=workers).next()
