"""Run the `pointworld` CLI and SIGKILL it at a named moment: deterministic kill -9 for the kill tests.

    python tests/faults/killer.py MOMENT [--small-sim] -- pointworld-arguments...

A real SIGKILL of the real command (no cleanup handlers run), at an exact point instead of after a
timed race, so every run is killed where the test says. Moments:
    after-checkpoint:N   the training checkpoint of step N is in place (renamed, older ones pruned)
    before-rename:NAME   a file NAME is written and fsynced under its temporary name, not yet renamed
    after-clip:N         the N-th clip of this process was added to the open (unfinished) shard
    shard-written:NAME   shard NAME was renamed into place, the manifest does not list it yet
--small-sim: 1 clip per shard and a 4-pixel ray stride (what the tests' reference runs use).
"""

from __future__ import annotations

import functools
import os
import signal
import sys


def run_killed(moment: str, argv: list[str], *options: str, timeout: float = 300) -> None:
    """Run `pointworld argv` in a fresh process that SIGKILLs itself at `moment`; assert it died there. The call
    returns once every process holding the run's stdout and stderr has ended (its children too)."""
    import subprocess

    import torch

    # The thread count of the calling process: bit-exact comparisons need the same float reduction order.
    env = dict(os.environ, OMP_NUM_THREADS=str(torch.get_num_threads()), OMP_WAIT_POLICY="PASSIVE")
    proc = subprocess.run([sys.executable, __file__, moment, *options, "--", *argv], env=env,
                          capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == -signal.SIGKILL, (moment, proc.returncode, proc.stderr[-2000:])


def die() -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def arm(moment: str) -> None:
    kind, _, arg = moment.partition(":")
    if kind == "after-checkpoint":
        from pointworld.train import trainer

        save = trainer.Trainer.save

        def save_then_die(self):
            path = save(self)
            if self.step == int(arg):
                die()
            return path

        trainer.Trainer.save = save_then_die
    elif kind == "before-rename":
        replace = os.replace

        def die_before_rename(src, dst, *args, **kwargs):
            if os.path.basename(os.fspath(dst)) == arg:
                die()
            return replace(src, dst, *args, **kwargs)

        os.replace = die_before_rename
    elif kind in ("after-clip", "shard-written"):
        from pointworld.data import shards

        add, finish, count = shards._OpenShard.add, shards._OpenShard.finish, [0]

        def add_then_die(self, *args, **kwargs):
            add(self, *args, **kwargs)
            count[0] += 1
            if kind == "after-clip" and count[0] == int(arg):
                die()

        def finish_then_die(self):
            entry = finish(self)
            if kind == "shard-written" and entry["file"] == arg:
                die()
            return entry

        shards._OpenShard.add, shards._OpenShard.finish = add_then_die, finish_then_die
    else:
        raise SystemExit(f"killer: unknown moment {moment!r}")


def small_sim() -> None:
    from pointworld.sim import generate
    from pointworld.sim.clip import ClipConfig

    generate.CLIPS_PER_SHARD = 1
    generate.ClipConfig = functools.partial(ClipConfig, pixel_stride=4)


if __name__ == "__main__":
    split = sys.argv.index("--")
    options, argv = sys.argv[1:split], sys.argv[split + 1 :]
    if "--small-sim" in options:
        small_sim()
    arm(options[0])
    from pointworld.cli import main

    code = main(argv)
    sys.exit(f"killer: the command ended (exit {code}) before reaching {options[0]}")
