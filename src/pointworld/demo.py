"""`pointworld demo`: the shipped world model on a scene it has never seen, against the simulator's truth.

1. builds a new simulated scene (MuJoCo; seed DEMO_SEED, which no training or evaluation recipe uses),
   runs a scripted gripper interaction and captures RGB-D from its three cameras;
2. turns the captured views into the model's input (fused scene cloud at t = 0, robot flows of the planned
   gripper motion) with the evaluation pipeline (no augmentation);
3. predicts one second (H = 10 steps of 0.1 s) of point flows with the checkpoint shipped in
   `pointworld/checkpoints/tiny` (or --checkpoint);
4. scores it and the zero_motion and gripper_follow baselines against the simulator's exact flows with the
   evaluation metrics (A.8: per-point, per-step ℓ2 on all / moved / static points);
5. writes demo.png: a captured RGB view, the first predicted step, the last predicted step, the ground
   truth at the last step and the predicted uncertainty;
6. plans a push with the same model on a new Franka scene (MPPI, quick profile, pointworld.plan.demo_plan),
   executes it in simulation and adds the planned vs executed outcome below the picture (--no-plan skips it).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from importlib.resources import files
from pathlib import Path
from typing import Any

import numpy as np

from pointworld.atomic import atomic_open
from pointworld.reporting import emit

DEMO_SEED = 7
"""Simulation seed of the demo scene; the training recipe uses seed 1 and its evaluation seed 2."""
DEMO_CLIP_INDEX = 0
DEMO_CATEGORY = "rigid"
BASELINES = ("zero_motion", "gripper_follow")
METRIC_KEYS = ("l2", "l2_moved", "l2_static", "l2_moved_per_step")


def shipped_checkpoint() -> Path:
    """The folder of the checkpoint shipped inside the package (it may be absent in a source checkout)."""
    return Path(str(files("pointworld") / "checkpoints" / "tiny"))


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="predict one second of point flows in a new simulated scene and compare with the simulator",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", type=Path, default=Path("outputs/demo"), help="output folder (made if missing)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text lines")
    p.add_argument("--checkpoint", type=Path, default=None,
                   help="model checkpoint folder (default: the shipped pointworld/checkpoints/tiny)")
    p.add_argument("--seed", type=int, default=DEMO_SEED, help="simulation seed of the scene")
    p.add_argument("--clip-index", type=int, default=DEMO_CLIP_INDEX, help="clip number within the seed")
    p.add_argument("--category", default=DEMO_CATEGORY,
                   help="interaction: rigid, articulated, deformable, tool or negative")
    p.add_argument("--max-scene-points", type=int, default=None,
                   help="cap on scene points (default: the training cap, Table 1); smaller is faster")
    p.add_argument("--max-robot-points", type=int, default=None,
                   help="robot points per step (default: the training cap, Table 1)")
    p.add_argument("--no-plan", action="store_true",
                   help="skip planning a push with the model and executing it with the simulated Franka")
    p.set_defaults(func=run_demo)


def _preprocess_config(args: argparse.Namespace):
    from pointworld.config import PreprocessConfig

    cfg = PreprocessConfig()
    for field in ("max_scene_points", "max_robot_points"):
        value = getattr(args, field)
        if value is not None:
            if value < 1:
                raise ValueError(f"--{field.replace('_', '-')}: must be at least 1, got {value}")
            cfg = dataclasses.replace(cfg, **{field: value})
    return cfg


def load_world_model(path: Path | None):
    """(WorldModel, checkpoint folder or None). Without a checkpoint: an untrained tiny model, said loudly."""
    import torch

    from pointworld.config import model_preset
    from pointworld.model.inference import WEIGHTS_FILE, WorldModel
    from pointworld.model.pointworld import PointWorldModel

    folder = path if path is not None else shipped_checkpoint()
    if (folder / WEIGHTS_FILE).is_file() or folder.is_file():
        return WorldModel.from_checkpoint(folder, device="cpu"), folder
    if path is not None:
        raise FileNotFoundError(f"--checkpoint: no {WEIGHTS_FILE} in {path}")
    torch.manual_seed(0)
    return WorldModel(PointWorldModel(model_preset("tiny")), device="cpu"), None


def simulate_scene(seed: int, clip_index: int, category: str):
    """The simulated clip (RawClip with RGB-D views, robot motion and exact flows) and its generation info."""
    from pointworld.sim.clip import make_clip
    from pointworld.sim.scene import CATEGORIES

    if category not in CATEGORIES:
        raise ValueError(f"--category: expected one of {list(CATEGORIES)}, got {category!r}")
    if clip_index < 0:
        raise ValueError(f"--clip-index: must be >= 0, got {clip_index}")
    return make_clip(seed, clip_index, category)


def score(predictions: dict[str, np.ndarray], clip) -> dict[str, dict[str, Any]]:
    """The evaluation metrics (same code as `pointworld eval`) of each (H, N, 3) prediction on one clip."""
    from pointworld.config import EvalConfig
    from pointworld.eval.metrics import MetricAccumulator, clip_metrics, movers, point_errors, valid_point_steps

    cfg = EvalConfig()
    valid = valid_point_steps(clip, cfg)
    moved = movers(clip.future_positions, clip.scene.points, valid, cfg.move_threshold)
    out = {}
    for name, positions in predictions.items():
        acc = MetricAccumulator()
        acc.add(clip_metrics(point_errors(positions, clip.future_positions), valid, moved))
        summary = acc.summary()
        out[name] = {k: summary[k] for k in METRIC_KEYS}
    return out


def baseline_predictions(clip, radius: float) -> dict[str, np.ndarray]:
    """(H, N, 3) predictions of the parameter-free baselines on one clip."""
    import torch

    from pointworld.data.collate import collate_clips
    from pointworld.model.baselines import build_parameter_free_baseline

    batch = collate_clips([clip])
    out = {}
    with torch.inference_mode():
        for name in BASELINES:
            positions, _ = build_parameter_free_baseline(name, radius)(batch)
            out[name] = positions.numpy()
    return out


def sigma_summary(log_variance: np.ndarray, clip) -> dict[str, float]:
    """Median predicted σ (mm) over moving and static points at one step; log_variance (N,) in loss units."""
    from pointworld.config import EvalConfig
    from pointworld.eval.metrics import sigma_metres

    sigma = 1000 * sigma_metres(log_variance)
    displacement = np.linalg.norm(clip.future_positions - clip.scene.points[None], axis=-1)  # (H, N)
    moving = displacement.max(0) > EvalConfig().move_threshold
    return {
        "moving": float(np.median(sigma[moving])) if moving.any() else float("nan"),
        "static": float(np.median(sigma[~moving])) if (~moving).any() else float("nan"),
    }


def run_demo(args: argparse.Namespace) -> int:
    from pointworld.config import EvalConfig
    from pointworld.data.pipeline import build_flow_clip

    start = time.perf_counter()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = _preprocess_config(args)
    world_model, checkpoint = load_world_model(args.checkpoint)
    if checkpoint is None:
        print("pointworld demo: WARNING: no shipped checkpoint; predicting with an UNTRAINED tiny model",
              file=sys.stderr, flush=True)  # fmt: skip

    tic = time.perf_counter()
    generated = simulate_scene(args.seed, args.clip_index, args.category)
    raw = generated.clip
    clip = build_flow_clip(raw, cfg, None)  # evaluation pipeline: deterministic, no augmentation
    sim_seconds = time.perf_counter() - tic

    tic = time.perf_counter()
    positions, log_variance = world_model.predict(clip.scene, clip.robot)  # (H, N, 3), (H, N)
    predict_seconds = time.perf_counter() - tic
    predictions = {"model": positions, **baseline_predictions(clip, EvalConfig().gripper_follow_radius)}
    metrics = score(predictions, clip)

    image = out / "demo.png"
    plot(image, raw, clip, positions, log_variance, metrics)
    result = {
        "output": str(image),
        "checkpoint": str(checkpoint) if checkpoint is not None else None,
        "trained": checkpoint is not None,
        "scene": {
            "seed": args.seed,
            "clip_id": raw.clip_id,
            "category": raw.metadata.get("category"),
            "behaviour": raw.metadata.get("behaviour"),
            "cameras": [c.name for c in raw.cameras],
            "image_size": [raw.cameras[0].view.intrinsics.width, raw.cameras[0].view.intrinsics.height],
        },
        "num_scene_points": clip.scene.num_points,
        "num_robot_points": clip.robot.num_points,
        "horizon": clip.horizon,
        "seconds_per_step": 0.1,
        "model": metrics["model"],
        "baselines": {name: metrics[name] for name in BASELINES},
        "predicted_sigma_mm_last_step": sigma_summary(log_variance[-1], clip),
        "timings_s": {
            "simulate_and_capture": round(sim_seconds, 2),
            "predict": round(predict_seconds, 2),
            "total": round(time.perf_counter() - start, 2),
        },
    }
    if checkpoint is None:
        result["warning"] = "no shipped checkpoint: these predictions come from an UNTRAINED model"
    if not getattr(args, "no_plan", False):
        from pointworld.plan.demo_plan import add_plan_to_demo  # issue 9: plan and execute with the model

        result["plan"] = add_plan_to_demo(image, world_model)
        result["timings_s"]["total"] = round(time.perf_counter() - start, 2)
    # issue 14: the same scene and prediction in the browser (error and sigma maps, baselines, metrics)
    view = ["pointworld", "view", "rollout", "--demo", "--seed", str(args.seed), "--clip-index", str(args.clip_index),
            "--category", args.category] + (["--checkpoint", str(args.checkpoint)] if args.checkpoint else [])
    result["view_in_browser"] = " ".join(view)
    emit(result, args.json)
    return 0


# ----------------------------------------------------------------------------------------------
# picture

MAX_PLOT_POINTS = 5000


def _focus(points: np.ndarray, robot: np.ndarray, moving: np.ndarray, margin: float = 0.12) -> np.ndarray:
    """(N,) bool: scene points inside the box around the robot's path and the moving points, plus a margin."""
    anchor = np.concatenate([robot.reshape(-1, 3), points[moving]])
    lo, hi = anchor.min(0) - margin, anchor.max(0) + margin
    keep = np.all((points >= lo) & (points <= hi), axis=1)
    return keep if keep.sum() >= 50 else np.ones(len(points), dtype=bool)


def _panel(ax, pts, values, title, box, robot=None, **kw):
    """3D scatter of pts (M, 3) coloured by values (M,) inside the cube `box` = (centre (3,), half size)."""
    sc = ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], c=values, s=2, depthshade=False, **kw)
    if robot is not None:
        sub = robot[:: max(1, len(robot) // 150)]  # a light outline: the gripper must not hide the scene
        ax.scatter(*sub.T, c="crimson", s=1, alpha=0.3, depthshade=False)
    mid, r = box
    ax.set_xlim(mid[0] - r, mid[0] + r)
    ax.set_ylim(mid[1] - r, mid[1] + r)
    ax.set_zlim(mid[2] - r, mid[2] + r)
    ax.view_init(elev=35, azim=-150)  # from the robot side, like the shoulder cameras
    ax.set_proj_type("ortho")
    ax.set_title(title, fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_zticks([])
    return sc


def plot(path: Path, raw, clip, positions: np.ndarray, log_variance: np.ndarray, metrics: dict) -> None:
    """Captured RGB, predicted step 1, predicted step H, ground truth at H, predicted σ at H (mm)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    from pointworld.eval.metrics import sigma_metres

    x0, gt = clip.scene.points, clip.future_positions
    H = gt.shape[0]
    gt_disp = np.linalg.norm(gt - x0[None], axis=-1)  # (H, N)
    keep = _focus(x0, clip.robot.positions, gt_disp.max(0) > 0.01)
    idx = np.flatnonzero(keep)[:: max(1, int(keep.sum()) // MAX_PLOT_POINTS)]
    vmax = max(100 * float(gt_disp[:, idx].max()), 1.0)  # colour scale in cm
    lo, hi = x0[idx].min(0), x0[idx].max(0)
    box = ((lo + hi) / 2, float((hi - lo).max()) / 2 + 1e-3)  # one view for every panel
    shown = dict(cmap="viridis", vmin=0.0, vmax=vmax)

    fig = plt.figure(figsize=(20, 5.2))
    fig.subplots_adjust(left=0.01, right=0.99, top=0.88, bottom=0.13, wspace=0.04)
    ax = fig.add_subplot(1, 5, 1)
    ax.imshow(raw.cameras[0].view.rgb)
    ax.set_title(f"captured RGB ({raw.cameras[0].name}), t = 0", fontsize=9)
    ax.axis("off")
    m = metrics["model"]
    panels = [
        (positions[0], 100 * np.linalg.norm(positions[0] - x0, axis=-1), "predicted t = 0.1 s", 1),
        (positions[-1], 100 * np.linalg.norm(positions[-1] - x0, axis=-1),
         f"predicted t = {H / 10:.1f} s (l2_moved {1000 * (m['l2_moved'] or np.nan):.0f} mm)", H),
        (gt[-1], 100 * gt_disp[-1], f"ground truth t = {H / 10:.1f} s", H),
    ]  # fmt: skip
    for k, (pts, disp, title, step) in enumerate(panels):
        sc = _panel(fig.add_subplot(1, 5, k + 2, projection="3d"), pts[idx], disp[idx], title, box,
                    clip.robot.positions[step], **shown)  # fmt: skip
    fig.colorbar(sc, ax=fig.axes[1:4], orientation="horizontal", fraction=0.05, pad=0.03, aspect=60,
                 label="displacement from t = 0 (cm)")  # fmt: skip
    sigma_mm = 1000 * sigma_metres(log_variance[-1])
    sc = _panel(fig.add_subplot(1, 5, 5, projection="3d"), positions[-1][idx], sigma_mm[idx],
                f"predicted uncertainty σ at t = {H / 10:.1f} s\n(sim-only training: σ unsupervised, A.7)",
                box, cmap="magma", norm=LogNorm())  # fmt: skip
    fig.colorbar(sc, ax=fig.axes[-1], orientation="horizontal", fraction=0.05, pad=0.03, label="σ (mm)")
    fig.suptitle(f"{raw.clip_id}: {raw.metadata.get('behaviour')} — scene points coloured by displacement, "
                 "gripper points in red", fontsize=10)  # fmt: skip
    with atomic_open(path, "wb") as f:
        fig.savefig(f, format="png", dpi=90)
    plt.close(fig)
