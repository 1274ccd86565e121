"""ShardDataset: exact partition over ranks x workers, seeded shuffling, resumable position."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
import torch
from tests.conftest import random_raw_clip

from pointworld.data.dataset import ShardDataset, ShardIndex, rank_positions
from pointworld.data.shards import ShardWriter, list_clip_ids


def make_clips(n: int) -> list:
    rng = np.random.default_rng(0)
    return [random_raw_clip(rng, f"clip{i:03d}", domain="real" if i % 3 == 2 else "sim") for i in range(n)]


@pytest.fixture(scope="module")
def shard_dir(tmp_path_factory):
    """11 clips in shards of uneven size: 3, 3, 3, 2 (fewer shards than 2 ranks x 3 workers)."""
    out = tmp_path_factory.mktemp("shards")
    with ShardWriter(out, max_clips_per_shard=3) as writer:
        for clip in make_clips(11):
            writer.write(clip)
    return out


def _ids(ds: ShardDataset, samples) -> list[str]:
    return [s.clip_id for s in samples]


@pytest.mark.parametrize("batch_size", [None, 2])
@pytest.mark.parametrize("consumed", [0, 4])
def test_every_clip_exactly_once_over_ranks_and_workers(shard_dir, batch_size, consumed):
    world, workers = 2, 3
    for epoch in (0, 1):
        seen = Counter()
        for rank in range(world):
            ds = ShardDataset(
                shard_dir, transform=None, seed=5, batch_size=batch_size, rank=rank, world_size=world
            )
            ds.set_epoch(epoch)
            ds.samples_consumed = consumed
            for worker in range(workers):
                for chunk in ds.positions(worker, workers):
                    seen.update(chunk.tolist())
        order = ShardDataset(shard_dir, transform=None, seed=5, rank=0, world_size=1)
        order.set_epoch(epoch)
        done = [int(c[0]) for c in order.positions()][:consumed]  # the consumed prefix of this epoch
        assert sorted(seen) == sorted(set(range(11)) - set(done))
        assert all(v == 1 for v in seen.values())


def test_reading_through_the_partition_yields_each_clip_once(shard_dir):
    all_ids = []
    for rank in range(2):
        ds = ShardDataset(shard_dir, transform=None, seed=1, rank=rank, world_size=2)
        for worker in range(3):
            all_ids += [ds.sample(int(c[0])).clip_id for c in ds.positions(worker, 3)]
    assert sorted(all_ids) == list_clip_ids(shard_dir)


def test_shuffle_is_seeded_per_epoch(shard_dir):
    def order(seed, epoch, shuffle=True):
        ds = ShardDataset(shard_dir, transform=None, seed=seed, shuffle=shuffle, rank=0, world_size=1)
        ds.set_epoch(epoch)
        return [int(c[0]) for c in ds.positions()]

    assert order(3, 0) == order(3, 0)
    assert order(3, 0) != order(3, 1)
    assert order(3, 0) != order(4, 0)
    assert sorted(order(3, 1)) == list(range(11))
    assert order(3, 1, shuffle=False) == list(range(11))


def test_drop_last_gives_equal_counts_per_rank():
    counts = [len(rank_positions(11, 0, r, 3, drop_last=True)) for r in range(3)]
    assert counts == [3, 3, 3]
    assert [len(rank_positions(11, 0, r, 3)) for r in range(3)] == [4, 4, 3]


def test_resume_yields_exactly_the_remaining_sequence(shard_dir):
    ds = ShardDataset(shard_dir, transform=None, seed=2, rank=0, world_size=1)
    ds.set_epoch(3)
    full = _ids(ds, ds)
    assert len(full) == 11 and len(set(full)) == 11

    ds.advance(4)
    state = ds.state_dict()
    assert state["epoch"] == 3 and state["samples_consumed"] == 4
    resumed = ShardDataset(shard_dir, transform=None, seed=2, rank=0, world_size=1)
    resumed.load_state_dict(state)
    assert _ids(resumed, resumed) == full[4:]
    assert len(resumed) == 7

    with pytest.raises(ValueError, match="seed was 2"):
        ShardDataset(shard_dir, transform=None, seed=9).load_state_dict(state)


def test_resume_over_two_ranks_continues_the_global_sequence(shard_dir):
    ranks = [ShardDataset(shard_dir, transform=None, seed=2, rank=r, world_size=2) for r in range(2)]
    streams = [_ids(ds, ds) for ds in ranks]
    for ds in ranks:
        ds.advance(2)  # both ranks took two steps of one sample
    state = ranks[0].state_dict()
    assert state["samples_consumed"] == 4
    after = []
    for r in range(2):
        ds = ShardDataset(shard_dir, transform=None, seed=2, rank=r, world_size=2)
        ds.load_state_dict(state)
        rest = _ids(ds, ds)
        assert rest == streams[r][2:]
        after += rest
    assert sorted(after + streams[0][:2] + streams[1][:2]) == list_clip_ids(shard_dir)


def _as_is(batch):
    return batch


def _tag(raw, rng):
    # a picklable transform: the clip id and the first draw of its augmentation generator
    return raw.clip_id, float(rng.random())


def test_dataloader_workers_deliver_the_in_process_order_and_resume(shard_dir):
    ds = ShardDataset(shard_dir, transform=_tag, seed=7, batch_size=2, rank=1, world_size=2)
    ds.set_epoch(1)
    in_process = [item for batch in ds for item in batch]
    loader = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=2, collate_fn=_as_is)
    with_workers = [item for batch in loader for item in batch]
    # same clips, same order, same per-sample augmentation draw whatever the worker split
    assert with_workers == in_process
    assert len(in_process) == 5

    ds.advance(2)
    resumed = ShardDataset(shard_dir, transform=_tag, seed=7, batch_size=2, rank=1, world_size=2)
    resumed.load_state_dict(ds.state_dict())
    loader = torch.utils.data.DataLoader(resumed, batch_size=None, num_workers=2, collate_fn=_as_is)
    assert [item for batch in loader for item in batch] == in_process[2:]

    other_epoch = ShardDataset(shard_dir, transform=_tag, seed=7, rank=1, world_size=2)
    other_epoch.set_epoch(2)
    draws = dict(other_epoch)
    assert all(draws.get(cid) != value for cid, value in in_process)


def test_no_augmentation_passes_no_generator(shard_dir):
    got = []
    ds = ShardDataset(shard_dir, transform=lambda raw, rng: got.append(rng) or raw.clip_id, augment=False)
    assert sorted(ds) == list_clip_ids(shard_dir)
    assert got == [None] * 11


def test_index_reads_any_clip_and_checks_arguments(shard_dir):
    index = ShardIndex(shard_dir)
    assert len(index) == 11
    assert index.locate(10) == ("shard-000003.tar", "clip010")
    clip = index[4]
    assert clip.clip_id == "clip004"
    assert np.array_equal(clip.cameras[0].flows, make_clips(5)[4].cameras[0].flows)
    with pytest.raises(IndexError):
        index.locate(11)
    with pytest.raises(ValueError, match="give both or neither"):
        ShardDataset(shard_dir, rank=0)
    with pytest.raises(ValueError, match="rank: must lie"):
        ShardDataset(shard_dir, rank=2, world_size=2)


def test_default_transform_builds_reproducible_flow_clips(shard_dir):
    from pointworld.data.pipeline import build_flow_clip
    from pointworld.types import FlowClip

    ds = ShardDataset(shard_dir, seed=4, shuffle=False, rank=0, world_size=4)  # clips 0, 4, 8
    first, again = list(ds), list(ds)
    assert [c.clip_id for c in first] == ["clip000", "clip004", "clip008"]
    assert all(isinstance(c, FlowClip) for c in first)
    for a, b in zip(first, again):
        assert np.array_equal(a.scene.points, b.scene.points)
        assert np.array_equal(a.future_positions, b.future_positions)
    ds.set_epoch(1)
    assert not np.array_equal(next(iter(ds)).scene.points, first[0].scene.points)  # new augmentation

    plain = ShardDataset(shard_dir, augment=False, shuffle=False, rank=0, world_size=4)
    expected = build_flow_clip(ShardIndex(shard_dir)[4], plain.cfg, None)
    got = list(plain)[1]
    assert np.array_equal(got.scene.points, expected.scene.points)
    assert np.array_equal(got.robot.positions, expected.robot.positions)
