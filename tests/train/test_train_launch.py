"""`pointworld train --processes N`: local DDP through torchrun, the same run as one process, no orphans."""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from pointworld.cli import main
from pointworld.train.launch import torchrun_command, without_processes_flag
from tests.conftest import free_port, write_random_shards


@pytest.fixture(scope="module")
def shard_dir(tmp_path_factory):
    return write_random_shards(tmp_path_factory.mktemp("launch_shards"), 3, 4, frames=4, points=40, size=(8, 6))


def _argv(shard_dir, out, steps=3, *more):
    return ["train", "--model", "gbnd", "--gbnd-hidden", "16", "--gbnd-rounds", "1", "--data", str(shard_dir),
            "--out", str(out), "--steps", str(steps), "--batch-size", "2", "--log-every", "1", "--workers", "0",
            "--no-progress", "--json", *more]  # fmt: skip


def _losses(run: Path) -> list[float]:
    with (run / "log.csv").open(newline="") as f:
        return [float(r["loss"]) for r in csv.DictReader(f)]


def test_the_processes_flag_is_not_passed_on_to_the_processes_it_starts():
    argv = ["train", "--data", "d", "--processes", "2", "--out", "r", "--processes=3", "--steps", "4"]
    assert without_processes_flag(argv) == ["train", "--data", "d", "--out", "r", "--steps", "4"]
    cmd = torchrun_command(argv, 2)
    assert cmd[1:7] == ["-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", "-m"]
    assert cmd[7:] == ["pointworld.cli", "train", "--data", "d", "--out", "r", "--steps", "4"]


def test_two_processes_train_the_one_process_run(shard_dir, tmp_path, capfd):
    """The same losses step for step (DDP averages the two half batches' gradients), and the summary's final loss
    is the processes' mean, as logged, not rank 0's own half batch."""
    assert main(_argv(shard_dir, tmp_path / "one")) == 0
    one = json.loads(capfd.readouterr().out)
    assert main(_argv(shard_dir, tmp_path / "two", 3, "--processes", "2")) == 0
    two = json.loads(capfd.readouterr().out.strip().splitlines()[-1])  # printed by rank 0 of torchrun
    assert len(_losses(tmp_path / "two")) == 3
    np.testing.assert_allclose(_losses(tmp_path / "two"), _losses(tmp_path / "one"), rtol=1e-5)
    assert two["final_loss"] == pytest.approx(one["final_loss"], rel=1e-5)
    assert two["final_loss"] == pytest.approx(_losses(tmp_path / "two")[-1], rel=1e-5)
    # resuming that run in one process would not be exact: refused, with the count that would be
    assert main(_argv(shard_dir, tmp_path / "two", 4)) == 2
    assert "rerun with --processes 2" in capfd.readouterr().err


@pytest.mark.parametrize(("more", "problem"), [
    (["--processes", "0"], "--processes: expected at least 1"),
    (["--processes", "3"], "--batch-size 2 does not divide into --processes 3"),
    pytest.param(["--processes", "2", "--device", "cuda"], "each process takes one",
                 marks=pytest.mark.skipif(torch.cuda.device_count() >= 2, reason="this machine has 2 GPUs")),
])  # fmt: skip
def test_a_process_count_that_cannot_work_is_refused_before_anything_starts(shard_dir, tmp_path, capfd, more,
                                                                            problem):  # fmt: skip
    assert main(_argv(shard_dir, tmp_path / "run", 3, *more)) == 2
    assert problem in capfd.readouterr().err
    assert not (tmp_path / "run").exists()


def _processes_naming(text: str) -> list[int]:
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if text in (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace"):
                    pids.append(int(entry.name))
            except OSError:  # ended while we looked
                pass
    return pids


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_killing_the_launcher_stops_the_training_it_started(shard_dir, tmp_path):
    """kill -9 of `pointworld train --processes 2`: torchrun and both training processes end too, instead of
    training on unseen (and holding the run folder) with nobody to stop them."""
    run = tmp_path / "killed_run"
    argv = _argv(shard_dir, run, 100000, "--processes", "2", "--checkpoint-every", "1")
    with open(tmp_path / "log.txt", "w") as log:
        proc = subprocess.Popen([sys.executable, "-m", "pointworld.cli", *argv], stdout=log, stderr=log)
    try:
        deadline = time.monotonic() + 120
        while not list((run / "checkpoints").glob("step_*.safetensors")):
            assert proc.poll() is None and time.monotonic() < deadline, (tmp_path / "log.txt").read_text()[-2000:]
            time.sleep(0.2)
        assert len(_processes_naming(str(run))) >= 3  # the launcher, torchrun and its two processes
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        deadline = time.monotonic() + 60
        while _processes_naming(str(run)) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert _processes_naming(str(run)) == []
    finally:
        for pid in _processes_naming(str(run)):
            os.kill(pid, signal.SIGKILL)


def test_a_training_leaves_the_process_group_it_joined(shard_dir, tmp_path, monkeypatch, capsys):
    """run_train leaves the group its init_distributed joined (as under torchrun), so no gloo thread outlives it
    into the interpreter's teardown; a group its caller had joined before stays the caller's. One-process gloo
    groups stand in for torchrun's."""
    import torch.distributed as dist

    import pointworld.train.distributed as distributed

    monkeypatch.setenv("MASTER_ADDR", "127.0.0.1")
    init = distributed.init_distributed

    def joining(device=None):  # what init_distributed does under torchrun, in one process
        monkeypatch.setenv("MASTER_PORT", str(free_port()))
        dist.init_process_group("gloo", rank=0, world_size=1)
        return dataclasses.replace(init(device), joined=True)

    try:
        monkeypatch.setattr(distributed, "init_distributed", joining)
        assert main(_argv(shard_dir, tmp_path / "run", 1)) == 0
        assert not dist.is_initialized()
        monkeypatch.setattr(distributed, "init_distributed", init)
        monkeypatch.setenv("MASTER_PORT", str(free_port()))
        dist.init_process_group("gloo", rank=0, world_size=1)  # the caller's own group
        assert main(_argv(shard_dir, tmp_path / "run2", 1)) == 0
        assert dist.is_initialized()
    finally:
        distributed.shutdown_distributed()
    assert not dist.is_initialized()
    capsys.readouterr()
