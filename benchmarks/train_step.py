"""Training-step throughput of the shipped recipe's stage-3 command (recipes/train_tiny.sh, step 11).

    .venv/bin/python benchmarks/train_step.py --data /work/runs/data/train_s1 /work/runs/data/train_s4 \
        --steps 22 --out /tmp/bench_train > train_step.json

Runs `pointworld train --preset tiny --robot-follow-features --robot-follow-gate --robot-follow-gate-inputs
--gate-loss-weight 1.0 --motion-gate --motion-loss-weight 0.2 --init-from <shipped model> --batch-size 2 --lr 3e-4
--warmup-steps 20` (the stage-3 command, whose model the shipped checkpoint warm-starts; `--extra` appends more
arguments: `--robot-token-cell 0.03` makes it stage 4's; the CLI's default `--workers` applies, one DataLoader worker
on 2+ CPUs, and `--workers 0` keeps data loading in the training process) in this process
and times every optimiser step, data loading and preprocessing included (Trainer._train_step: read + decode +
build the clips, collate, forward, loss, backward, AdamW). The first `--skip` steps are left out (allocator and
cache warm-up). Prints one JSON object: process CPU seconds and wall
seconds per step, clips per CPU second and per wall second, and a 2048^3 float32 matmul timed in the same
process (the unit that makes runs on a noisy shared machine comparable).

It uses only the `pointworld train` CLI, so it also times an older checkout:
PYTHONPATH=<old tree>/src python benchmarks/train_step.py ... (benchmarks/side_by_side.py does that in one run).
Under `torchrun --nproc-per-node P benchmarks/train_step.py ...` it times DDP training (rank 0 prints; its CPU
seconds are rank 0's alone, so compare wall seconds there).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import shutil
import statistics
import sys
import time
from pathlib import Path

from matmul_unit import matmul_seconds


def _fresh_run_folder(scratch: Path) -> Path:
    """`scratch`, emptied. Under torchrun every process gets the same new folder OUT/run-<pid of torchrun's agent,
    the processes' common parent>, and only rank 0 deletes (earlier launches' folders): no process deletes what
    another one reads."""
    if "TORCHELASTIC_RUN_ID" not in os.environ:
        shutil.rmtree(scratch, ignore_errors=True)
        return scratch
    run = scratch / f"run-{os.getppid()}"
    if int(os.environ.get("RANK", "0")) == 0:  # earlier launches' folders
        for old in scratch.glob("run-*"):
            if old != run:
                shutil.rmtree(old, ignore_errors=True)
    return run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", nargs="+", required=True, help="training shard folders (the recipe: train_s1 train_s4)")
    ap.add_argument("--init-from", default=None, help="warm start (default: the shipped tiny checkpoint)")
    ap.add_argument("--out", required=True, help="scratch run folder (emptied first; under torchrun the run goes "
                    "into OUT/run-<torchrun's pid>)")
    ap.add_argument("--steps", type=int, default=22)
    ap.add_argument("--skip", type=int, default=2,
                    help="first steps not timed (the run's robot-distance cache fills during its first epoch, or "
                         "before step 0 for up to 64 clips: skip one epoch to time the steady state)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--batch-size", type=int, default=2, help="global batch in clips (the recipe's: 2)")
    ap.add_argument("--command", choices=("stage3", "stage1"), default="stage3",
                    help="stage1: the recipe's first command (`--preset tiny --lr 5e-4 --warmup-steps 50`, from "
                    "scratch), the shipped recipe when issue 10 was filed; it runs on trees of that time too")
    ap.add_argument("--extra", nargs=argparse.REMAINDER, default=[], help="more `pointworld train` arguments")
    args = ap.parse_args()
    if args.steps <= args.skip:
        raise SystemExit(f"--steps ({args.steps}) must exceed --skip ({args.skip})")
    import torch

    torch.set_num_threads(args.threads)
    import pointworld
    import pointworld.train.trainer as trainer
    from pointworld.cli import main as cli

    init = args.init_from or str(Path(pointworld.__file__).parent / "checkpoints" / "tiny")
    out = _fresh_run_folder(Path(args.out))
    cpu, wall = [], []
    step = trainer.Trainer._train_step

    def timed(self):  # noqa: ANN001, ANN202
        c, w = time.process_time(), time.perf_counter()
        out = step(self)
        cpu.append(time.process_time() - c)
        wall.append(time.perf_counter() - w)
        return out

    trainer.Trainer._train_step = timed
    if args.command == "stage1":
        argv = ["train", "--preset", "tiny", "--lr", "5e-4", "--warmup-steps", "50"]
    else:
        argv = ["train", "--preset", "tiny", "--robot-follow-features", "--robot-follow-gate",
                "--robot-follow-gate-inputs", "--gate-loss-weight", "1.0", "--motion-gate", "--motion-loss-weight",
                "0.2", "--init-from", init, "--lr", "3e-4", "--warmup-steps", "20"]  # fmt: skip
    argv += ["--out", str(out), "--steps", str(args.steps), "--data", *args.data, "--batch-size",
             str(args.batch_size), "--checkpoint-every", "100000", "--log-every", "10", "--no-progress", "--json",
             *args.extra]  # fmt: skip
    with contextlib.redirect_stdout(io.StringIO()) as summary:
        code = cli(argv)
    if code:
        raise SystemExit(f"pointworld train failed ({code})")
    world = int(os.environ.get("WORLD_SIZE", "1"))  # under torchrun only rank 0 prints the CLI's summary
    if int(os.environ.get("RANK", "0")):
        return
    final_loss = json.loads(summary.getvalue().strip().splitlines()[-1])["final_loss"]
    cpu, wall = cpu[args.skip :], wall[args.skip :]
    mm = matmul_seconds(clock=time.process_time)
    clips = args.batch_size * len(cpu)
    json.dump({
        "pointworld": str(Path(pointworld.__file__).parent), "command": args.command, "steps_timed": len(cpu),
        "extra": args.extra,
        "cpu_s_per_step": sum(cpu) / len(cpu), "wall_s_per_step": sum(wall) / len(wall),
        "cpu_s_per_step_median": statistics.median(cpu), "clips_per_cpu_s": clips / sum(cpu),
        "clips_per_wall_s": clips / sum(wall), "matmul_fp32_s": mm, "step_in_matmul_units": statistics.median(cpu) / mm,
        "final_loss": final_loss, "torch_threads": torch.get_num_threads(), "processes": world,
    }, sys.stdout)  # fmt: skip
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
