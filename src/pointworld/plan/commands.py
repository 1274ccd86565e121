"""`pointworld plan run` and `pointworld plan bench`."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from pointworld.reporting import emit

QUICK_FAMILIES = ("push_box", "close_drawer")
QUICK_DYNAMICS = ("oracle", "zero_motion")


def _add_planner_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--profile", default=None, help="MPPI profile: paper, cpu, bench or quick "
                   "(run default: cpu; bench default: bench; --quick: quick)")  # fmt: skip
    p.add_argument("--samples", type=int, default=None, help="override the profile's samples per iteration")
    p.add_argument("--iterations", type=int, default=None, help="override the profile's MPPI iterations")
    p.add_argument("--checkpoint", type=Path, default=None,
                   help="checkpoint for --dynamics model (default: the shipped one)")  # fmt: skip
    p.add_argument("--precision", choices=("fp32", "bf16", "auto"), default="auto",
                   help="model arithmetic; auto (default): bf16 where the CPU has AMX / AVX-512 BF16 (1.7x the fp32 "
                   "candidate rate, mean 0.05 mm from fp32), else fp32")  # fmt: skip
    p.add_argument("--threads", type=int, default=None,
                   help="threads forwarding the model's candidate batches at once, one torch thread each on a 2-core "
                   "CPU (default: the available CPUs, at most 8, on CPU; 1 on a GPU). 2 threads on 2 cores: 1.1-1.3x "
                   "the candidates/s of one forward on torch's two intra-op threads, 1.3-1.5x quicker plans")
    p.add_argument("--seed", type=int, default=0, help="planner noise seed")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")


def register(sub) -> None:
    p = sub.add_parser("plan", help="MPPI planning with a world model, executed by a simulated Franka (A.9)")
    plan = p.add_subparsers(dest="plan_command", metavar="PLAN_COMMAND")
    plan.required = True

    r = plan.add_parser("run", help="plan one task, execute it in simulation, write a picture and a report")
    r.add_argument("--task", type=Path, default=None, help="task file (JSON, see pointworld.plan.task)")
    r.add_argument("--family", default=None, help="instead of --task: a benchmark family's default task")
    r.add_argument("--index", type=int, default=0, help="with --family: the configuration index")
    r.add_argument("--dynamics", default="model", help="model, oracle, zero_motion or gripper_follow")
    r.add_argument("--replan", action="store_true", help="warm-started replanning every --replan-every steps")
    r.add_argument("--replan-every", type=int, default=10, help="executed steps between replans")
    r.add_argument("--out", type=Path, required=True, help="output folder (plan.png, report.json)")
    _add_planner_args(r)
    r.set_defaults(func=_run)

    b = plan.add_parser("bench", help="closed-loop benchmark: families x configurations x dynamics x modes")
    b.add_argument("--out", type=Path, required=True, help="summary JSON (episodes go to <out>.episodes.jsonl; "
                   "a rerun resumes)")  # fmt: skip
    b.add_argument("--tasks", nargs="+", default=None, help="families (default: all)")
    b.add_argument("--dynamics", nargs="+", default=None, help="dynamics (default: oracle model zero_motion "
                   "gripper_follow)")  # fmt: skip
    b.add_argument("--modes", nargs="+", default=None, help="open_loop and/or replan (default: both)")
    b.add_argument("--configs", type=int, default=None, help="configurations per family (default 10)")
    b.add_argument("--replan-every", type=int, default=10, help="executed steps between replans")
    b.add_argument("--quick", action="store_true",
                   help=f"a few trials: {'/'.join(QUICK_FAMILIES)} x 1 configuration x {'/'.join(QUICK_DYNAMICS)}, "
                   "open loop, quick profile")  # fmt: skip
    b.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    _add_planner_args(b)
    b.set_defaults(func=_bench)


def _mppi(args: argparse.Namespace, default: str):
    from pointworld.plan.config import mppi_profile

    cfg = mppi_profile(args.profile or default)
    over = {"seed": args.seed}
    if args.samples is not None:
        over["num_samples"] = args.samples
    if args.iterations is not None:
        over["iterations"] = args.iterations
    return dataclasses.replace(cfg, **over)


def _threads(args: argparse.Namespace) -> int | None:
    if args.threads is not None and args.threads < 1:
        raise ValueError(f"--threads: expected at least 1, got {args.threads}")
    return args.threads


def load_planning_model(checkpoint: Path | None, precision: str = "fp32"):
    """(WorldModel, or the release model of a converted checkpoint; checkpoint folder) through the package's one
    checkpoint loader (pointworld.model.checkpoints); default: the checkpoint shipped in pointworld/checkpoints/tiny."""
    from pointworld.demo import shipped_checkpoint
    from pointworld.model.inference import WEIGHTS_FILE, WorldModel
    from pointworld.model.precision import resolve_precision

    precision = resolve_precision(precision, "cpu")  # 'auto' -> what this CPU runs natively
    folder = checkpoint if checkpoint is not None else shipped_checkpoint()
    if not Path(folder).exists():
        raise ValueError(f"--checkpoint: no such checkpoint {folder} (the shipped one needs {WEIGHTS_FILE})")
    from pointworld.model.official.convert import is_converted_checkpoint

    if is_converted_checkpoint(folder):  # a converted release checkpoint: plan.official_dynamics (issue 12)
        import torch

        from pointworld.model.checkpoints import load_trained_model

        official, _ = load_trained_model(folder, "cpu", expect="official")
        official.vit_dtype = None if precision == "fp32" else torch.bfloat16
        return official, folder
    kwargs = {} if precision == "fp32" else {"precision": precision}  # older WorldModels have no precision
    return WorldModel.from_checkpoint(folder, device="cpu", **kwargs), folder


def _run(args: argparse.Namespace) -> int:
    from pointworld.plan.families import default_task, make_env
    from pointworld.plan.picture import write_picture
    from pointworld.plan.runner import DYNAMICS, run_task
    from pointworld.plan.task import load_task

    if args.dynamics not in DYNAMICS:
        raise ValueError(f"--dynamics: expected one of {list(DYNAMICS)}, got {args.dynamics!r}")
    if (args.task is None) == (args.family is None):
        raise ValueError("--task / --family: give exactly one (a task file, or a benchmark family)")
    task = load_task(args.task) if args.task is not None else default_task(args.family, 0, args.index)
    cfg = _mppi(args, "cpu")
    world_model, checkpoint = (None, None)
    if args.dynamics == "model":
        world_model, checkpoint = load_planning_model(args.checkpoint, args.precision)
    env = make_env(task.scene.family, task.scene.seed, task.scene.index)
    before = env.render_rgb()

    def say(message: str) -> None:
        print(f"pointworld plan run: {message}", file=sys.stderr, flush=True)

    report, arrays = run_task(env, task, args.dynamics, cfg, world_model,
                              replan_every=args.replan_every if args.replan else None, progress=say,
                              threads=_threads(args))  # fmt: skip
    after = env.render_rgb()
    env.close()
    args.out.mkdir(parents=True, exist_ok=True)
    report["checkpoint"] = str(checkpoint) if checkpoint is not None else None
    report["profile"] = dataclasses.asdict(cfg)
    image = write_picture(args.out / "plan.png", arrays, report, (before, after))
    from pointworld.atomic import atomic_write_text

    atomic_write_text(args.out / "report.json", json.dumps(report, indent=1) + "\n")
    summary = {k: report[k] for k in ("task", "dynamics", "mode", "success", "start_error_m", "predicted_error_m",
                                      "final_error_m", "planning_s", "dynamics_calls")}  # fmt: skip
    summary.update(costs=report["plans"][0]["costs"], measured=report["measured"], picture=str(image),
                   report=str(args.out / "report.json"))  # fmt: skip
    emit(summary, args.json)
    return 0


def _bench(args: argparse.Namespace) -> int:
    from pointworld.plan.bench import MODES, BenchConfig, run_bench
    from pointworld.plan.families import FAMILIES
    from pointworld.plan.runner import DYNAMICS

    families = tuple(args.tasks or (QUICK_FAMILIES if args.quick else FAMILIES))
    for f in families:
        if f not in FAMILIES:
            raise ValueError(f"--tasks: unknown family {f!r}; known: {list(FAMILIES)}")
    dynamics = tuple(args.dynamics or (QUICK_DYNAMICS if args.quick else DYNAMICS))
    for d in dynamics:
        if d not in DYNAMICS:
            raise ValueError(f"--dynamics: expected values from {list(DYNAMICS)}, got {d!r}")
    modes = tuple(args.modes or (("open_loop",) if args.quick else MODES))
    configs = args.configs if args.configs is not None else (1 if args.quick else 10)
    if configs < 1:
        raise ValueError(f"--configs: must be >= 1, got {configs}")
    cfg = _mppi(args, "quick" if args.quick else "bench")
    world_model, checkpoint = (None, None)
    if "model" in dynamics:
        world_model, checkpoint = load_planning_model(args.checkpoint, args.precision)
    bench = BenchConfig(families, configs, 0, dynamics, modes, args.replan_every)
    result = run_bench(bench, cfg, args.out, world_model, str(checkpoint) if checkpoint else None,
                       progress=not args.no_progress, threads=_threads(args))  # fmt: skip
    emit({"out": str(args.out), "table": result["table"], "wall_s": result["wall_s_this_run"]}, args.json)
    return 0
