"""Time batched torch FK and robot-flow construction for both embodiments; prints one JSON object.

Run: .venv/bin/python benchmarks/bench_robots_fk.py [--batch 256] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from pointworld.robots import compute_robot_flows, get_embodiment
from pointworld.types import RobotTrajectory


def _time(fn, repeats: int) -> float:
    fn()
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - start) / repeats * 1e3


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    result = {"batch": args.batch, "threads": args.threads}
    for name in ("droid_panda_2f85", "free_2f85"):
        emb = get_embodiment(name)
        pose = np.tile(
            [0.0, -0.4, 0.0, -2.0, 0.0, 1.6, 0.8] if name == "droid_panda_2f85" else [0, 0, 0.4, 1, 0, 0, 0], (11, 1)
        )
        qpos = emb.qpos_from_pose_and_openness(pose, np.linspace(1, 0, 11))
        q = torch.tensor(np.resize(qpos, (args.batch, emb.nq)))
        for dtype in (torch.float32, torch.float64):
            qd = q.to(dtype)
            qg = qd.clone().requires_grad_(True)
            result[f"{name}_fk_ms_{str(dtype)[6:]}"] = _time(lambda qd=qd, tree=emb.tree: tree.forward(qd), 30)
            result[f"{name}_fk_backward_ms_{str(dtype)[6:]}"] = _time(
                lambda qg=qg, tree=emb.tree: tree.forward(qg)[..., :3, 3].sum().backward(), 10
            )
        traj = RobotTrajectory(name, qpos, np.linspace(1, 0, 11)[:, None].astype(np.float32))
        result[f"{name}_robot_flows_T11_R500_ms"] = _time(lambda traj=traj: compute_robot_flows(traj), 10)
    print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in result.items()}))


if __name__ == "__main__":
    main()
