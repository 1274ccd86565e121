"""`pointworld train --processes N`: one training as N local DDP processes, without typing torchrun.

The command runs itself again under `python -m torch.distributed.run --standalone --nproc-per-node N` (torchrun)
and waits for it. Each process then trains on batch_size / N clips per step and DDP averages the gradients, so
the run is the one-process run to float rounding (tests/train/test_train_trainer.py checks that equivalence).
On a CPU this is how one training uses several cores: every process keeps one torch thread, where one process
with several threads loses most of it to the small ops' synchronisation (measured on 2 cores with the stage-5
flags, one round: 0.86 s per step in one process with one thread and a data worker, 0.92 with two threads, 0.72
as two DDP processes; over four rounds two processes took 1.1-1.4x less time per step than one).

Stopping: Ctrl-C or SIGTERM reach torchrun, which stops its processes; if this process is killed outright,
the kernel sends torchrun SIGTERM (PR_SET_PDEATHSIG), so no training is left running on its own.
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys

PROCESSES_FLAG = "--processes"


def under_launcher() -> bool:
    """True inside a process that torchrun (or this launcher) started: it must train, not launch again."""
    return "TORCHELASTIC_RUN_ID" in os.environ or int(os.environ.get("WORLD_SIZE", "1")) > 1


def without_processes_flag(argv: list[str]) -> list[str]:
    """argv with `--processes N` / `--processes=N` removed (the processes that torchrun starts must not relaunch)."""
    out, skip = [], False
    for token in argv:
        if skip:
            skip = False
        elif token == PROCESSES_FLAG:
            skip = True
        elif not token.startswith(PROCESSES_FLAG + "="):
            out.append(token)
    return out


def _death_signal_setter():
    """A function for the child, between fork and exec: PR_SET_PDEATHSIG, SIGTERM when the launching process
    dies. prctl is looked up here, in the parent, so the child only calls it. None where there is no prctl
    (not Linux): torchrun then outlives a killed launcher, as it does when started by hand."""
    try:
        prctl = ctypes.CDLL(None).prctl
    except (OSError, AttributeError):
        return None
    return lambda: prctl(1, signal.SIGTERM)  # 1 = PR_SET_PDEATHSIG


def torchrun_command(argv: list[str], processes: int) -> list[str]:
    """The command that trains `pointworld <argv>` as `processes` local processes."""
    return [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(processes),
            "-m", "pointworld.cli", *without_processes_flag(argv)]  # fmt: skip


def launch_local(argv: list[str], processes: int) -> int:
    """Run `pointworld <argv>` as `processes` DDP processes on this machine; their exit code (130 on Ctrl-C)."""
    env = dict(os.environ)
    # One torch thread per process unless the user chose otherwise (torchrun would set the same and warn).
    env.setdefault("OMP_NUM_THREADS", "1")
    print(f"pointworld train: {processes} processes (torchrun --standalone); rerun the same command to resume",
          file=sys.stderr)
    setter = _death_signal_setter() if sys.platform.startswith("linux") else None
    proc = subprocess.Popen(torchrun_command(argv, processes), env=env, preexec_fn=setter)
    try:
        return proc.wait()
    except KeyboardInterrupt:  # the terminal sent SIGINT to torchrun as well; let it stop its processes
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.terminate()
            proc.wait()
        return 130
