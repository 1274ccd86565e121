"""Size and speed of the compact shard encoding (data.flow_codec) against plain `.npy` members.

For the first --clips records of a shard folder (plain or compact; compact ones are expanded first) this
measures, in one process and one thread:
    bytes      plain and compact record sizes (all members), and the scene-flow members alone
    encode     plain members -> compact members (what the writer adds per clip)
    decode     compact members -> plain members (what every read adds per clip)
    load       plain members -> RawClip (shards.decode_clip, for scale: what reading costs anyway)
Prints one JSON object: per-clip means, the compression ratios and decode's share of decode + load.

Run: .venv/bin/python benchmarks/flow_codec.py --data DIR [--clips 8] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch


def _best(fn, repeats: int) -> float:
    """Fastest of `repeats` calls, milliseconds (the least disturbed by other work on a shared machine)."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(1000 * (time.perf_counter() - t0))
    return min(times)


def main() -> None:
    from pointworld.data.flow_codec import compact_fields, expand_fields
    from pointworld.data.shards import decode_clip, load_manifest, read_fields, scan_shard

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="shard folder")
    p.add_argument("--clips", type=int, default=8)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    torch.set_num_threads(1)
    root = Path(args.data)
    records = []
    for shard in load_manifest(root)["shards"]:
        path = root / shard["file"]
        with open(path, "rb") as f:
            for clip_id, spans in scan_shard(path).items():
                records.append((clip_id, expand_fields(read_fields(f, path, clip_id, spans))))
                if len(records) >= args.clips:
                    break
        if len(records) >= args.clips:
            break
    rows = []
    for clip_id, plain in records:
        compact = compact_fields(plain)
        assert expand_fields(compact) == plain, clip_id  # the benchmark only reports a lossless codec
        rows.append({
            "plain_bytes": sum(map(len, plain.values())),
            "compact_bytes": sum(map(len, compact.values())),
            "flow_plain_bytes": sum(len(v) for k, v in plain.items() if "scene_flows" in k),
            "flow_compact_bytes": sum(len(v) for k, v in compact.items() if "scene_flows" in k),
            "encode_ms": _best(lambda p=plain: compact_fields(p), args.repeats),
            "decode_ms": _best(lambda c=compact: expand_fields(c), args.repeats),
            "load_ms": _best(lambda i=clip_id, p=plain: decode_clip(i, p), args.repeats),
        })
    mean = {k: statistics.fmean(r[k] for r in rows) for k in rows[0]}
    print(json.dumps({
        "data": str(root), "clips": len(rows), "per_clip_mean": mean,
        "record_ratio": mean["plain_bytes"] / mean["compact_bytes"],
        "flow_ratio": mean["flow_plain_bytes"] / mean["flow_compact_bytes"],
        "decode_share_of_read": mean["decode_ms"] / (mean["decode_ms"] + mean["load_ms"]),
        "decode_mb_per_s": mean["plain_bytes"] / 1e3 / mean["decode_ms"],
    }, indent=1))  # fmt: skip


if __name__ == "__main__":
    main()
