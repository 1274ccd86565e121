"""Cost of read-time shard verification: per-record digest vs reading, decoding and full data loading.

For every clip of a shard folder this times, in one process and one thread:
    read      the record's member bytes from the tar (ShardIndex's random access, page cache warm)
    crc32     the per-record digest the readers check (shards.record_digest)
    sha256    the same bytes through sha256 (what verifying with the manifest's strong hash would cost)
    decode    the bytes -> RawClip (np.load of every member, checks)
    flow      RawClip -> FlowClip (Table 1 preprocessing, the rest of what the training data loader does)
and reports the digest's share of reading (read + decode) and of data loading (read + decode + flow),
plus the ShardIndex.read wall time with and without verification. Prints one JSON object.

Run: .venv/bin/python benchmarks/shard_read.py [--data DIR] [--clips 6] [--repeats 5]
Without --data it generates --clips simulated clips (pointworld.sim, default settings; compact records, as
`sim generate` writes them) in a temporary folder. Either way the clips are also rewritten as plain records
(4-15x more bytes to digest per clip, decoding without decompression): the worst case for the digest.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import statistics
import tempfile
import time
from pathlib import Path

import torch


def _best(fn, repeats: int) -> float:
    """Fastest of `repeats` calls, milliseconds (the least disturbed by other work on a shared machine)."""
    times = []
    for _ in range(repeats):
        tic = time.perf_counter()
        fn()
        times.append(time.perf_counter() - tic)
    return min(times) * 1e3


def _sha256(fields: dict[str, bytes]) -> str:
    h = hashlib.sha256()
    for name in sorted(fields):
        h.update(fields[name])
    return h.hexdigest()


def measure(folder: Path, repeats: int) -> dict:
    from pointworld.config import PreprocessConfig
    from pointworld.data.dataset import ShardIndex
    from pointworld.data.pipeline import build_flow_clip
    from pointworld.data.shards import decode_clip, read_fields, record_digest

    index = ShardIndex(folder)
    cfg = PreprocessConfig()
    rows = []
    for i in range(len(index)):
        name, clip_id = index.locate(i)
        path = folder / name
        spans = index._shard_spans(name)[clip_id]

        def read(path=path, clip_id=clip_id, spans=spans):
            with open(path, "rb") as f:
                return read_fields(f, path, clip_id, spans)

        fields = read()
        raw = decode_clip(clip_id, fields)
        row = {
            "bytes": sum(len(v) for v in fields.values()),
            "read_ms": _best(read, repeats),
            "crc32_ms": _best(lambda fields=fields: record_digest(fields), repeats),
            "sha256_ms": _best(lambda fields=fields: _sha256(fields), repeats),
            "decode_ms": _best(lambda fields=fields, clip_id=clip_id: decode_clip(clip_id, fields), repeats),
            "flow_ms": _best(lambda raw=raw: build_flow_clip(raw, cfg, None), max(1, repeats // 2 + 1)),
        }
        saved, checked, unchecked = index.clip_digests[i], [], []
        for _ in range(repeats):  # interleaved, so load changes on the shared machine hit both alike
            index.clip_digests[i] = saved
            checked.append(_best(lambda i=i: index.read(i), 1))
            index.clip_digests[i] = None  # the same read without verification
            unchecked.append(_best(lambda i=i: index.read(i), 1))
        index.clip_digests[i] = saved
        row["index_read_checked_ms"], row["index_read_unchecked_ms"] = min(checked), min(unchecked)
        rows.append(row)

    def total(key: str) -> float:
        return sum(r[key] for r in rows)

    reading = total("read_ms") + total("decode_ms")
    loading = reading + total("flow_ms")
    return {
        "clips": len(rows),
        "mean_clip_mb": statistics.mean(r["bytes"] for r in rows) / 1e6,
        "per_clip_ms": {k: total(k) / len(rows) for k in rows[0] if k.endswith("_ms")},
        "crc32_share_of_reading": total("crc32_ms") / reading,
        "crc32_share_of_loading": total("crc32_ms") / loading,
        "sha256_share_of_reading": total("sha256_ms") / reading,
        "sha256_share_of_loading": total("sha256_ms") / loading,
        "index_read_checked_over_unchecked": total("index_read_checked_ms") / total("index_read_unchecked_ms"),
        "crc32_gb_per_s": sum(r["bytes"] for r in rows) / total("crc32_ms") / 1e6,
        "sha256_gb_per_s": sum(r["bytes"] for r in rows) / total("sha256_ms") / 1e6,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=None, help="shard folder (default: generate one)")
    parser.add_argument("--clips", type=int, default=6, help="clips to generate without --data")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    from pointworld.data.shards import ShardWriter, read_shards

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.data
        if folder is None:
            from pointworld.sim.generate import generate

            folder = Path(tmp) / "shards"
            generate(folder, args.clips, seed=0, workers=0, progress=False)
        plain = Path(tmp) / "plain"
        with ShardWriter(plain, max_clips_per_shard=16, compact=False) as writer:
            for clip in read_shards(folder):
                writer.write(clip)
        result = {"data": str(args.data) if args.data else f"generated: {args.clips} sim clips, seed 0",
                  "repeats": args.repeats, "threads": 1, "as_stored": measure(folder, args.repeats),
                  "plain_records": measure(plain, args.repeats)}
    print(json.dumps(_rounded(result), indent=1))


def _rounded(value):
    if isinstance(value, float):
        return round(value, 4)
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    return value


if __name__ == "__main__":
    main()
