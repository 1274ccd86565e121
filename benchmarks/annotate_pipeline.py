"""Time the annotation pipeline stage by stage on one episode; prints JSON.

    OMP_NUM_THREADS=1 python benchmarks/annotate_pipeline.py --episode EP [--max-clips 3]

Stages: read (episode files), depth (SGBM, every aligned frame of both external cameras), extrinsics
(robot-depth refinement), clips (per kept window: robot masks by ray casting, LK tracking, lifting, DBSCAN,
normals, shard writing). Reports seconds per stage, per aligned frame for depth and per clip for clips.

    OMP_NUM_THREADS=1 python benchmarks/annotate_pipeline.py --episode EP --solvers

--solvers times the refinement alone, side by side on the same depth: Gauss-Newton (the default), Adam with
the z-buffer every 10 steps, and Adam with the z-buffer every step (the per-step work of the earlier
refinement), each with its extrinsic error against the truth of a synthetic episode, in seconds and in
units of this run's 2048^3 float32 matmul (the machine is shared and noisy: compare within one run).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from matmul_unit import matmul_seconds
from pointworld.annotate.pipeline import AnnotateConfig, annotate_episode


def solvers(episode: Path) -> dict:
    """Refinement alone, per solver, on one depth computation of `episode`."""
    import dataclasses
    import time

    import numpy as np

    from pointworld.annotate.episode import align_episode
    from pointworld.annotate.extrinsics import pose_error, refine_extrinsics, robot_points_base, robot_surface
    from pointworld.annotate.pipeline import episode_depth, load_episode
    from pointworld.robots.embodiments import get_embodiment

    cfg = AnnotateConfig()
    ep = load_episode(episode)
    al = align_episode(ep, cfg.downsample)
    cams = ep.external_cameras
    depth, _ = episode_depth(al, cams, cfg)
    emb = get_embodiment(ep.embodiment)
    qpos = emb.full_qpos(al.joints, (1.0 - al.gripper_closed)[:, None])
    T_data = np.stack([ep.cameras[c].T_base_cam for c in cams])
    intr = [ep.cameras[c].intrinsics for c in cams]
    truth = None
    if (episode / "truth" / "truth.json").is_file():
        meta = json.loads((episode / "truth" / "truth.json").read_text())
        truth = np.stack([np.array(meta["T_base_cam"][c]) for c in cams])
    pts = robot_points_base(emb, robot_surface(emb, cfg.refinement.robot_points, cfg.refinement.seed), qpos)
    unit = matmul_seconds()
    rows = {}
    variants = {"gauss_newton": dict(solver="gauss_newton"), "adam_zbuffer_every_10": dict(solver="adam"),
                "adam_zbuffer_every_step": dict(solver="adam", visibility_every=1)}
    for name, kw in variants.items():
        rc = dataclasses.replace(cfg.refinement, **kw)
        tic = time.perf_counter()
        res = refine_extrinsics(T_data, intr, depth, pts, rc)
        sec = time.perf_counter() - tic
        row = dict(seconds=sec, matmul_units=sec / unit, steps=len(res.history), l1_after_mm=1000 * res.l1_after)
        if truth is not None:
            row["error_mm_deg"] = [list(pose_error(res.T_base_cam[v], truth[v])) for v in range(len(cams))]
        rows[name] = row
    base = rows["adam_zbuffer_every_step"]["seconds"]
    for row in rows.values():
        row["speedup_vs_adam_every_step"] = base / row["seconds"]
    return dict(episode=str(episode), matmul_2048_fp32_seconds=unit, solvers=rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--episode", type=Path, required=True)
    ap.add_argument("--max-clips", type=int, default=3)
    ap.add_argument("--solvers", action="store_true", help="time the refinement solvers side by side instead")
    args = ap.parse_args()
    if args.solvers:
        print(json.dumps(solvers(args.episode), indent=1))
        return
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
