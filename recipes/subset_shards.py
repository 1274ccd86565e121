"""Write the first N clips of a pool of shard folders into a new shard folder (compact encoding), for the
data-scaling runs of recipes/scaling.sh.

    python recipes/subset_shards.py SRC [SRC ...] DST N

The pool is the clips of the SRC folders in the order given (each folder in its own stored order), so clip i
of the pool is the same clip in every subset and the subsets nest: the first 32 are inside the first 64, and
so on. Clip i of a `pointworld sim generate` run depends only on (seed, i), so the first N clips of one big
folder are exactly what `--num-clips N` with that seed makes; several folders of different seeds pool
disjoint clips (their ids carry the seed). Resumes: a DST that already holds a prefix of the N clips keeps
them; a DST holding any other clip is refused (it belongs to another pool).
"""

from __future__ import annotations

import json
import sys
from collections.abc import Iterator

from pointworld.data.shards import ShardWriter, list_clip_ids, load_manifest, read_shards
from pointworld.types import RawClip


def pool_clip_ids(sources: list[str]) -> list[str]:
    """Clip ids of the pool in order; a clip id in two sources is refused (the subsets would not nest)."""
    ids: list[str] = []
    seen: dict[str, str] = {}
    for src in sources:
        for cid in list_clip_ids(src):
            if cid in seen:
                raise ValueError(f"SRC: clip {cid!r} is in both {seen[cid]} and {src}; pool disjoint folders")
            seen[cid] = src
            ids.append(cid)
    return ids


def pool_clips(sources: list[str]) -> Iterator[RawClip]:
    for src in sources:
        yield from read_shards(src)


def main(argv: list[str]) -> int:
    if len(argv) < 3 or not argv[-1].isdigit() or int(argv[-1]) < 1:
        raise SystemExit(__doc__)
    sources, dst, n = argv[:-2], argv[-2], int(argv[-1])
    manifests = [load_manifest(src) for src in sources]
    ids = pool_clip_ids(sources)
    if len(ids) < n:
        raise ValueError(f"N: the pool {sources} holds {len(ids)} clips, fewer than {n}")
    wanted = ids[:n]
    first = manifests[0]
    stats = {"subset_of": [str(s) for s in sources], "subset_clips": n,
             "source_seeds": [(m.get("stats") or {}).get("seed") for m in manifests],
             "source_clips": [m["num_clips"] for m in manifests]}  # fmt: skip
    with ShardWriter(dst, prefix=first["prefix"], max_clips_per_shard=first["max_clips_per_shard"],
                     compact=True) as writer:
        stray = sorted(writer.existing_clip_ids - set(wanted))
        if stray:
            raise ValueError(f"DST: {dst} holds clips outside the first {n} of this pool ({stray[:3]}); "
                             "use an empty folder")
        writer.set_stats(stats)
        for k, clip in enumerate(pool_clips(sources)):
            if k >= n:
                break
            if clip.clip_id != wanted[k]:
                raise ValueError(f"SRC: clip {k} read as {clip.clip_id!r}, listed as {wanted[k]!r}")
            if clip.clip_id not in writer:
                writer.write(clip)
        out = writer.close(stats)
    print(json.dumps({"out": dst, "num_clips": out["num_clips"], "total_bytes": out["total_bytes"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
