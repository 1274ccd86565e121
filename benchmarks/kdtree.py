"""Nearest-robot-point queries (Table 2's d_t and the robot-follow index): scipy's default kd-tree,
`pointworld.geometry.neighbors.robot_kdtree` and the certified GEMM search (`pointworld.geometry.nearest_gemm`,
what `nearest_robot_points` takes for up to GEMM_MAX_ROBOT_POINTS robot points), on the same clouds, interleaved.

    .venv/bin/python benchmarks/kdtree.py                       # synthetic scenes (benchmarks/model.py's clouds)
    .venv/bin/python benchmarks/kdtree.py --data DIR --clips 8  # also real clips of a shard folder

Prints one JSON object: per case the time of one step's search (process CPU ms, median over rounds; the trees'
build + query), the ratios (speedup: robot_kdtree over the default tree; gemm_speedup: the GEMMs over
robot_kdtree) and whether the distances are bit-identical to the default tree's.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

import numpy as np
from scipy.spatial import cKDTree

from pointworld.geometry.nearest_gemm import nearest_points_gemm
from pointworld.geometry.neighbors import robot_kdtree


def _default(points: np.ndarray) -> cKDTree:
    return cKDTree(points)


def time_case(scene: np.ndarray, robot: np.ndarray, rounds: int) -> dict:
    """scene (N, 3), robot (T, R, 3): all N scene points searched at every step, the three searches in turn."""
    searches = {
        "default": lambda: np.stack([_default(r).query(scene, k=1)[0] for r in robot]),
        "robot_kdtree": lambda: np.stack([robot_kdtree(r).query(scene, k=1)[0] for r in robot]),
        "gemm": lambda: nearest_points_gemm(scene, robot)[0],
    }
    times = {name: [] for name in searches}
    results = {}
    for _ in range(rounds):
        for name, search in searches.items():
            t = time.process_time()
            results[name] = search()
            times[name].append((time.process_time() - t) / len(robot))
    ms = {name: 1e3 * statistics.median(v) for name, v in times.items()}
    return {
        "scene_points": len(scene), "robot_points": robot.shape[1], "steps": robot.shape[0],
        "default_ms_per_step": ms["default"], "robot_kdtree_ms_per_step": ms["robot_kdtree"],
        "gemm_ms_per_step": ms["gemm"], "speedup": ms["default"] / ms["robot_kdtree"],
        "gemm_speedup": ms["robot_kdtree"] / ms["gemm"],
        "distances_identical": bool(np.array_equal(results["default"], results["robot_kdtree"])),
        "gemm_distances_identical": bool(np.array_equal(results["default"], results["gemm"])),
    }  # fmt: skip


def synthetic_cases(rounds: int) -> list[dict]:
    sys.path.insert(0, __file__.rsplit("/", 1)[0])
    from model import make_clip

    rows = []
    for n, r in ((1000, 500), (3000, 500), (12000, 500), (3000, 1000), (3000, 2000)):
        clip = make_clip(np.random.default_rng(0), n, r, 10)
        row = time_case(clip.scene.points.astype(np.float64), clip.robot.positions.astype(np.float64), rounds)
        rows.append({"source": "synthetic", **row})
        print(f"synthetic N={n} R={r}: {row['speedup']:.2f}x, gemm {row['gemm_speedup']:.2f}x", file=sys.stderr)
    return rows


def data_cases(folder: str, clips: int, rounds: int) -> list[dict]:
    from pointworld.data.opening import open_shards

    rows = []
    for i, clip in enumerate(open_shards(folder, train=False, seed=0, num_cameras=None)):
        if i >= clips:
            break
        row = time_case(clip.scene.points.astype(np.float64), clip.robot.positions.astype(np.float64), rounds)
        rows.append({"source": folder, "clip": clip.clip_id, **row})
        print(f"{clip.clip_id}: N={row['scene_points']} R={row['robot_points']} {row['speedup']:.2f}x, "
              f"gemm {row['gemm_speedup']:.2f}x", file=sys.stderr)  # fmt: skip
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
