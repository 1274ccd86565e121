"""`pointworld train` and `pointworld eval` end to end on a tiny shard folder (CLI, real data path)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pointworld.cli import main
from pointworld.data.shards import ShardWriter
from tests.conftest import random_raw_clip


@pytest.fixture(scope="module")
def shard_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("shards")
    rng = np.random.default_rng(5)
    with ShardWriter(out, max_clips_per_shard=2) as writer:
        for i in range(4):
            writer.write(random_raw_clip(rng, f"clip{i:02d}", domain="real" if i % 2 else "sim"))
    return out


def test_train_then_eval_cli(shard_dir, tmp_path, capsys):
    run = tmp_path / "run"
    code = main(["train", "--model", "gbnd", "--gbnd-hidden", "16", "--gbnd-rounds", "1",
                 "--data", str(shard_dir), "--eval-data", str(shard_dir),
                 "--out", str(run), "--steps", "3", "--batch-size", "2", "--checkpoint-every", "2",
                 "--log-every", "1", "--no-progress", "--json"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["steps"] == 3 and np.isfinite(summary["final_loss"])
    assert (run / "model.safetensors").is_file() and (run / "log.csv").is_file()
    assert not (run / "cache").exists()  # GBND reads no robot distances
    assert summary["eval"]["num_clips"] == 4
    _check_tensorboard(run, steps=[1, 2, 3])

    other = tmp_path / "other"  # a second GBND (another seed, one step): the --gbnd-checkpoint
    assert main(["train", "--model", "gbnd", "--gbnd-hidden", "16", "--gbnd-rounds", "1", "--data", str(shard_dir),
                 "--out", str(other), "--steps", "1", "--batch-size", "2", "--seed", "7", "--no-progress"]) == 0
    capsys.readouterr()
    code = main(["eval", "--checkpoint", str(run), "--data", str(shard_dir), "--baselines",
                 "zero_motion,gripper_follow,gbnd", "--gbnd-checkpoint", str(other), "--json"])
    assert code == 0
    result = json.loads(capsys.readouterr().out)
    for block in (result, *result["baselines"].values()):
        for key in ("l2", "l2_moved", "l2_static", "l2_moved_per_step", "num_clips"):
            assert key in block
        assert block["num_clips"] == 4 and len(block["l2_moved_per_step"]) == 3
    # The baseline slot evaluates the checkpoint it was given, exactly as the model slot would...
    assert main(["eval", "--checkpoint", str(other), "--data", str(shard_dir), "--json"]) == 0
    alone = json.loads(capsys.readouterr().out)
    assert result["baselines"]["gbnd"]["l2"] == pytest.approx(alone["l2"], rel=1e-6)
    # ...and not the model's: two different checkpoints, two different numbers.
    # (Barely trained, they differ by ~3e-4 relative, far above the 1e-6 the equality above allows.)
    assert abs(result["l2"] - alone["l2"]) > 1e-5 * alone["l2"]
    assert result["baselines"]["zero_motion"]["l2"] > 0


def _check_tensorboard(run, steps, evaluated=True):
    """The run's TensorBoard log holds the training loss at `steps`, once each, and the final evaluation."""
    accumulator = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
    events = accumulator.EventAccumulator(str(run / "tensorboard"))
    events.Reload()
    assert [e.step for e in events.Scalars("train/loss")] == steps
    if evaluated:
        assert [e.step for e in events.Scalars("eval/l2_moved")] == steps[-1:]


def test_eval_cli_bad_input(shard_dir, capsys):
    assert main(["eval", "--data", str(shard_dir), "--baselines", "nope"]) == 2
    assert "--baselines" in capsys.readouterr().err
    assert main(["eval", "--data", str(shard_dir), "--baselines", "gbnd"]) == 2
    assert main(["train", "--data", str(shard_dir / "missing"), "--out", "x", "--model", "gbnd"]) == 2


def test_kill_9_then_rerun_gives_the_uninterrupted_result(shard_dir, tmp_path, capsys):
    import time

    import torch

    from pointworld.train.checkpoint import list_checkpoints, load_checkpoint
    from tests.faults.killer import run_killed

    def argv(out):
        return ["train", "--model", "gbnd", "--gbnd-hidden", "16", "--gbnd-rounds", "1", "--data", str(shard_dir),
                "--out", str(out), "--steps", "8", "--batch-size", "1", "--checkpoint-every", "1",
                "--log-every", "1", "--no-progress", "--json"]

    assert main(argv(tmp_path / "full")) == 0
    capsys.readouterr()
    run = tmp_path / "killed"
    # SIGKILL right after the step-3 checkpoint, every time (no race with a fast run that might finish first).
    run_killed("after-checkpoint:3", argv(run))
    assert list_checkpoints(run / "checkpoints")[-1][0] == 3
    assert not (run / "model.safetensors").exists()
    # TensorBoard orders event files by the second they were opened in: resume in a later second, as any
    # real resume does, so that the rerun's file sorts after the killed run's.
    time.sleep(1.1)
    assert main(argv(run)) == 0
    capsys.readouterr()
    a = load_checkpoint(tmp_path / "full" / "model.safetensors")[0]
    b = load_checkpoint(run / "model.safetensors")[0]
    for k in a:
        assert torch.equal(a[k], b[k]), k
    _check_tensorboard(run, steps=list(range(1, 9)), evaluated=False)  # rows past the checkpoint purged


def test_eval_cli_reads_the_inference_checkpoint_format(shard_dir, tmp_path, capsys):
    """`pointworld eval` takes the folder save_model writes (the shipped checkpoint), not only run folders."""
    import dataclasses

    import torch

    from pointworld.config import model_preset
    from pointworld.model.checkpoints import load_trained_model
    from pointworld.model.inference import save_model
    from pointworld.model.pointworld import PointWorldModel

    torch.manual_seed(0)
    model = PointWorldModel(dataclasses.replace(model_preset("tiny"), horizon=3)).eval()
    folder = save_model(model, tmp_path / "shipped")
    loaded, meta = load_trained_model(folder)
    assert meta["model"]["name"] == "pointworld" and meta["step"] is None
    for name, value in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[name], value), name
    assert main(["eval", "--checkpoint", str(folder), "--data", str(shard_dir), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["model"] == "pointworld" and result["num_clips"] == 4


@pytest.mark.parametrize("argv", [["--max-clips", "0"], ["--move-threshold", "-0.01"], ["--window", "0"]])
def test_eval_cli_names_the_bad_flag(shard_dir, capsys, argv):
    assert main(["eval", "--data", str(shard_dir), "--baselines", "zero_motion", *argv]) == 2
    assert argv[0] in capsys.readouterr().err


def test_eval_cli_num_cameras_must_be_a_count_or_random(shard_dir, capsys):
    with pytest.raises(SystemExit) as exc:  # argparse's own usage error, naming the flag
        main(["eval", "--data", str(shard_dir), "--baselines", "zero_motion", "--num-cameras", "two"])
    assert exc.value.code == 2 and "--num-cameras" in capsys.readouterr().err


def test_eval_cli_refuses_an_empty_data_folder(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    with ShardWriter(tmp_path / "empty", max_clips_per_shard=2):
        pass
    assert main(["eval", "--data", str(tmp_path / "empty"), "--baselines", "zero_motion"]) == 2
    assert "no evaluation clips" in capsys.readouterr().err


def test_train_records_preprocessing_and_displacement_scale_and_eval_uses_them(shard_dir, tmp_path, capsys):
    """--max-scene-points / --voxel-size reach the training data, are saved with the run and read back by eval;
    --displacement-scale replaces the fitted scale."""
    from pointworld.config import run_preprocess_config
    from pointworld.data.opening import open_shards
    from pointworld.model.checkpoints import load_trained_model

    run = tmp_path / "run"
    code = main(["train", "--preset", "tiny", "--data", str(shard_dir), "--out", str(run), "--steps", "2",
                 "--batch-size", "2", "--max-scene-points", "20", "--voxel-size", "0.02",
                 "--displacement-scale", "0.05", "--no-progress", "--json"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["train_config"]["max_scene_points"] == 20
    assert summary["distance_cache"]["entries"] == 4 and summary["distance_cache"]["bytes"] > 0
    model, meta = load_trained_model(run)
    assert float(model.displacement_scale) == pytest.approx(0.05)
    pre = run_preprocess_config(meta["train_config"])
    assert (pre.max_scene_points, pre.voxel_size) == (20, 0.02)
    # The recorded preprocessing is what the data path applies (the random clips hold more than 20 points).
    capped = next(iter(open_shards(str(shard_dir), train=False, seed=0, num_cameras=None, preprocess=pre)))
    full = next(iter(open_shards(str(shard_dir), train=False, seed=0, num_cameras=None)))
    assert len(capped.scene.points) == 20 < len(full.scene.points)
    # The clips' robot distances went through the run's cache: one entry per clip (4 clips, each seen).
    assert len(list((run / "cache" / "robot_distance").glob("*.npz"))) == 4

    assert main(["eval", "--checkpoint", str(run), "--data", str(shard_dir), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["preprocess"] == {"voxel_size": 0.02, "max_scene_points": 20}
    # Resuming the run with another preprocessing is refused, naming the setting.
    assert main(["train", "--preset", "tiny", "--data", str(shard_dir), "--out", str(run), "--steps", "3",
                 "--batch-size", "2", "--max-scene-points", "30", "--voxel-size", "0.02",
                 "--displacement-scale", "0.05", "--no-progress"]) == 2
    assert "max_scene_points" in capsys.readouterr().err


@pytest.mark.parametrize("rollout", ["teacher_forcing", "self_feeding"])
def test_train_cli_autoregressive_pointworld_then_eval(shard_dir, tmp_path, capsys, rollout):
    """A one-step PointWorld model: its input statistics are fitted on one-step windows, eval rolls it out."""
    run = tmp_path / "run"
    assert main(["train", "--preset", "tiny", "--data", str(shard_dir), "--out", str(run), "--steps", "2",
                 "--batch-size", "2", "--rollout", rollout, "--self-feeding-warmup", "1", "--no-progress",
                 "--eval-data", str(shard_dir), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert np.isfinite(summary["final_loss"]) and summary["eval"]["num_clips"] == 4
    assert main(["eval", "--checkpoint", str(run), "--data", str(shard_dir), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["num_clips"] == 4 and len(result["l2_moved_per_step"]) == 3


def test_run_preprocess_config_defaults_to_table_1():
    import dataclasses

    from pointworld.config import PreprocessConfig, TrainConfig, run_preprocess_config

    assert run_preprocess_config(None) == PreprocessConfig()
    assert run_preprocess_config(dataclasses.asdict(TrainConfig())) == PreprocessConfig()
    assert run_preprocess_config({"steps": 5}) == PreprocessConfig()  # a run from before the overrides
    assert run_preprocess_config({"voxel_size": None, "max_scene_points": 99}).max_scene_points == 99


@pytest.mark.parametrize("argv", [["--lr", "0"], ["--grad-clip", "-1"], ["--weight-decay", "-0.1"],
                                  ["--warmup-steps", "-1"], ["--voxel-size", "0"], ["--max-scene-points", "0"],
                                  ["--displacement-scale", "-1"], ["--robot-token-cell", "-0.01"],
                                  ["--robot-token-cell", "0.02"], ["--distance-cache-mb", "-1"]])
def test_train_cli_names_the_bad_flag(shard_dir, tmp_path, capsys, argv):
    code = main(["train", "--model", "gbnd", "--data", str(shard_dir), "--out", str(tmp_path / "r"), *argv])
    assert code == 2
    assert argv[0] in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_train_takes_one_data_worker_by_default_where_it_may_use_two_cpus(monkeypatch):
    import os

    from pointworld.cli import build_parser

    argv = ["train", "--data", "d", "--out", "o"]
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    assert build_parser().parse_args(argv).workers == 1
    assert build_parser().parse_args([*argv, "--workers", "0"]).workers == 0
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {3}, raising=False)
    assert build_parser().parse_args(argv).workers == 0  # one CPU: a worker would only compete with the step


def test_train_and_eval_in_bf16_from_the_cli(shard_dir, tmp_path, capsys, monkeypatch):
    """--precision bf16 through train and eval (bf16 emulated where the CPU lacks AMX / AVX-512 BF16, so this runs
    on every machine): finite losses and metrics, the run records its precision, and eval says what it ran."""
    import pointworld.model.precision as precision

    monkeypatch.setattr(precision, "bf16_support", lambda *a, **k: (True, "emulated for the test"))
    run = tmp_path / "run"
    assert main(["train", "--preset", "tiny", "--data", str(shard_dir), "--out", str(run), "--steps", "2",
                 "--batch-size", "2", "--max-scene-points", "40", "--precision", "bf16", "--no-progress",
                 "--json"]) == 0  # fmt: skip
    summary = json.loads(capsys.readouterr().out)
    assert np.isfinite(summary["final_loss"]) and summary["train_config"]["precision"] == "bf16"
    assert main(["eval", "--checkpoint", str(run), "--data", str(shard_dir), "--precision", "bf16", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["precision"] == "bf16" and np.isfinite(result["l2"])
