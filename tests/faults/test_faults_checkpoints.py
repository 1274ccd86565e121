"""Damaged checkpoints: `eval` and `demo` stop with one line naming the file; `train` resumes from the newest
good checkpoint, saying so, and still ends with the uninterrupted run's exact state."""

from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pytest
import torch

from pointworld.cli import main
from pointworld.data.shards import ShardWriter
from pointworld.train.checkpoint import list_checkpoints, load_checkpoint
from tests.conftest import random_raw_clip
from tests.faults import damage


def _train_argv(data, out, steps=4):
    return ["train", "--model", "gbnd", "--gbnd-hidden", "16", "--gbnd-rounds", "1", "--data", str(data),
            "--out", str(out), "--steps", str(steps), "--batch-size", "1", "--checkpoint-every", "1",
            "--keep-checkpoints", "10", "--log-every", "1", "--no-progress", "--json"]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A shard folder, a finished 4-step GBND run (training format) and a tiny PointWorld folder (inference
    format), all intact."""
    from pointworld.config import model_preset
    from pointworld.model.inference import save_model
    from pointworld.model.pointworld import PointWorldModel

    root = tmp_path_factory.mktemp("ckpt")
    rng = np.random.default_rng(3)
    with ShardWriter(root / "data", max_clips_per_shard=2) as writer:
        for i in range(3):
            writer.write(random_raw_clip(rng, f"clip{i}", frames=4, points=40, size=(8, 6)))
    n = torch.get_num_threads()
    torch.set_num_threads(1)  # module fixtures run outside the suite's one-thread fixture
    try:
        assert main(_train_argv(root / "data", root / "run")) == 0
    finally:
        torch.set_num_threads(n)
    torch.manual_seed(0)
    save_model(PointWorldModel(dataclasses.replace(model_preset("tiny"), horizon=3)).eval(), root / "pw")
    return root


def _flip_tensor_byte(path):
    damage.flip_byte(path, -5)  # the last tensor's data: safetensors itself does not notice


def _flip_header_byte(path):
    damage.flip_byte(path, 12)  # inside the JSON header


def _change_a_stored_number(path):
    """Change one digit inside the metadata strings: the header stays valid JSON of the same length, so
    only the digest (which covers the metadata too) can tell."""
    data = bytearray(path.read_bytes())
    n = int.from_bytes(data[:8], "little")
    for key in (b'elapsed_s\\": ', b'grid_size\\": '):
        at = data.find(key, 8, 8 + n)
        if at >= 0:
            i = at + len(key)
            assert chr(data[i]).isdigit(), data[at : i + 5]
            data[i] = ord("7") if data[i] != ord("7") else ord("3")
            path.write_bytes(bytes(data))
            return
    raise AssertionError(f"no stored number found in {path}")


CHECKPOINT_DAMAGE = {
    "truncated": (lambda p: damage.truncate(p, 0.5), "not a valid"),
    "flipped tensor byte": (_flip_tensor_byte, "checksum mismatch"),
    "flipped header byte": (_flip_header_byte, "not a valid"),
    "changed stored number": (_change_a_stored_number, "checksum mismatch"),
    "random bytes": (lambda p: damage.random_bytes(p, seed=5), "not a valid"),
    "text file": (lambda p: damage.wrong_type(p, "text"), "not a valid"),
    "empty file": (lambda p: damage.wrong_type(p, "empty"), "not a valid"),
}


@pytest.mark.parametrize("fmt", ["training", "inference"])
@pytest.mark.parametrize("case", list(CHECKPOINT_DAMAGE))
def test_damaged_checkpoint_fails_eval_and_demo_in_one_line(world, tmp_path, capsys, fmt, case):
    folder = tmp_path / "ckpt"
    shutil.copytree(world / ("run" if fmt == "training" else "pw"), folder)
    weights = folder / "model.safetensors"
    hurt, words = CHECKPOINT_DAMAGE[case]
    hurt(weights)
    before = damage.snapshot(folder)
    assert main(["eval", "--checkpoint", str(folder), "--data", str(world / "data"), "--json"]) == 1
    out, err = capsys.readouterr()
    assert out == ""
    damage.assert_one_line_error(err, "eval", weights, words)
    if fmt == "inference":  # demo and planner read PointWorld checkpoints (a GBND run is refused before reading)
        assert main(["demo", "--checkpoint", str(folder), "--out", str(tmp_path / "demo")]) == 1
        damage.assert_one_line_error(capsys.readouterr().err, "demo", weights, words)
        assert main(["plan", "run", "--family", "push_box", "--dynamics", "model", "--checkpoint", str(folder),
                     "--out", str(tmp_path / "plan")]) == 1
        damage.assert_one_line_error(capsys.readouterr().err, "plan run", weights, words)
    assert damage.snapshot(folder) == before


def test_swapped_files_are_named(world, tmp_path, capsys):
    """A shard where the weights should be, and a GBND run given to the PointWorld-only demo."""
    folder = tmp_path / "pw"
    shutil.copytree(world / "pw", folder)
    shutil.copy(world / "data" / "shard-000000.tar", folder / "model.safetensors")
    assert main(["eval", "--checkpoint", str(folder), "--data", str(world / "data")]) == 1
    damage.assert_one_line_error(capsys.readouterr().err, "eval", folder / "model.safetensors", "not a valid")
    run = tmp_path / "run"
    shutil.copytree(world / "run", run)
    assert main(["demo", "--checkpoint", str(run), "--out", str(tmp_path / "demo")]) == 2  # valid, wrong kind
    err = capsys.readouterr().err
    assert "holds a 'gbnd' model, not a PointWorld model" in err and "Traceback" not in err


def test_resume_skips_damaged_newest_checkpoints_and_ends_exactly_as_uninterrupted(world, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(world / "run", run)
    (run / "model.safetensors").unlink()  # as if the run had been killed after its step-4 checkpoint
    ckpts = dict(list_checkpoints(run / "checkpoints"))
    damage.truncate(ckpts[4], 0.7)
    _flip_tensor_byte(ckpts[3])
    assert main(_train_argv(world / "data", run)) == 0
    err = capsys.readouterr().err
    assert f"damaged checkpoint {ckpts[4]}: not a valid" in err
    assert f"damaged checkpoint {ckpts[3]}: checksum mismatch" in err
    assert "resuming from the newest good checkpoint, step_00000002.safetensors (step 2)" in err
    for step in (3, 4):  # kept for inspection under another name, and written again by the resumed run
        assert ckpts[step].with_name(ckpts[step].name + ".corrupt").is_file()
    reference = dict(list_checkpoints(world / "run" / "checkpoints"))
    for step in (1, 2, 3, 4):  # every tensor (model, AdamW, RNG) of every step byte for byte, data positions
        assert damage.checkpoint_state(ckpts[step]) == damage.checkpoint_state(reference[step]), step
    a, _, _ = load_checkpoint(world / "run" / "model.safetensors")
    b, _, _ = load_checkpoint(run / "model.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_resume_with_every_checkpoint_damaged_stops_and_changes_nothing(world, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(world / "run", run)
    (run / "model.safetensors").unlink()
    for _, path in list_checkpoints(run / "checkpoints"):
        damage.truncate(path, 0.9)
    before = damage.snapshot(run)
    assert main(_train_argv(world / "data", run)) == 1
    damage.assert_one_line_error(capsys.readouterr().err, "train", run / "checkpoints", "every checkpoint is damaged")
    assert damage.snapshot(run) == before


def test_save_model_gives_the_same_bytes_every_time(world, tmp_path):
    """Two metadata keys (config and digest): safetensors alone would order them at random per call."""
    from pointworld.model.inference import load_model, save_model

    model = load_model(world / "pw")
    outs = {save_model(model, tmp_path / f"s{i}").joinpath("model.safetensors").read_bytes() for i in range(8)}
    assert len(outs) == 1
    assert outs == {(world / "pw" / "model.safetensors").read_bytes()}


@pytest.mark.parametrize("content", [b'{"train_config": {"voxel', b"[1, 2]", b"\xff\xfe binary"])
def test_damaged_training_record_beside_a_checkpoint_is_named(world, tmp_path, content):
    """The viewer reads the preprocessing of the shipped format from training.json beside the weights."""
    from pointworld.errors import CorruptFileError
    from pointworld.viz.rollout_scene import checkpoint_preprocess

    folder = tmp_path / "pw"
    shutil.copytree(world / "pw", folder)
    (folder / "training.json").write_bytes(b'{"train_config": {"voxel_size": 0.02}}')
    assert checkpoint_preprocess(folder).voxel_size == pytest.approx(0.02)  # intact, it is used
    (folder / "training.json").write_bytes(content)
    with pytest.raises(CorruptFileError, match="training.json: not a valid training record"):
        checkpoint_preprocess(folder)


def test_rerun_of_a_finished_run_rewrites_a_damaged_final_model(world, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(world / "run", run)
    damage.truncate(run / "model.safetensors", 0.5)
    checkpoints = damage.snapshot(run / "checkpoints")
    assert main(_train_argv(world / "data", run)) == 0
    assert "damaged final model" in capsys.readouterr().err
    a, _, _ = load_checkpoint(world / "run" / "model.safetensors")
    b, _, _ = load_checkpoint(run / "model.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert damage.snapshot(run / "checkpoints") == checkpoints  # nothing retrained, nothing re-saved


def test_resume_survives_a_log_with_torn_and_zero_filled_rows(world, tmp_path, capsys):
    """A power loss can leave NUL blocks at the end of an appended file; csv refuses NUL bytes."""
    import csv

    run = tmp_path / "run"
    shutil.copytree(world / "run", run)
    (run / "model.safetensors").unlink()
    checkpoints = dict(list_checkpoints(run / "checkpoints"))
    checkpoints[4].unlink()  # resume from step 3: the log's step-4 row must go, steps 1-3 stay
    whole = (run / "log.csv").read_bytes()
    (run / "log.csv").write_bytes(whole + b"\x00" * 700 + b"5,1.0,\xff\xfe")
    assert main(_train_argv(world / "data", run)) == 0
    with (run / "log.csv").open(newline="") as f:
        steps = [int(r["step"]) for r in csv.DictReader(f)]
    assert steps == [1, 2, 3, 4]  # 1-3 kept from before, 4 logged again by the resumed run


def test_damaged_config_json_is_named_when_the_weights_carry_no_config(world, tmp_path, capsys):
    """Weights written without metadata (other tools) take their config from config.json beside them (the
    demo's loader, model.inference.load_model; eval wants the config in the metadata)."""
    from safetensors.torch import load_file, save_file

    from pointworld.model.inference import load_model

    folder = tmp_path / "bare"
    folder.mkdir()
    save_file(load_file(str(world / "pw" / "model.safetensors")), str(folder / "model.safetensors"))
    shutil.copy(world / "pw" / "config.json", folder / "config.json")
    assert load_model(folder).cfg.horizon == 3  # intact: the config comes from config.json
    damage.truncate(folder / "config.json", 0.5)
    assert main(["demo", "--checkpoint", str(folder), "--out", str(tmp_path / "demo")]) == 1
    damage.assert_one_line_error(capsys.readouterr().err, "demo", folder / "config.json", "not a valid model config")
