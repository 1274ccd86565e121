"""`pointworld view data|rollout|task`: the browser viewer (viser) and the task GUI.

Each view starts a viser server on 127.0.0.1 (--host to change, with a warning) and serves until
Ctrl-C; it never waits on the terminal. With --export FILE.html|.viser and/or --screenshot FILE.png it
writes those and exits instead (the .html opens offline, without Python).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pointworld.data.opening import open_index
from pointworld.viz.server import DEFAULT_HOST, DEFAULT_PORT


def _size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 1280x800, got {text!r}") from None
    return width, height


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default=DEFAULT_HOST, help="address to bind (default 127.0.0.1, this machine only)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help="port (0 = any free port)")
    p.add_argument("--export", type=Path, default=None,
                   help="write the view (all steps) to FILE.html (opens offline) or FILE.viser, then exit")
    p.add_argument("--screenshot", type=Path, default=None,
                   help="write a PNG of the view (headless Chromium), then exit")
    p.add_argument("--screenshot-size", type=_size, default=(1280, 800), help="WIDTHxHEIGHT of --screenshot")
    p.add_argument("--step", type=int, default=None, help="time step to show first (and to screenshot)")


def register(sub: argparse._SubParsersAction) -> None:
    view = sub.add_parser("view", help="inspect data, predictions and plans in the browser; specify tasks")
    vsub = view.add_subparsers(dest="view_command", metavar="VIEW")
    vsub.required = True

    p = vsub.add_parser("data", help="browse the clips of a shard folder: cloud, cameras, robot, GT flows")
    p.add_argument("data", type=Path, help="shard folder (sim or annotated)")
    p.add_argument("--clip", default=None, help="clip id or manifest index to open first")
    p.add_argument("--max-points", type=int, default=40000, help="scene points drawn per clip")
    _common(p)
    p.set_defaults(func=run_view_data)

    p = vsub.add_parser("rollout", help="a model's predicted flows vs ground truth: error, sigma, baselines, metrics")
    p.add_argument("--checkpoint", type=Path, default=None,
                   help="world model checkpoint (default: the shipped pointworld/checkpoints/tiny)")
    p.add_argument("--data", type=Path, default=None, help="shard folder with ground truth (or --demo)")
    p.add_argument("--demo", action="store_true",
                   help="the scene of `pointworld demo` (simulated now; same seed, clip and category)")
    p.add_argument("--seed", type=int, default=None, help="with --demo: the demo's --seed (default: the demo's)")
    p.add_argument("--clip-index", type=int, default=None, help="with --demo: the demo's --clip-index")
    p.add_argument("--category", default=None, help="with --demo: the demo's --category")
    p.add_argument("--clip", default=None, help="clip id or manifest index to open first")
    p.add_argument("--baselines", default="zero_motion,gripper_follow",
                   help="comma list of zero_motion, gripper_follow (empty: none; gbnd: --gbnd-checkpoint)")
    p.add_argument("--gbnd-checkpoint", type=Path, default=None,
                   help="also show a trained GBND baseline (`pointworld train --model gbnd` run or file)")
    p.add_argument("--max-scene-points", type=int, default=None,
                   help="cap on scene points (default: the checkpoint's training cap); smaller is faster")
    p.add_argument("--no-model", action="store_true", help="baselines only (no checkpoint)")
    _common(p)
    p.set_defaults(func=run_view_rollout)

    p = vsub.add_parser("task", help="specify a task by clicking and dragging (A.9.2), save it, plan and execute")
    p.add_argument("--family", default="push_box", help="simulated task family (pointworld.plan.families)")
    p.add_argument("--seed", type=int, default=0, help="scene seed of the family")
    p.add_argument("--index", type=int, default=0, help="configuration index of the family")
    p.add_argument("--data", type=Path, default=None,
                   help="instead of a simulated scene: a captured clip's t = 0 cloud from this shard folder "
                   "(selection and target only; planning needs the simulator)")  # fmt: skip
    p.add_argument("--clip", default=None, help="with --data: clip id or manifest index")
    p.add_argument("--task", type=Path, default=None, help="task file to open (its selection and target)")
    p.add_argument("--out", type=Path, default=Path("task.json"), help="where 'save task' writes the task file")
    p.add_argument("--dynamics", default="oracle", help="oracle, model, zero_motion or gripper_follow")
    p.add_argument("--profile", default="bench", help="MPPI profile: paper, cpu, bench or quick")
    p.add_argument("--checkpoint", type=Path, default=None, help="world model for --dynamics model")
    p.add_argument("--plan", action="store_true", help="plan and execute the opened --task right away")
    _common(p)
    p.set_defaults(func=run_view_task)


def check_outputs(args: argparse.Namespace) -> None:
    """Reject a bad --export name before any work is done."""
    from pointworld.viz.export import check_export_path

    if args.export is not None:
        check_export_path(args.export)


def _clip_number(index, clip: str | None) -> int:
    """Manifest index of --clip (an id or a number); 0 when not given."""
    if clip is None:
        return 0
    if clip in index.clip_ids:
        return index.clip_ids.index(clip)
    if clip.isdigit() and int(clip) < len(index):
        return int(clip)
    raise ValueError(f"--clip: {clip!r} is neither a clip id of {index.root} nor an index below {len(index)}")


def finish(server, args: argparse.Namespace, steps, set_step) -> int:
    """Export / screenshot and stop, or serve until Ctrl-C. `steps` are those an export records."""
    from pointworld.viz.browser import screenshot
    from pointworld.viz.export import export_view
    from pointworld.viz.server import serve_until_interrupted, url_of

    if args.export is None and args.screenshot is None:
        print(f"pointworld view: open {url_of(server, args.host)} in a browser; Ctrl-C stops", flush=True)
        serve_until_interrupted(server)
        return 0
    try:
        if args.screenshot is not None:
            shot = screenshot(url_of(server), args.screenshot, size=args.screenshot_size)
            print(f"pointworld view: wrote {shot}", flush=True)
        if args.export is not None:
            path = export_view(server, args.export, steps, set_step)
            print(f"pointworld view: wrote {path}", flush=True)
    except RuntimeError as exc:
        print(f"pointworld view: error: {exc}", file=sys.stderr)
        return 1
    finally:
        server.stop()
    return 0


def run_view_data(args: argparse.Namespace) -> int:
    from pointworld.viz.data_view import DataViewer
    from pointworld.viz.server import start_server

    check_outputs(args)
    index = open_index(args.data)
    first = _clip_number(index, args.clip)
    if args.max_points < 1:
        raise ValueError(f"--max-points: must be at least 1, got {args.max_points}")
    server = start_server(args.host, args.port, label="pointworld data")
    try:
        viewer = DataViewer(server, index, max_points=args.max_points)
        if first:
            viewer.show_clip(first)
        last = viewer.view.num_frames - 1
        if args.step is not None:
            if not 0 <= args.step <= last:
                raise ValueError(f"--step: expected 0..{last} for clip {viewer.view.clip_id}, got {args.step}")
            viewer.set_step(args.step)
    except BaseException:
        server.stop()
        raise
    return finish(server, args, range(last + 1), viewer.set_step)


def _rollout_inputs(args: argparse.Namespace):
    """(clip ids, function reading raw clip i, world model or None, preprocessing) of `view rollout`."""
    import dataclasses

    from pointworld.viz.rollout_scene import checkpoint_preprocess

    if args.demo == (args.data is not None):
        raise ValueError("--data: give a shard folder or --demo (exactly one)")
    if not args.demo and (args.seed, args.clip_index, args.category) != (None, None, None):
        raise ValueError("--seed/--clip-index/--category: only with --demo")
    world_model, checkpoint = None, None
    if not args.no_model:
        from pointworld.demo import load_world_model

        world_model, checkpoint = load_world_model(args.checkpoint)
        if checkpoint is None:
            print("pointworld view rollout: WARNING: no shipped checkpoint; an UNTRAINED model predicts",
                  file=sys.stderr, flush=True)  # fmt: skip
    from pointworld.config import PreprocessConfig

    preprocess = checkpoint_preprocess(checkpoint) if checkpoint is not None else PreprocessConfig()
    if args.max_scene_points is not None:
        if args.max_scene_points < 1:
            raise ValueError(f"--max-scene-points: must be at least 1, got {args.max_scene_points}")
        preprocess = dataclasses.replace(preprocess, max_scene_points=args.max_scene_points)
    if args.demo:
        from pointworld.demo import DEMO_CATEGORY, DEMO_CLIP_INDEX, DEMO_SEED, simulate_scene

        seed = DEMO_SEED if args.seed is None else args.seed
        clip_index = DEMO_CLIP_INDEX if args.clip_index is None else args.clip_index
        raw = simulate_scene(seed, clip_index, args.category or DEMO_CATEGORY).clip
        return [raw.clip_id], (lambda i: raw), world_model, preprocess
    index = open_index(args.data)
    return list(index.clip_ids), index.read, world_model, preprocess


def run_view_rollout(args: argparse.Namespace) -> int:
    from pointworld.viz.rollout_scene import build_rollout
    from pointworld.viz.rollout_view import RolloutViewer
    from pointworld.viz.server import start_server

    check_outputs(args)
    baselines = tuple(b.strip() for b in args.baselines.split(",") if b.strip())
    if args.no_model and not baselines and args.gbnd_checkpoint is None:
        raise ValueError("--no-model: also give --baselines or --gbnd-checkpoint")
    gbnd = None
    if args.gbnd_checkpoint is not None:
        from pointworld.viz.rollout_scene import load_gbnd

        gbnd = load_gbnd(args.gbnd_checkpoint)
    clip_ids, read, world_model, preprocess = _rollout_inputs(args)
    first = 0
    if args.clip is not None:
        if args.clip in clip_ids:
            first = clip_ids.index(args.clip)
        elif args.clip.isdigit() and int(args.clip) < len(clip_ids):
            first = int(args.clip)
        else:
            raise ValueError(f"--clip: {args.clip!r} is neither a clip id nor an index below {len(clip_ids)}")
    first_rollout = build_rollout(read(first), preprocess, world_model, baselines, gbnd)  # errors before serving
    cache = {first: first_rollout}

    def load(i: int):
        if i not in cache:
            cache[i] = build_rollout(read(i), preprocess, world_model, baselines, gbnd)
        return cache[i]

    server = start_server(args.host, args.port, label="pointworld rollout")
    try:
        ordered = [clip_ids[first]] + [c for j, c in enumerate(clip_ids) if j != first]
        order = [first] + [j for j in range(len(clip_ids)) if j != first]
        viewer = RolloutViewer(server, ordered, lambda k: load(order[k]))
        horizon = viewer.rollout.horizon
        if args.step is not None:
            if not 1 <= args.step <= horizon:
                raise ValueError(f"--step: expected 1..{horizon}, got {args.step}")
            viewer.set_step(args.step)
    except BaseException:
        server.stop()
        raise
    return finish(server, args, range(1, horizon + 1), viewer.set_step)


def _captured_scene(args: argparse.Namespace):
    """(SceneState at t = 0 in world coordinates, views) of a stored clip, thinned to 1 cm voxels."""
    import numpy as np

    from pointworld.data.preprocess import fuse_cameras
    from pointworld.geometry.voxel import voxel_sample_indices
    from pointworld.types import SceneState

    index = open_index(args.data)
    raw = index.read(_clip_number(index, args.clip))
    fused = fuse_cameras(list(raw.cameras))
    keep = voxel_sample_indices(fused.flows[0].astype(np.float64), 0.01)
    scene = SceneState(points=fused.flows[0, keep], colors=fused.colors[keep], normals=fused.normals[keep],
                       depth_valid=fused.depth_valid[keep])  # fmt: skip
    return scene, [c.view for c in raw.cameras], raw.clip_id


def run_view_task(args: argparse.Namespace) -> int:
    import json

    from pointworld.plan.config import mppi_profile
    from pointworld.plan.runner import DYNAMICS
    from pointworld.viz.server import start_server
    from pointworld.viz.task_view import TaskViewer

    check_outputs(args)
    if args.dynamics not in DYNAMICS:
        raise ValueError(f"--dynamics: expected one of {list(DYNAMICS)}, got {args.dynamics!r}")
    cfg = mppi_profile(args.profile)
    if args.plan and (args.task is None or args.data is not None):
        raise ValueError("--plan: needs --task (the task to plan) and a simulated scene (no --data)")
    task_data = None
    if args.task is not None:
        from pointworld.plan.task import load_task, task_to_dict

        task_data = task_to_dict(load_task(args.task))
    world_model = None
    if args.dynamics == "model":
        from pointworld.plan.commands import load_planning_model

        world_model, _ = load_planning_model(args.checkpoint)
    env, kwargs = None, {}
    if args.data is not None:
        scene, views, clip_id = _captured_scene(args)
        base = task_data or {"name": f"{clip_id}_task", "scene": {"family": args.family, "seed": args.seed,
                                                                  "index": args.index}}  # fmt: skip
        kwargs = dict(scene=scene, views=views, base=base)
    else:
        from pointworld.plan.families import make_env

        family, seed, index = args.family, args.seed, args.index
        if task_data is not None:
            family, seed, index = (task_data["scene"][k] for k in ("family", "seed", "index"))
        env = make_env(family, seed, index)
        kwargs = dict(env=env, base=task_data)
    server = start_server(args.host, args.port, label="pointworld task")
    try:
        viewer = TaskViewer(server, args.out, dynamics=args.dynamics, cfg=cfg, world_model=world_model, **kwargs)
        if task_data is not None:
            viewer.apply_task(task_data)
        if args.plan:
            outcome = viewer.plan()
            print(json.dumps(outcome.report), flush=True)
    except BaseException:
        server.stop()
        if env is not None:
            env.close()
        raise
    try:
        return finish(server, args, (), None)
    finally:
        if env is not None:
            env.close()
