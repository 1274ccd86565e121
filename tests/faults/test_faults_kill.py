"""kill -9 of `sim generate` and `train` at several exact moments; rerunning the same command ends with
the uninterrupted run's bytes (shards byte for byte; every checkpoint tensor, model and log row)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
import torch

from pointworld.cli import main
from pointworld.data.shards import MANIFEST_NAME
from pointworld.train.checkpoint import list_checkpoints, load_checkpoint
from tests.conftest import write_random_shards
from tests.faults import damage
from tests.faults.killer import run_killed, small_sim


def _shard_bytes(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.glob("*.tar"))}


def test_sim_generate_killed_twice_resumes_to_the_uninterrupted_bytes(tmp_path, monkeypatch):
    from pointworld.sim import generate as gen

    monkeypatch.setattr(gen, "CLIPS_PER_SHARD", gen.CLIPS_PER_SHARD)  # restored after the test
    monkeypatch.setattr(gen, "ClipConfig", gen.ClipConfig)
    small_sim()  # one clip per shard, coarse rays: the same settings as the killed processes
    argv = ["sim", "generate", "--num-clips", "2", "--seed", "2", "--workers", "0", "--no-progress"]
    assert main([*argv, "--out", str(tmp_path / "ref")]) == 0
    out = tmp_path / "run"
    run_killed("after-clip:1", [*argv, "--out", str(out)], "--small-sim")  # clip 0 in the open shard
    assert json.loads((out / MANIFEST_NAME).read_text())["num_clips"] == 0 and not list(out.glob("*.tar"))
    assert list(out.glob(".sim-000000.tar.*.tmp"))  # the open shard's temporary file, left by the kill
    # Killed between the rename of the first shard and the manifest that lists it: the shard is on disk,
    # unlisted, so the resumed writer removes it and writes its clip again.
    run_killed("shard-written:sim-000000.tar", [*argv, "--out", str(out)], "--small-sim")
    assert (out / "sim-000000.tar").is_file()
    assert json.loads((out / MANIFEST_NAME).read_text())["num_clips"] == 0
    assert main([*argv, "--out", str(out)]) == 0
    assert _shard_bytes(out) == _shard_bytes(tmp_path / "ref") and len(_shard_bytes(out)) == 2
    ref, got = (json.loads((d / MANIFEST_NAME).read_text()) for d in (tmp_path / "ref", out))
    assert got["shards"] == ref["shards"]  # ids, sizes, sha256 and record digests
    assert not [p.name for p in out.iterdir() if p.name.endswith(".tmp")]


@pytest.fixture(scope="module")
def shard_dir(tmp_path_factory):
    return write_random_shards(tmp_path_factory.mktemp("kill_shards"), 11, 3, frames=4, points=40, size=(8, 6))


def _log_rows(run: Path) -> list[tuple[str, str]]:
    with (run / "log.csv").open(newline="") as f:
        return [(r["step"], r["loss"]) for r in csv.DictReader(f)]


def test_a_killed_training_takes_its_data_worker_with_it(shard_dir, tmp_path):
    """kill -9 of `train --workers 1`: its DataLoader worker dies with it. It used to live on, holding the run's
    stdout and stderr open, so this call waited for ever. The rerun resumes to the uninterrupted weights."""
    def argv(out):
        return ["train", "--model", "gbnd", "--gbnd-hidden", "16", "--gbnd-rounds", "1", "--data", str(shard_dir),
                "--out", str(out), "--steps", "3", "--batch-size", "1", "--checkpoint-every", "1", "--workers", "1",
                "--log-every", "1", "--no-progress", "--json"]

    assert main(argv(tmp_path / "ref")) == 0
    run = tmp_path / "run"
    run_killed("after-checkpoint:1", argv(run), timeout=60)
    assert [s for s, _ in list_checkpoints(run / "checkpoints")] == [1]
    assert main(argv(run)) == 0
    a, _, _ = load_checkpoint(tmp_path / "ref" / "model.safetensors")
    b, _, _ = load_checkpoint(run / "model.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_train_killed_at_three_moments_resumes_to_the_uninterrupted_state(shard_dir, tmp_path, capsys):
    def argv(out):
        return ["train", "--model", "gbnd", "--gbnd-hidden", "16", "--gbnd-rounds", "1", "--data", str(shard_dir),
                "--out", str(out), "--steps", "6", "--batch-size", "1", "--checkpoint-every", "1",
                "--keep-checkpoints", "10", "--log-every", "1", "--no-progress", "--json"]

    assert main(argv(tmp_path / "ref")) == 0
    run = tmp_path / "run"
    run_killed("after-checkpoint:2", argv(run))
    assert [s for s, _ in list_checkpoints(run / "checkpoints")] == [1, 2]
    run_killed("before-rename:step_00000004.safetensors", argv(run))  # resumes at 2, dies writing step 4
    assert [s for s, _ in list_checkpoints(run / "checkpoints")] == [1, 2, 3]
    assert list((run / "checkpoints").glob(".step_00000004.safetensors.*.tmp"))  # the torn write's leftover
    run_killed("before-rename:model.safetensors", argv(run))  # resumes at 3, dies writing the final model
    assert [s for s, _ in list_checkpoints(run / "checkpoints")] == [1, 2, 3, 4, 5, 6]
    assert not (run / "model.safetensors").exists()
    capsys.readouterr()
    assert main(argv(run)) == 0
    assert json.loads(capsys.readouterr().out)["resumed_from"] == 6
    reference = dict(list_checkpoints(tmp_path / "ref" / "checkpoints"))
    for step, path in list_checkpoints(run / "checkpoints"):  # model, AdamW and RNG tensors, byte for byte
        assert damage.checkpoint_state(path) == damage.checkpoint_state(reference[step]), step
    a, _, _ = load_checkpoint(tmp_path / "ref" / "model.safetensors")
    b, _, _ = load_checkpoint(run / "model.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert damage.checkpoint_state(tmp_path / "ref" / "model.safetensors") == damage.checkpoint_state(
        run / "model.safetensors")
    assert _log_rows(run) == _log_rows(tmp_path / "ref")  # each step logged once, with the same loss
    assert not list((run / "checkpoints").glob("*.tmp"))
