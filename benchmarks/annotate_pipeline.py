"""Time the annotation pipeline stage by stage on one episode; prints JSON.

    OMP_NUM_THREADS=1 python benchmarks/annotate_pipeline.py --episode EP [--max-clips 3]

Stages: read (episode files), depth (SGBM, every aligned frame of both external cameras), extrinsics
(robot-depth refinement), clips (per kept window: robot masks by ray casting, LK tracking, lifting, DBSCAN,
normals, shard writing). Reports seconds per stage, per aligned frame for depth and per clip for clips.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from pointworld.annotate.pipeline import AnnotateConfig, annotate_episode


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--episode", type=Path, required=True)
    ap.add_argument("--max-clips", type=int, default=3)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        s = annotate_episode(args.episode, Path(tmp) / "out", AnnotateConfig(max_clips=args.max_clips), progress=False)
    sec = s["seconds"]
    frames = s["aligned_frames"] * 2
    print(json.dumps(dict(
        episode=s["episode"], aligned_frames=s["aligned_frames"], clips=s["clips"], seconds=sec,
        depth_ms_per_camera_frame=1000 * sec["depth"] / frames,
        clip_seconds_each=sec["clips"] / max(s["clips"], 1), total_seconds=s["seconds_this_run"],
        points_kept_fraction=s["points_kept_fraction"]), indent=1))


if __name__ == "__main__":
    main()
