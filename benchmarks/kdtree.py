"""Nearest-robot-point queries (Table 2's d_t and the robot-follow index): scipy's default kd-tree against
`pointworld.geometry.neighbors.robot_kdtree`, on the same clouds, interleaved.

    .venv/bin/python benchmarks/kdtree.py                       # synthetic scenes (benchmarks/model.py's clouds)
    .venv/bin/python benchmarks/kdtree.py --data DIR --clips 8  # also real clips of a shard folder

Prints one JSON object: per case the build + query time of one step (process CPU ms, median over rounds),
the ratio, and whether the distances are bit-identical.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

import numpy as np
from scipy.spatial import cKDTree

from pointworld.geometry.neighbors import robot_kdtree


def _default(points: np.ndarray) -> cKDTree:
    return cKDTree(points)


def time_case(scene: np.ndarray, robot: np.ndarray, rounds: int) -> dict:
    """scene (N, 3), robot (T, R, 3): one tree per step, all N scene points queried, both builders in turn."""
    times = {"default": [], "robot_kdtree": []}
    results = {}
    for _ in range(rounds):
        for name, build in (("default", _default), ("robot_kdtree", robot_kdtree)):
            t = time.process_time()
            results[name] = [build(r).query(scene, k=1)[0] for r in robot]
            times[name].append((time.process_time() - t) / len(robot))
    old, new = statistics.median(times["default"]), statistics.median(times["robot_kdtree"])
    return {
        "scene_points": len(scene), "robot_points": robot.shape[1], "steps": robot.shape[0],
        "default_ms_per_step": 1e3 * old, "robot_kdtree_ms_per_step": 1e3 * new, "speedup": old / new,
        "distances_identical": all(np.array_equal(a, b) for a, b in zip(results["default"], results["robot_kdtree"])),
    }  # fmt: skip


def synthetic_cases(rounds: int) -> list[dict]:
    sys.path.insert(0, __file__.rsplit("/", 1)[0])
    from model import make_clip

    rows = []
    for n, r in ((1000, 500), (3000, 500), (12000, 500), (3000, 2000)):
        clip = make_clip(np.random.default_rng(0), n, r, 10)
        row = time_case(clip.scene.points.astype(np.float64), clip.robot.positions.astype(np.float64), rounds)
        rows.append({"source": "synthetic", **row})
        print(f"synthetic N={n} R={r}: {row['speedup']:.2f}x", file=sys.stderr)
    return rows


def data_cases(folder: str, clips: int, rounds: int) -> list[dict]:
    from pointworld.data.opening import open_shards

    rows = []
    for i, clip in enumerate(open_shards(folder, train=False, seed=0, num_cameras=None)):
        if i >= clips:
            break
        row = time_case(clip.scene.points.astype(np.float64), clip.robot.positions.astype(np.float64), rounds)
        rows.append({"source": folder, "clip": clip.clip_id, **row})
        print(f"{clip.clip_id}: N={row['scene_points']} R={row['robot_points']} {row['speedup']:.2f}x", file=sys.stderr)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", help="a shard folder; its first --clips clips are timed too")
    ap.add_argument("--clips", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    rows = synthetic_cases(args.rounds)
    if args.data:
        rows += data_cases(args.data, args.clips, args.rounds)
    json.dump({"cases": rows}, sys.stdout, indent=1)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
