"""The planning part of `pointworld demo`: plan one task with the shipped model on a new scene (the quick
MPPI profile, so the demo stays within its 5 minutes on a CPU), execute it with the simulated Franka, and
add the planned vs executed outcome below the demo's prediction picture.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

DEMO_FAMILY = "push_box"
DEMO_PLAN_SEED = 7
"""Seed of the demo's planning scene: the benchmark draws its configurations from seed 0."""
DEMO_PROFILE = "quick"


def _stack_pngs(top: Path, bottom: Path, out: Path) -> None:
    """Write `top` above `bottom` (widths padded with white) into `out`, atomically."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.image as mpimg

    from pointworld.atomic import atomic_write_bytes

    a, b = mpimg.imread(str(top))[..., :3], mpimg.imread(str(bottom))[..., :3]
    width = max(a.shape[1], b.shape[1])
    pad = [np.pad(x, ((0, 0), (0, width - x.shape[1]), (0, 0)), constant_values=1.0) for x in (a, b)]
    buf = io.BytesIO()
    mpimg.imsave(buf, np.concatenate(pad, axis=0), format="png")
    atomic_write_bytes(out, buf.getvalue())


def add_plan_to_demo(image: Path, world_model, family: str = DEMO_FAMILY, seed: int = DEMO_PLAN_SEED) -> dict[str, Any]:
    """Plan and execute `family`'s task on configuration 0 of `seed` with `world_model`, write plan.png beside
    `image` and append it to `image`. Returns a JSON-ready summary."""
    from pointworld.plan.config import mppi_profile
    from pointworld.plan.families import default_task, make_env
    from pointworld.plan.picture import write_picture
    from pointworld.plan.runner import run_task

    tic = time.perf_counter()
    env = make_env(family, seed, 0)
    task = default_task(family, seed, 0)
    before = env.render_rgb()
    report, arrays = run_task(env, task, "model", mppi_profile(DEMO_PROFILE), world_model)
    after = env.render_rgb()
    env.close()
    plan_image = write_picture(Path(image).with_name("plan.png"), arrays, report, (before, after))
    _stack_pngs(Path(image), plan_image, Path(image))
    return {
        "task": report["task"],
        "profile": DEMO_PROFILE,
        "success": report["success"],
        "start_error_m": report["start_error_m"],
        "predicted_error_m": report["predicted_error_m"],
        "final_error_m": report["final_error_m"],
        "costs": report["plans"][0]["costs"],
        "planning_s": report["planning_s"],
        "model_calls": report["dynamics_calls"],
        "picture": str(plan_image),
        "seconds": time.perf_counter() - tic,
    }
