"""Write the first N clips of a shard folder into a new shard folder (compact encoding), for data-scaling runs.

    python recipes/subset_shards.py SRC DST N

Clip i of a `pointworld sim generate` run depends only on (seed, i), so the first N clips of a big folder are
exactly what `--num-clips N` with the same seed would have made; copying them saves regenerating. Resumes: a
DST that already holds some of them keeps them.
"""

from __future__ import annotations

import json
import sys

from pointworld.data.shards import ShardWriter, load_manifest, read_shards


def main(argv: list[str]) -> int:
    if len(argv) != 3 or not argv[2].isdigit() or int(argv[2]) < 1:
        raise SystemExit(__doc__)
    src, dst, n = argv[0], argv[1], int(argv[2])
    manifest = load_manifest(src)
    if manifest["num_clips"] < n:
        raise ValueError(f"N: {src} holds {manifest['num_clips']} clips, fewer than {n}")
    stats = dict(manifest.get("stats") or {}, subset_of=str(src), subset_clips=n)
    with ShardWriter(dst, prefix=manifest["prefix"], max_clips_per_shard=manifest["max_clips_per_shard"],
                     compact=True) as writer:
        for k, clip in enumerate(read_shards(src)):
            if k >= n:
                break
            if clip.clip_id not in writer:
                writer.write(clip)
        out = writer.close(stats)
    print(json.dumps({"out": dst, "num_clips": out["num_clips"], "total_bytes": out["total_bytes"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
