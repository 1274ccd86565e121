"""`pointworld data ...`: inspect and verify shard folders."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from pointworld.reporting import emit


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "data",
        help="inspect and verify clip shard folders",
        description="Inspect and verify a clip shard folder (WebDataset tar shards + manifest.json).",
    )
    data_sub = parser.add_subparsers(dest="data_command", metavar="SUBCOMMAND")
    data_sub.required = True

    info = data_sub.add_parser(
        "info",
        help="summarise a shard folder: shards, clips, domains, stats",
        description="Summarise a shard folder from its manifest (reads no shard data; checks that every "
        "listed shard is there with its recorded size): shard and clip counts, bytes, clips per domain and "
        "category, and the generator's stats. A missing or truncated shard exits 1 naming it.",
    )
    info.add_argument("dir", help="shard folder (holds manifest.json)")
    info.add_argument("--json", action="store_true", help="print one JSON object")
    info.set_defaults(func=_info)

    verify = data_sub.add_parser(
        "verify",
        help="check every shard's size and sha256 against the manifest and decode every clip",
        description="Check every shard's size and sha256 against the manifest and decode every clip. "
        "Exit status: 0 intact, 1 corrupt (the first problem is reported), 2 not a shard folder.",
    )
    verify.add_argument("dir", help="shard folder (holds manifest.json)")
    verify.add_argument("--json", action="store_true", help="print one JSON object")
    verify.set_defaults(func=_verify)

    export = data_sub.add_parser(
        "export",
        help="write a shard folder in another layout (--format official: the released PointWorld WebDataset)",
        description="Write every clip of a shard folder in the layout of the released PointWorld data (DROID "
        "WebDataset: float16 flows, int8 normals, JPEG images, uint16 mm depth, world->camera extrinsics), "
        "readable by the release's loader and by `pointworld eval`. Clips must use the DROID robot.",
    )
    export.add_argument("dir", help="our shard folder (holds manifest.json)")
    export.add_argument("out", help="output folder for official-NNNNNN.tar")
    export.add_argument("--format", choices=("official",), required=True)
    export.add_argument("--max-clips-per-shard", type=int, default=32)
    export.add_argument("--json", action="store_true", help="print one JSON object")
    export.set_defaults(func=_export)


def _info(args: argparse.Namespace) -> int:
    from pointworld.data.shards import check_shard_sizes, load_manifest

    manifest = load_manifest(args.dir)
    check_shard_sizes(args.dir, manifest)  # a summary of shards that are not whole would mislead
    result: dict[str, Any] = {
        "dir": args.dir,
        "schema_version": manifest["schema_version"],
        "num_shards": len(manifest["shards"]),
        "num_clips": sum(e["num_clips"] for e in manifest["shards"]),
        "total_bytes": sum(e["bytes"] for e in manifest["shards"]),
        "max_clips_per_shard": manifest.get("max_clips_per_shard"),
        "domains": manifest.get("domains", {}),
        "categories": manifest.get("categories", {}),
        "stats": manifest.get("stats", {}),
        "shards": {e["file"]: {"num_clips": e["num_clips"], "bytes": e["bytes"]} for e in manifest["shards"]},
    }
    emit(result, args.json)
    return 0


def _verify(args: argparse.Namespace) -> int:
    from pointworld.data.shards import load_manifest, verify_shards

    load_manifest(args.dir)  # not a shard folder at all is bad input (exit 2), not corruption
    try:
        summary = verify_shards(args.dir)
    except ValueError as exc:
        if args.json:
            emit({"dir": args.dir, "ok": False, "error": str(exc)}, True)
        else:
            print(f"pointworld data verify: corrupt: {exc}", file=sys.stderr)
        return 1
    emit({"dir": args.dir, "ok": True, **{k: v for k, v in summary.items() if k != "root"}}, args.json)
    return 0


def _export(args: argparse.Namespace) -> int:
    from pointworld.data.official_shards import export_official

    emit(export_official(args.dir, args.out, args.max_clips_per_shard), args.json)
    return 0
