"""The simulation data generator: N accepted clips into shards, in parallel, resumable, deterministic.

Clip i of a run with seed S is `make_clip(S, i)`: its category comes from the index, its random choices
from (S, i, attempt). Workers (a spawn-context pool) compute clips in any order; the parent writes them
in index order through ShardWriter, so the shards' bytes depend only on (S, N) and the shard size.
Resuming skips clip ids already in the manifest; the manifest's `stats` accumulate over runs. An
interrupted run loses only its unfinished shard, so rerunning it ends with the uninterrupted bytes;
growing a finished folder to a larger N keeps its shards (the last may be partial) and appends new ones.

Splitting over machines (`rank/world_size`, any scheduler): the clips fall into blocks of
CLIPS_PER_SHARD consecutive indices, block b being the shard sim-b of a one-machine run; block b goes to
rank b mod world_size, which writes it as its own shard folder out/parts/block-BBBBBB/ (resumable, as
above). Because a shard's bytes depend only on its clips, `merge_parts(out)` (`pointworld sim merge`)
hard-links every block's shard to out/sim-BBBBBB.tar and writes one manifest: the union of the ranks
is byte-identical to a one-machine run of the same (seed, N).
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from tqdm import tqdm

from pointworld.atomic import atomic_write_text
from pointworld.data.shards import MANIFEST_NAME, ShardWriter, _build_manifest, load_manifest, shard_file_name
from pointworld.sim.clip import TIME_BUCKETS, ClipConfig, ClipResult, clip_id_for, make_clip
from pointworld.sim.scene import CATEGORIES

SHARD_PREFIX = "sim"
CLIPS_PER_SHARD = 16
PARTS_DIR = "parts"
"""Where the ranks of a split run write their blocks (out/parts/block-BBBBBB/)."""
BAR_FORMAT = "{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}<{remaining}, {rate_noinv_fmt}]"
"""Progress bar: rate_noinv is always clips/s (tqdm's default flips to s/clip below one clip per second)."""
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
    progress: bool = True, rank: int = 0, world_size: int = 1,
) -> dict[str, Any]:
    """Write clips 0..num_clips-1 of run `seed` into `out` (resuming what is there); returns the manifest
    with `summary` added. workers = 0 runs in this process. With world_size > 1 only this rank's blocks
    are written, under out/parts/ (see the module docstring and merge_parts); returns this rank's report."""
    cfg = cfg or ClipConfig()
    if world_size < 1 or not 0 <= rank < world_size:
        raise ValueError(f"--rank/--world-size: need 0 <= rank < world_size, got rank={rank}, world_size={world_size}")
    if num_clips < 1:
        raise ValueError(f"num_clips: must be >= 1, got {num_clips}")
    if workers < 0:
        raise ValueError(f"workers: must be >= 0 (0 = in this process), got {workers}")
    if seed < 0:
        raise ValueError(f"seed: must be >= 0, got {seed}")
    if Path(out).exists() and not Path(out).is_dir():
        raise ValueError(f"out: {out} is a file; expected a shard folder (new or to resume)")
    if world_size > 1:
        return _generate_rank(Path(out), num_clips, seed, workers, cfg, progress, rank, world_size)
    # compact: lossless (data.flow_codec), ~14x smaller than plain .npy members on simulated clips
    writer = ShardWriter(out, prefix=SHARD_PREFIX, max_clips_per_shard=CLIPS_PER_SHARD, resume=True, compact=True)
    stored = writer.existing_clip_ids
    previous_seed = writer.stats.get("seed")
    if stored and previous_seed is not None and previous_seed != seed:
        raise ValueError(f"seed: {out} was generated with seed {previous_seed}, not {seed}; use another folder")
    stats = writer.stats.get("generator") or empty_stats()
    pending = [i for i in range(num_clips) if clip_id_for(seed, i) not in stored]
    bar = tqdm(total=num_clips, initial=num_clips - len(pending), unit="clip", disable=not progress,
               desc="sim generate", dynamic_ncols=True,
               bar_format=BAR_FORMAT)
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


# ----------------------------------------------------------------------------------------------
# split runs: blocks per rank, then one merge


def num_blocks(num_clips: int) -> int:
    """Blocks (= shards of a one-machine run) that num_clips clips fill."""
    return math.ceil(num_clips / CLIPS_PER_SHARD)


def block_clips(block: int, num_clips: int) -> range:
    """Clip indices of block `block` in a run of num_clips clips."""
    return range(block * CLIPS_PER_SHARD, min((block + 1) * CLIPS_PER_SHARD, num_clips))


def block_folder(out: Path, block: int) -> Path:
    return out / PARTS_DIR / f"block-{block:06d}"


def _generate_rank(out: Path, num_clips: int, seed: int, workers: int, cfg: ClipConfig, progress: bool,
                   rank: int, world_size: int) -> dict[str, Any]:
    """Write this rank's blocks (block b: clips b*CLIPS_PER_SHARD.. of the run) into out/parts/block-b/."""
    mine = [b for b in range(num_blocks(num_clips)) if b % world_size == rank]
    ranges = {b: block_clips(b, num_clips) for b in mine}
    writers, stats, pending = {}, {}, []
    for b in mine:
        w = ShardWriter(block_folder(out, b), prefix=SHARD_PREFIX, max_clips_per_shard=CLIPS_PER_SHARD,
                        resume=True, compact=True)
        split = w.stats.get("split")
        if w.num_clips and (w.stats.get("seed"), split) != (seed, dict(num_clips=num_clips, block=b)):
            w.abort_open_shard()
            raise ValueError(f"--out: {block_folder(out, b)} belongs to another run (seed {w.stats.get('seed')}, "
                             f"split {split}), not seed {seed} with {num_clips} clips; use another folder")
        writers[b], stats[b] = w, w.stats.get("generator") or empty_stats()
        pending += [i for i in ranges[b] if clip_id_for(seed, i) not in w]
    total = sum(len(r) for r in ranges.values())
    bar = tqdm(total=total, initial=total - len(pending), unit="clip", disable=not progress,
               desc=f"sim generate rank {rank}/{world_size}", dynamic_ncols=True,
               bar_format=BAR_FORMAT)
    tic, last = time.perf_counter(), time.perf_counter()
    try:
        for index, res in _results(seed, pending, workers, cfg):
            b = index // CLIPS_PER_SHARD
            st = stats[b]
            _update_stats(st, res)
            now = time.perf_counter()
            st["wall_seconds"] += now - last
            last = now
            writers[b].write(res.clip, stats=dict(seed=seed, generator=st, split=dict(num_clips=num_clips, block=b)))
            bar.update(1)
    except BaseException:
        for w in writers.values():
            w.abort_open_shard()
        raise
    for b, w in writers.items():
        w.close(dict(seed=seed, generator=stats[b], split=dict(num_clips=num_clips, block=b)))
    bar.close()
    return dict(out=str(out), rank=rank, world_size=world_size, blocks=mine, clips=total,
                seconds=time.perf_counter() - tic,
                next=f"after every rank has finished: pointworld sim merge --out {out}")


def _add_counts(total: dict[str, Any], part: dict[str, Any]) -> dict[str, Any]:
    """total += part over nested dicts of numbers (generator statistics: every leaf is a count or seconds, so
    blocks add; wall_seconds becomes the sum of the ranks' busy time, not elapsed time). Returns total."""
    for k, v in part.items():
        if isinstance(v, dict):
            _add_counts(total.setdefault(k, {}), v)
        else:
            total[k] = total.get(k, 0) + v
    return total


def merge_parts(out: str | Path) -> dict[str, Any]:
    """Join the blocks of a split run (out/parts/block-*) into the shard folder `out`: hard links (copies
    across file systems) named as a one-machine run names its shards, and one manifest. Refuses while a
    block is missing or unfinished, naming the ranks to rerun; the blocks stay, so merging again is safe."""
    out = Path(out)
    root = out / PARTS_DIR
    if not root.is_dir():
        raise ValueError(f"--out: {out} has no {PARTS_DIR}/ folder; run `pointworld sim generate --rank R "
                         "--world-size W` first")
    top = out / MANIFEST_NAME
    if top.is_file() and not (load_manifest(out).get("stats") or {}).get("merged_blocks"):
        raise ValueError(f"--out: {top} was written by a one-machine run, not a merge; merging would replace it. "
                         "Use a new --out for split runs")
    folders = sorted(p for p in root.iterdir() if p.is_dir() and p.name.startswith("block-"))
    if not folders:
        raise ValueError(f"--out: {root} holds no block folders yet; run the ranks first")
    manifests = {int(p.name.split("-")[1]): load_manifest(p) for p in folders if (p / MANIFEST_NAME).is_file()}
    splits = {json.dumps(m["stats"].get("split", {}).get("num_clips")) for m in manifests.values()}
    seeds = {m["stats"].get("seed") for m in manifests.values()}
    if len(splits) != 1 or len(seeds) != 1 or None in seeds:
        raise ValueError(f"--out: the blocks under {root} come from different runs (seeds {sorted(map(str, seeds))}, "
                         f"clip counts {sorted(splits)}); use one folder per run")
    num_clips = json.loads(splits.pop())
    seed = seeds.pop()
    nb = num_blocks(num_clips)
    missing = []
    for b in range(nb):
        if b not in manifests or manifests[b]["num_clips"] != len(block_clips(b, num_clips)):
            missing.append(b)
    if missing:
        raise ValueError(f"--out: blocks {missing[:8]}{' ...' if len(missing) > 8 else ''} of {nb} are missing or "
                         "unfinished; rerun the ranks that own them (block b belongs to rank b mod world_size), "
                         "then merge again")
    shards, n = [], 0
    for b in range(nb):
        for entry in manifests[b]["shards"]:
            name = shard_file_name(SHARD_PREFIX, n)
            tmp = out / f".{name}.tmp"
            if tmp.exists():
                tmp.unlink()
            try:
                os.link(block_folder(out, b) / entry["file"], tmp)
            except OSError:
                shutil.copyfile(block_folder(out, b) / entry["file"], tmp)
            os.replace(tmp, out / name)
            shards.append(dict(entry, file=name))
            n += 1
    generator = empty_stats()
    for b in range(nb):
        _add_counts(generator, manifests[b]["stats"]["generator"])
    stats = dict(seed=seed, generator=generator, merged_blocks=nb)
    manifest = _build_manifest(SHARD_PREFIX, CLIPS_PER_SHARD, shards, stats)
    atomic_write_text(out / MANIFEST_NAME, json.dumps(manifest, indent=1, allow_nan=False) + "\n")
    manifest["summary"] = summarize(stats["generator"], manifest["num_clips"])
    return manifest
