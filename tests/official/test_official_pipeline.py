"""The release's test-time preprocessing and the eval path for converted checkpoints."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from fixture_data import CHECKPOINT, SHARD, meta, reference

from pointworld.cli import main as cli_main
from pointworld.data.official_shards import read_official_shard
from pointworld.model.checkpoints import load_trained_model
from pointworld.model.official.convert import convert_checkpoint
from pointworld.model.official.features import flow_derivatives, robot_features, scene_features
from pointworld.model.official.pipeline import choose_cameras, grid_select, release_sample, robot_points


@pytest.mark.parametrize("clip", ["clip0", "clip1", "unique_voxel"])
def test_features_are_the_release_features(clip):
    """Scene (gripper flags, distance to the robot per frame) and robot (colour, velocity, acceleration)."""
    ref = reference()
    feat, rfeat, robot = (ref[f"{clip}/in/{k}"] for k in ("scene_features_raw", "robot_features_raw", "robot_flows"))
    ours = scene_features(ref[f"{clip}/in/scene_coord0"], feat[:, 3:6], feat[:, 6:9], feat[0, 9:20], robot)
    torch.testing.assert_close(ours, feat, rtol=0, atol=1e-6)
    torch.testing.assert_close(robot_features(robot, rfeat[..., 6:9], rfeat[:, 0, 9]), rfeat, rtol=0, atol=1e-6)


def test_flow_derivatives_are_central_differences():
    x = torch.arange(5, dtype=torch.float32)[:, None, None] ** 2 * torch.ones(1, 2, 3)  # x = t^2
    v, a = flow_derivatives(x)
    assert v[:, 0, 0].tolist() == [1.0, 2.0, 4.0, 6.0, 7.0]
    assert a[:, 0, 0].tolist() == [1.0, 1.5, 2.0, 1.5, 1.0]


def test_camera_choice_and_order_are_the_release_ones():
    for clip in ("clip0", "clip1"):
        m = meta()["clips"][clip]
        assert choose_cameras(["camera_20521388", "camera_29838012"], m["key"], 2, 2) == m["camera_order_serials"]


def test_grid_select_keeps_one_point_per_voxel():
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 0.1, (2000, 3)).astype(np.float32)
    sel = grid_select(pts, 0.015)
    voxels = np.floor(pts / 0.015).astype(np.int64)
    assert len({tuple(v) for v in voxels[sel]}) == sel.size == len({tuple(v) for v in voxels})


def test_release_sample_of_the_fixture_shard():
    for rec in read_official_shard(SHARD):
        m = next(v for v in meta()["clips"].values() if v["key"] == rec.key)
        rp, rn = robot_points(rec)
        s = release_sample(rec, rp, rn, 0.015)
        n = s.inputs.scene_coord0.shape[0]
        # Our robot points differ from the release's mesh sampler, which moves the centring shift a little.
        assert abs(n - m["Ns"]) <= 0.01 * m["Ns"]
        assert s.cameras == m["camera_order_serials"]
        both = torch.cat([s.inputs.scene_coord0, s.inputs.robot_flows[0]])
        assert both.mean(0).abs().max() < 1e-5  # centred on scene + robot points at t = 0
        np.testing.assert_array_equal(s.flows[0], s.inputs.scene_coord0.numpy())


def test_eval_and_loader_take_a_converted_checkpoint(tmp_path, capsys):
    conv = convert_checkpoint(CHECKPOINT, tmp_path / "conv")
    model, info = load_trained_model(conv)
    assert info["model"]["name"] == "official" and model.cfg.ptv3_size == "fixture_tiny"
    assert cli_main(["eval", "--checkpoint", str(conv), "--data", str(SHARD), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["model"] == "official" and out["num_clips"] == 2
    assert out["l2"] > out["baselines"]["zero_motion"]["l2"]  # random weights lose to standing still
    assert cli_main(["eval", "--checkpoint", str(conv), "--data", str(SHARD), "--baselines", "zero_motion"]) == 2
    assert cli_main(["eval", "--checkpoint", str(conv), "--data", str(SHARD), "--threads", "2"]) == 2
    assert "--threads: not available for a converted release checkpoint" in capsys.readouterr().err


def test_evaluate_official_on_our_shards(tmp_path):
    """Our shard folders with DROID-robot clips go through the same path (exported in memory)."""
    from pointworld.data.official_shards import to_raw_clip
    from pointworld.data.shards import ShardWriter
    from pointworld.model.official.evaluate import evaluate_official

    with ShardWriter(tmp_path / "ours") as writer:
        for rec in read_official_shard(SHARD):
            writer.write(to_raw_clip(rec))
    conv = convert_checkpoint(CHECKPOINT, tmp_path / "conv")
    ours = evaluate_official(conv, tmp_path / "ours", max_clips=1)
    released = evaluate_official(conv, SHARD, max_clips=1)
    assert ours["model"]["num_clips"] == 1
    assert ours["model"]["l2"] == pytest.approx(released["model"]["l2"], rel=1e-6)  # the same clip either way
