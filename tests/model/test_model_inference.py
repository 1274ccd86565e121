"""WorldModel: checkpoint round trip (safetensors + JSON), single and batched-K predictions."""

from __future__ import annotations

import dataclasses
import json
import threading

import numpy as np
import pytest
import torch
from tests.conftest import random_flow_clip

from pointworld.config import ModelConfig
from pointworld.data.collate import collate_clips
from pointworld.model.inference import WorldModel, config_from_dict, config_to_dict, load_model
from pointworld.model.pointworld import PointWorldModel


def small_model() -> PointWorldModel:
    torch.manual_seed(0)
    cfg = ModelConfig(enc_depths=(1, 1), enc_channels=(16, 32), enc_heads=(2, 4), enc_strides=(1, 2),
                      enc_patch_size=(64, 64), dec_depths=(1,), dec_channels=(16,), dec_heads=(2,),
                      dec_patch_size=(64,), drop_path=0.0)  # fmt: skip
    return PointWorldModel(cfg).eval()


def test_checkpoint_round_trip_keeps_weights_config_and_statistics(tmp_path, rng):
    m = small_model()
    batch = collate_clips([random_flow_clip(rng, num_points=60, num_robot=6)])
    m.fit_normalization([batch])
    wm = WorldModel(m, device="cpu")
    folder = wm.save(tmp_path / "ckpt")
    assert sorted(p.name for p in folder.iterdir()) == ["config.json", "model.safetensors"]
    assert json.loads((folder / "config.json").read_text())["enc_channels"] == [16, 32]
    back = WorldModel.from_checkpoint(folder, device="cpu")
    assert back.cfg == m.cfg
    torch.testing.assert_close(back.model.scene_std, m.scene_std)
    assert back.model.displacement_scale.item() == m.displacement_scale.item() != 1.0
    p1, v1 = wm.predict_batch(batch)
    p2, v2 = back.predict_batch(batch)
    torch.testing.assert_close(p1, p2, rtol=0, atol=0)
    torch.testing.assert_close(v1, v2, rtol=0, atol=0)
    # the weights file alone also loads (config from its metadata)
    (folder / "config.json").unlink()
    assert load_model(folder / "model.safetensors").cfg == m.cfg


def test_config_dict_round_trip_and_unknown_keys():
    cfg = ModelConfig()
    assert config_from_dict(json.loads(json.dumps(config_to_dict(cfg)))) == cfg
    with pytest.raises(ValueError, match="unknown keys"):
        config_from_dict({"enc_depths": [1], "width": 3})


def test_missing_checkpoint_raises(tmp_path):
    with pytest.raises(FileNotFoundError, match="model.safetensors"):
        WorldModel.from_checkpoint(tmp_path)


def test_predict_single_and_batched_candidates_agree(rng):
    wm = WorldModel(small_model(), device="cpu", max_batch=2)
    clip = random_flow_clip(rng, num_points=70, num_robot=6)
    flows = [dataclasses.replace(clip.robot, positions=clip.robot.positions + np.float32(0.02 * k)) for k in range(5)]
    pos, var = wm.predict(clip.scene, flows)
    assert pos.shape == (5, 10, 70, 3) and var.shape == (5, 10, 70) and pos.dtype == np.float32
    for k in (0, 3, 4):
        p1, v1 = wm.predict(clip.scene, flows[k])
        assert p1.shape == (10, 70, 3)
        np.testing.assert_allclose(pos[k], p1, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(var[k], v1, rtol=1e-4, atol=1e-5)
    assert np.abs(pos[0] - pos[4]).max() > 1e-4  # different actions, different futures
    threaded = WorldModel(wm.model, device="cpu", max_batch=2, threads=2)  # batches of 2, 2, 1 on two threads
    forward, callers = threaded.predict_batch, set()
    threaded.predict_batch = lambda batch: callers.add(threading.get_ident()) or forward(batch)
    pos2, var2 = threaded.predict(clip.scene, flows)
    assert callers and threading.get_ident() not in callers  # the forwards ran on the pool's threads
    np.testing.assert_array_equal(pos2, pos)  # the same batches as one thread: the same bits, in order
    np.testing.assert_array_equal(var2, var)


def test_predict_rejects_bad_inputs(rng):
    wm = WorldModel(small_model(), device="cpu")
    clip = random_flow_clip(rng, num_points=30, num_robot=4, horizon=4)
    with pytest.raises(ValueError, match="expected T = horizon \\+ 1 = 11 frames, got 5"):
        wm.predict(clip.scene, clip.robot)
    with pytest.raises(ValueError, match="no candidate"):
        wm.predict(clip.scene, [])
    with pytest.raises(ValueError, match="max_batch"):
        WorldModel(small_model(), max_batch=0)
    with pytest.raises(ValueError, match="threads"):
        WorldModel(small_model(), threads=0)


def test_loads_training_checkpoints_of_the_train_package(tmp_path, rng):
    """The format pointworld.train writes: tensors under 'model/', the model spec in 'pointworld' metadata."""
    from safetensors.torch import save_file

    m = small_model()
    spec = {"format": "pointworld-train-v1", "model": {"name": "pointworld", "config": config_to_dict(m.cfg)}}
    tensors = {f"model/{k}": v.contiguous() for k, v in m.state_dict().items()}
    tensors["rng/torch_cpu"] = torch.get_rng_state()
    (tmp_path / "checkpoints").mkdir()
    save_file(tensors, str(tmp_path / "checkpoints" / "step_00000010.safetensors"), {"pointworld": json.dumps(spec)})
    wm = WorldModel.from_checkpoint(tmp_path, device="cpu")
    batch = collate_clips([random_flow_clip(rng, num_points=30, num_robot=4)])
    torch.testing.assert_close(wm.predict_batch(batch)[0], WorldModel(m, device="cpu").predict_batch(batch)[0])
    spec["model"]["name"] = "gbnd"
    save_file(tensors, str(tmp_path / "other.safetensors"), {"pointworld": json.dumps(spec)})
    with pytest.raises(ValueError, match="not a PointWorld model"):
        load_model(tmp_path / "other.safetensors")
