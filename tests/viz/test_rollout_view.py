"""`pointworld view rollout`: predictions vs ground truth on the server, in a browser, and exported."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pointworld.config import PreprocessConfig
from pointworld.data.dataset import ShardIndex
from pointworld.viz.browser import screenshot
from pointworld.viz.colormap import colormap
from pointworld.viz.data_view import ROBOT_COLOR
from pointworld.viz.rollout_scene import build_rollout
from pointworld.viz.rollout_view import RolloutViewer
from pointworld.viz.server import url_of
from tests.viz.conftest import count_near, load_png

PREPROCESS = dataclasses.replace(PreprocessConfig(), max_scene_points=1200, max_robot_points=200)


@pytest.fixture(scope="module")
def world_model():
    from pointworld.demo import load_world_model

    model, _ = load_world_model(None)  # the shipped checkpoint (an untrained tiny model in a bare checkout)
    return model


@pytest.fixture(scope="module")
def rollout(sim_shards, world_model):
    return build_rollout(ShardIndex(sim_shards).read(0), PREPROCESS, world_model)


def test_rollout_scores_every_model_against_the_truth(rollout, sim_shards):
    assert list(rollout.predictions) == ["model", "zero_motion", "gripper_follow"]
    H, N = rollout.horizon, len(rollout.x0)
    assert H == 10 and 0 < N <= 1200 and rollout.moved.any()
    # World frame: the drawn points are points of the stored clip at t = 0, and the truth is their flow.
    raw = ShardIndex(sim_shards).read(0)
    flows = np.concatenate([c.flows for c in raw.cameras], axis=1)  # (T, N_all, 3)
    nearest = np.argmin(((flows[0][None, :, :] - rollout.x0[:50, None, :]) ** 2).sum(-1), axis=1)
    np.testing.assert_allclose(flows[0, nearest], rollout.x0[:50], atol=1e-5)
    np.testing.assert_allclose(flows[1:, nearest], rollout.gt[:, :50], atol=1e-5)
    zero = rollout.predictions["zero_motion"]
    np.testing.assert_allclose(zero.positions, np.broadcast_to(rollout.x0, (H, N, 3)), atol=1e-6)
    np.testing.assert_allclose(zero.error, np.linalg.norm(rollout.gt - rollout.x0, axis=-1), atol=1e-5)
    moved_error = zero.error[:, rollout.moved].mean(1)  # all points are valid in simulation
    np.testing.assert_allclose(zero.metrics["l2_moved_per_step"], moved_error, rtol=1e-6)
    assert zero.metrics["l2_static"] < 1e-3 < zero.metrics["l2_moved"]
    model = rollout.predictions["model"]
    assert model.sigma.shape == (H, N) and (model.sigma > 0).all() and zero.sigma is None


def test_viewer_steps_models_and_colour_maps(server, rollout):
    viewer = RolloutViewer(server, [rollout.clip_id], lambda i: rollout)
    model = rollout.predictions["model"]
    for step in (1, 7, 10):
        viewer.set_step(step)
        np.testing.assert_array_equal(viewer.pred_cloud.points, model.positions[step - 1])
        np.testing.assert_array_equal(viewer.gt_cloud.points, rollout.gt[step - 1])
        np.testing.assert_array_equal(viewer.robot_cloud.points, rollout.robot[step])
    # Error colours: the 'turbo' map of this step's error over a range fixed for all steps.
    viewer.color_menu.value = "error"
    values, _, _ = viewer.values("error", "model")
    vmax = max(float(np.percentile(values[:, rollout.moved], 99)), 1.0)
    np.testing.assert_array_equal(viewer.pred_cloud.colors, colormap(values[9], 0.0, vmax, "turbo"))
    assert "error" in viewer.legend.label and (viewer.legend.image < 200).any()
    # Baselines are switchable; zero motion puts every point back at t = 0 and has no σ to show.
    viewer.model_menu.value = "zero_motion"
    np.testing.assert_array_equal(viewer.pred_cloud.points, rollout.x0)
    viewer.color_menu.value = "sigma"
    assert "no σ" in viewer.legend.label
    np.testing.assert_array_equal(viewer.pred_cloud.colors, rollout.colors)
    viewer.show_lines.value = True
    assert len(viewer.error_lines.points) == int(rollout.moved.sum())
    assert "| model |" in viewer.metrics.content and "gripper_follow" in viewer.metrics.content


def test_browser_shows_prediction_and_legend(server, rollout, browser, tmp_path):
    viewer = RolloutViewer(server, [rollout.clip_id], lambda i: rollout, point_size=0.01)
    viewer.color_menu.value = "error"
    viewer.set_step(10)
    png = screenshot(url_of(server), tmp_path / "rollout.png", size=(900, 650),
                     check=lambda p: count_near(load_png(p), ROBOT_COLOR, tol=35) > 30)  # fmt: skip
    pixels = load_png(png)
    assert pixels.std() > 20 and count_near(pixels, ROBOT_COLOR, tol=35) > 30
    # The turbo map's low end (dark blue-violet) colours the many static points with ~0 error.
    low = tuple(int(v) for v in colormap(np.zeros(1), 0.0, 1.0, "turbo")[0])
    assert count_near(pixels, low, tol=40) > 200


def test_cli_exports_all_steps_and_rejects_bad_input(sim_shards, tmp_path, capsys):
    from pointworld.cli import main
    from pointworld.viz.export import read_recording

    out = tmp_path / "rollout.viser"
    assert main(["view", "rollout", "--data", str(sim_shards), "--port", "0", "--max-scene-points", "800",
                 "--export", str(out)]) == 0  # fmt: skip
    recording = read_recording(out)
    times = sorted({t for t, m in recording["messages"] if m.get("name") == "/prediction"})
    assert len(times) == 10 and recording["duration"] == pytest.approx(1.0)
    # The command `pointworld demo` prints: the demo's scene, simulated again, in the browser.
    demo = tmp_path / "demo.viser"
    assert main(["view", "rollout", "--demo", "--seed", "7", "--clip-index", "0", "--category", "rigid", "--port", "0",
                 "--max-scene-points", "600", "--baselines", "", "--export", str(demo)]) == 0  # fmt: skip
    assert any(m.get("name") == "/prediction" for _, m in read_recording(demo)["messages"])
    assert main(["view", "rollout", "--data", str(sim_shards), "--seed", "3"]) == 2
    assert "only with --demo" in capsys.readouterr().err
    assert main(["view", "rollout", "--data", str(tmp_path / "missing"), "--port", "0"]) == 2
    assert "no such folder" in capsys.readouterr().err
    assert main(["view", "rollout", "--data", str(sim_shards), "--export", str(tmp_path / "x.gif")]) == 2
    assert "--export" in capsys.readouterr().err


def test_trained_gbnd_loads_without_training_code_and_joins_the_rollout(sim_shards, tmp_path):
    import torch

    from pointworld.config import GBNDConfig
    from pointworld.data.collate import collate_clips
    from pointworld.errors import CorruptFileError
    from pointworld.model.baselines import GBND
    from pointworld.model.registry import model_spec
    from pointworld.train.checkpoint import save_checkpoint
    from pointworld.viz.rollout_scene import load_gbnd, model_input

    torch.manual_seed(0)
    cfg = GBNDConfig(hidden=16, rounds=1, horizon=10)
    gbnd = GBND(cfg).eval()
    path = tmp_path / "step_00000001.safetensors"
    save_checkpoint(path, gbnd.state_dict(), None, {"model": model_spec("gbnd", cfg), "step": 1})
    loaded = load_gbnd(path)
    for name, value in gbnd.state_dict().items():
        assert torch.equal(loaded.state_dict()[name], value), name
    raw = ShardIndex(sim_shards).read(0)
    rollout = build_rollout(raw, PREPROCESS, None, ("zero_motion",), loaded)
    assert list(rollout.predictions) == ["zero_motion", "gbnd"]
    with torch.inference_mode():
        want, log_var = gbnd(collate_clips([model_input(raw, PREPROCESS)]))
    centre = np.asarray(model_input(raw, PREPROCESS).metadata["preprocess"]["centre"], dtype=np.float32)
    np.testing.assert_allclose(rollout.predictions["gbnd"].positions, want.numpy() + centre, atol=1e-5)
    assert rollout.predictions["gbnd"].sigma.shape == log_var.shape
    data = bytearray(path.read_bytes())
    data[-10] ^= 0xFF  # a flipped byte in the weights
    path.write_bytes(bytes(data))
    with pytest.raises(CorruptFileError):
        load_gbnd(path)
