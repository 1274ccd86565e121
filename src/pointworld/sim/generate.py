"""The simulation data generator: N accepted clips into shards, in parallel, resumable, deterministic.

Clip i of a run with seed S is `make_clip(S, i)`: its category comes from the index, its random choices
from (S, i, attempt). Workers (a spawn-context pool) compute clips in any order; the parent writes them
in index order through ShardWriter, so the shards' bytes depend only on (S, N) and the shard size.
Resuming skips clip ids already in the manifest; the manifest's `stats` accumulate over runs. An
interrupted run loses only its unfinished shard, so rerunning it ends with the uninterrupted bytes;
growing a finished folder to a larger N keeps its shards (the last may be partial) and appends new ones.
"""

from __future__ import annotations

import multiprocessing as mp
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from tqdm import tqdm

from pointworld.data.shards import ShardWriter
from pointworld.sim.clip import TIME_BUCKETS, ClipConfig, ClipResult, clip_id_for, make_clip
from pointworld.sim.scene import CATEGORIES

SHARD_PREFIX = "sim"
CLIPS_PER_SHARD = 16
HAS_MOVING_POINTS = 10
"""A clip 'contains moving points' if at least this many of its points move (> MOVING_THRESHOLD)."""


def _work(job: tuple[int, int, ClipConfig]) -> tuple[int, ClipResult]:
    seed, index, cfg = job
    return index, make_clip(seed, index, cfg=cfg)


def empty_stats() -> dict[str, Any]:
    return dict(
        categories={c: 0 for c in CATEGORIES},
        behaviours={},
        filter=dict(accepted=0, rejected=0, rejected_by_reason={}),
        points=dict(total=0, moving=0),
        non_negative=dict(clips=0, with_moving_points=0),
        seconds={k: 0.0 for k in TIME_BUCKETS},
        wall_seconds=0.0,
    )


def _update_stats(stats: dict[str, Any], res: ClipResult) -> None:
    meta = res.clip.metadata
    cat = meta["category"]
    stats["categories"][cat] = stats["categories"].get(cat, 0) + 1
    stats["behaviours"][meta["behaviour"]] = stats["behaviours"].get(meta["behaviour"], 0) + 1
    f = stats["filter"]
    f["accepted"] += 1
    for reason, n in res.rejects.items():
        f["rejected"] += n
        f["rejected_by_reason"][reason] = f["rejected_by_reason"].get(reason, 0) + n
    n_points = sum(c.flows.shape[1] for c in res.clip.cameras)
    n_moving = int(round(res.moving_fraction * n_points))
    stats["points"]["total"] += n_points
    stats["points"]["moving"] += n_moving
    if cat != "negative":
        stats["non_negative"]["clips"] += 1
        stats["non_negative"]["with_moving_points"] += int(n_moving >= HAS_MOVING_POINTS)
    for k, v in res.timings.items():
        # .get: a folder started by an older version may lack a bucket.
        stats["seconds"][k] = stats["seconds"].get(k, 0.0) + float(v)


def summarize(stats: dict[str, Any], num_clips: int) -> dict[str, Any]:
    """Derived numbers for the report: acceptance rate, moving-point fraction, time shares, clips/minute."""
    f = stats["filter"]
    attempts = f["accepted"] + f["rejected"]
    secs = stats["seconds"]
    busy = sum(secs.values())
    nn = stats["non_negative"]
    return dict(
        clips=num_clips,
        categories=stats["categories"],
        behaviours=stats["behaviours"],
        acceptance_rate=f["accepted"] / attempts if attempts else None,
        rejected_by_reason=f["rejected_by_reason"],
        moving_point_fraction=(stats["points"]["moving"] / stats["points"]["total"]) if stats["points"]["total"]
        else None,
        non_negative_with_moving_points=nn["with_moving_points"] / nn["clips"] if nn["clips"] else None,
        time_shares={k: v / busy for k, v in secs.items()} if busy else {},
        clips_per_minute=60.0 * f["accepted"] / stats["wall_seconds"] if stats["wall_seconds"] else None,
    )


def _results(seed: int, pending: list[int], workers: int, cfg: ClipConfig) -> Iterator[tuple[int, ClipResult]]:
    jobs = [(seed, i, cfg) for i in pending]
    if workers == 0:
        # In-process (tests, debugging): same clips; needs MUJOCO_GL set before mujoco was first imported.
        for job in jobs:
            yield _work(job)
        return
    ctx = mp.get_context("spawn")
    with ctx.Pool(workers) as pool:
        # imap keeps index order while up to `workers` clips run at once.
        yield from pool.imap(_work, jobs, chunksize=1)


def generate(
    out: str | Path, num_clips: int, seed: int = 0, workers: int = 1, cfg: ClipConfig | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Write clips 0..num_clips-1 of run `seed` into `out` (resuming what is there); returns the manifest
    with `summary` added. workers = 0 runs in this process."""
    cfg = cfg or ClipConfig()
    if num_clips < 1:
        raise ValueError(f"num_clips: must be >= 1, got {num_clips}")
    if workers < 0:
        raise ValueError(f"workers: must be >= 0 (0 = in this process), got {workers}")
    if seed < 0:
        raise ValueError(f"seed: must be >= 0, got {seed}")
    if Path(out).exists() and not Path(out).is_dir():
        raise ValueError(f"out: {out} is a file; expected a shard folder (new or to resume)")
    # compact: lossless (data.flow_codec), ~14x smaller than plain .npy members on simulated clips
    writer = ShardWriter(out, prefix=SHARD_PREFIX, max_clips_per_shard=CLIPS_PER_SHARD, resume=True, compact=True)
    stored = writer.existing_clip_ids
    previous_seed = writer.stats.get("seed")
    if stored and previous_seed is not None and previous_seed != seed:
        raise ValueError(f"seed: {out} was generated with seed {previous_seed}, not {seed}; use another folder")
    stats = writer.stats.get("generator") or empty_stats()
    pending = [i for i in range(num_clips) if clip_id_for(seed, i) not in stored]
    # rate_noinv: always clips/s (tqdm's default flips to s/clip below one clip per second).
    bar = tqdm(total=num_clips, initial=num_clips - len(pending), unit="clip", disable=not progress,
               desc="sim generate", dynamic_ncols=True,
               bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}<{remaining}, {rate_noinv_fmt}]")
    tic = time.perf_counter()
    wall0 = stats["wall_seconds"]
    with writer:
        for _, res in _results(seed, pending, workers, cfg):
            _update_stats(stats, res)
            stats["wall_seconds"] = wall0 + time.perf_counter() - tic
            writer.write(res.clip, stats=dict(seed=seed, generator=stats))
            bar.update(1)
        writer.set_stats(dict(seed=seed, generator=stats))
    bar.close()
    manifest = writer.manifest()
    manifest["summary"] = summarize(stats, manifest.get("num_clips", len(writer.existing_clip_ids)))
    return manifest
