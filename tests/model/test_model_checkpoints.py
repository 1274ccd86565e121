"""The one checkpoint loader (pointworld.model.checkpoints): every kind, the kind check, damage."""

from __future__ import annotations

import pytest
import torch

from pointworld.config import GBNDConfig, ModelConfig
from pointworld.errors import CorruptFileError
from pointworld.model.baselines import GBND
from pointworld.model.checkpoints import load_trained_model, read_training_meta
from pointworld.model.inference import WorldModel, save_model
from pointworld.model.pointworld import PointWorldModel
from pointworld.model.registry import model_spec
from pointworld.train.checkpoint import save_checkpoint


def small_pointworld() -> PointWorldModel:
    torch.manual_seed(0)
    cfg = ModelConfig(enc_depths=(1, 1), enc_channels=(16, 32), enc_heads=(2, 4), enc_strides=(1, 2),
                      enc_patch_size=(64, 64), dec_depths=(1,), dec_channels=(16,), dec_heads=(2,),
                      dec_patch_size=(64,), drop_path=0.0, horizon=3)  # fmt: skip
    model = PointWorldModel(cfg).eval()
    with torch.no_grad():
        model.displacement_scale.fill_(0.03)  # not the initial value: a lost buffer would show
    return model


def _same_state(a: torch.nn.Module, b: torch.nn.Module) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    assert sorted(sa) == sorted(sb)
    for name in sa:
        assert torch.equal(sa[name], sb[name]), name


def _flip_last_byte(path) -> None:
    data = bytearray(path.read_bytes())
    data[-10] ^= 0xFF  # inside the tensor bytes, after the header
    path.write_bytes(bytes(data))


def test_training_checkpoints_of_both_models_load_with_their_meta(tmp_path):
    pw = small_pointworld()
    path = tmp_path / "pw.safetensors"
    save_checkpoint(path, pw.state_dict(), None, {"step": 7, "model": model_spec("pointworld", pw.cfg),
                                                  "train_config": {"voxel_size": 0.02}})  # fmt: skip
    model, meta = load_trained_model(path)
    assert isinstance(model, PointWorldModel) and not model.training
    _same_state(model, pw)
    assert meta["step"] == 7 and meta["model"]["name"] == "pointworld" and meta["train_config"]["voxel_size"] == 0.02
    _same_state(WorldModel.from_checkpoint(path, device="cpu").model, pw)  # the inference API: the same loader

    torch.manual_seed(0)
    gbnd = GBND(GBNDConfig(hidden=16, rounds=1, horizon=3)).eval()
    gpath = tmp_path / "gbnd.safetensors"
    save_checkpoint(gpath, gbnd.state_dict(), None, {"step": 2, "model": model_spec("gbnd", gbnd.cfg)})
    loaded, gmeta = load_trained_model(gpath, expect="gbnd")
    assert isinstance(loaded, GBND) and gmeta["step"] == 2
    _same_state(loaded, gbnd)


def test_the_kind_is_checked_before_the_tensors_are_read(tmp_path):
    torch.manual_seed(0)
    gbnd = GBND(GBNDConfig(hidden=16, rounds=1, horizon=3))
    path = tmp_path / "gbnd.safetensors"
    save_checkpoint(path, gbnd.state_dict(), None, {"step": 1, "model": model_spec("gbnd", gbnd.cfg)})
    _flip_last_byte(path)
    with pytest.raises(ValueError, match="holds a 'gbnd' model, not a PointWorld model") as info:
        WorldModel.from_checkpoint(path, device="cpu")
    assert not isinstance(info.value, CorruptFileError)  # the wrong kind, said before the damage is found
    with pytest.raises(CorruptFileError, match="checksum mismatch"):
        load_trained_model(path, expect="gbnd")  # the right kind: the damage is found


def test_inference_format_loads_and_refuses_another_kind(tmp_path):
    pw = small_pointworld()
    folder = save_model(pw, tmp_path / "ckpt")
    model, meta = load_trained_model(folder)
    _same_state(model, pw)
    assert meta == {"model": model_spec("pointworld", pw.cfg), "step": None}
    with pytest.raises(ValueError, match="holds a 'pointworld' model, not a GBND baseline"):
        load_trained_model(folder, expect="gbnd")
    with pytest.raises(CorruptFileError, match="not a pointworld training checkpoint"):
        read_training_meta(folder / "model.safetensors")


def test_the_recorded_training_config_reaches_every_reader(tmp_path):
    """eval (the loader's meta) and the viewer (checkpoint_train_config) read the same training record."""
    import json

    from pointworld.config import run_preprocess_config
    from pointworld.model.checkpoints import checkpoint_train_config

    folder = save_model(small_pointworld(), tmp_path / "ckpt")
    assert checkpoint_train_config(folder) is None and "train_config" not in load_trained_model(folder)[1]
    (folder / "training.json").write_text(json.dumps({"train_config": {"voxel_size": 0.03}}), encoding="utf-8")
    _, meta = load_trained_model(folder)
    assert meta["train_config"] == checkpoint_train_config(folder) == {"voxel_size": 0.03}
    assert run_preprocess_config(meta["train_config"]).voxel_size == 0.03
    pw = small_pointworld()
    path = tmp_path / "step_00000001.safetensors"
    save_checkpoint(path, pw.state_dict(), None, {"step": 1, "model": model_spec("pointworld", pw.cfg),
                                                  "train_config": {"max_scene_points": 500}})  # fmt: skip
    assert checkpoint_train_config(path) == load_trained_model(path)[1]["train_config"] == {"max_scene_points": 500}
