"""The release-checkpoint converter: what it maps, and what it refuses (with nothing written)."""

from __future__ import annotations

import argparse
import datetime
import json

import pytest
import torch
from fixture_data import CHECKPOINT
from safetensors.torch import load_file

from pointworld.cli import main as cli_main
from pointworld.model.official.convert import (
    ALLOWED_GLOBALS,
    CheckpointError,
    convert_checkpoint,
    is_converted_checkpoint,
    map_key,
)


def _release() -> dict:
    with torch.serialization.safe_globals(ALLOWED_GLOBALS):
        return torch.load(CHECKPOINT, map_location="cpu", weights_only=True)


def _refused(tmp_path, ckpt: dict, match: str) -> None:
    src, out = tmp_path / "bad.pt", tmp_path / "out"
    torch.save(ckpt, src)
    with pytest.raises(CheckpointError, match=match):
        convert_checkpoint(src, out)
    assert not out.exists() or not any(out.iterdir()), "a refused checkpoint must leave nothing behind"


def test_converted_weights_are_the_release_tensors(tmp_path):
    out = convert_checkpoint(CHECKPOINT, tmp_path / "conv")
    ours = load_file(str(out / "model.safetensors"))
    release = _release()["model"]
    assert len(ours) == len(release) == 642
    for name, value in release.items():
        mine = ours[map_key(name)]
        if name.endswith("cpe.0.weight"):  # spconv (C_out, 3, 3, 3, C_in) -> ours (27, C_in, C_out)
            value = value.permute(1, 2, 3, 4, 0).reshape(27, value.shape[4], value.shape[0])
        assert torch.equal(mine.reshape(value.shape), value), name
    cfg = json.loads((out / "config.json").read_text())["official_config"]
    assert cfg["ptv3_size"] == "fixture_tiny" and cfg["vit_embed_dim"] == 32 and cfg["vit_heads"] == 2
    assert cfg["enc_channels"] == [32, 32, 48, 64, 96] and cfg["patch_size"] == 64
    assert is_converted_checkpoint(out)


def test_refuses_a_tampered_key(tmp_path):
    ckpt = _release()
    sd = ckpt["model"]
    sd["dynamics_predictor.dynamics_head.1.weight_tampered"] = sd.pop("dynamics_predictor.dynamics_head.1.weight")
    _refused(tmp_path, ckpt, "unknown state-dict keys")


def test_refuses_a_missing_key(tmp_path):
    ckpt = _release()
    del ckpt["model"]["dynamics_predictor.robot_film_beta"]
    _refused(tmp_path, ckpt, "missing")


def test_refuses_a_wrong_shape(tmp_path):
    ckpt = _release()
    key = "dynamics_predictor.predictor_model.enc.enc2.block0.attn.qkv.weight"
    ckpt["model"][key] = torch.zeros(144, 47)
    _refused(tmp_path, ckpt, "enc2.block0.attn.qkv.weight: shape")


def test_refuses_an_unknown_size(tmp_path):
    ckpt = _release()
    ckpt["model_contract"]["ptv3_size"] = "huge"
    _refused(tmp_path, ckpt, "unknown size 'huge'")


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda c: c.__setitem__("checkpoint_schema_version", 2), "checkpoint_schema_version"),
        (lambda c: c["model_contract"].__setitem__("attention_registers", 4), "unknown fields"),
        (lambda c: c["data_contract"].__setitem__("domains", ["libero"]), "domains"),
        (lambda c: c.__setitem__("ema", {}), "unknown top-level keys"),
    ],
)
def test_refuses_an_unknown_contract(tmp_path, edit, match):
    ckpt = _release()
    edit(ckpt)
    _refused(tmp_path, ckpt, match)


def test_accepts_a_legacy_contract_without_camera_counts(tmp_path):
    ckpt = _release()
    for key in ("train_min_num_cameras", "train_max_num_cameras", "eval_min_num_cameras", "eval_max_num_cameras"):
        del ckpt["model_contract"][key]
    src = tmp_path / "legacy.pt"
    torch.save(ckpt, src)
    assert is_converted_checkpoint(convert_checkpoint(src, tmp_path / "out"))


def test_refuses_a_pickled_object_outside_the_allowed_types(tmp_path):
    ckpt = _release()
    ckpt["args"].created = datetime.datetime(2026, 1, 1)  # any class outside Namespace/set/tensors
    _refused(tmp_path, ckpt, "outside the allowed types")


def test_refuses_a_file_that_is_not_a_checkpoint(tmp_path):
    src = tmp_path / "junk.pt"
    src.write_bytes(b"not a zip file at all")
    with pytest.raises(CheckpointError, match="not a readable"):
        convert_checkpoint(src, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_cli_convert_official(tmp_path, capsys):
    out = tmp_path / "conv"
    assert cli_main(["convert", "official", "--checkpoint", str(CHECKPOINT), "--out", str(out)]) == 0
    assert (out / "model.safetensors").is_file() and (out / "config.json").is_file()
    ckpt = _release()
    ckpt["model_contract"]["ptv3_size"] = "huge"
    torch.save(ckpt, tmp_path / "bad.pt")
    assert (
        cli_main(["convert", "official", "--checkpoint", str(tmp_path / "bad.pt"), "--out", str(tmp_path / "x")]) == 2
    )
    assert "unknown size" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_namespace_and_set_are_the_only_extra_globals():
    assert set(ALLOWED_GLOBALS) == {argparse.Namespace, set}


def test_two_domain_checkpoint_keeps_each_domains_statistics(tmp_path):
    """A droid+behavior checkpoint: statistics rows per domain; 'droid' data use the droid row."""
    from fixture_data import clip_inputs, reference

    from pointworld.model.official.convert import load_converted

    ckpt = _release()
    ckpt["data_contract"]["domains"] = ["droid", "behavior"]
    for name in ("norm_stats_per_step_mean", "norm_stats_per_step_var", "robot_norm_mean", "robot_norm_var",
                 "scene_norm_mean", "scene_norm_var"):  # fmt: skip
        row = ckpt["model"][name]
        ckpt["model"][name] = torch.cat([row, row * 1.5 + (0.01 if name.endswith("mean") else 0.0)])
    torch.save(ckpt, tmp_path / "two.pt")
    model = load_converted(convert_checkpoint(tmp_path / "two.pt", tmp_path / "out"))
    assert model.cfg.domains == ("droid", "behavior") and model.real_domain == "droid"
    x = clip_inputs("unique_voxel")
    with torch.no_grad():
        droid = model(x)["pred_norm"]
        x.domain = "behavior"
        behavior = model(x)["pred_norm"]
    assert (droid - reference()["unique_voxel/out/pred_norm"]).abs().max() < 1e-4
    assert (behavior - droid).abs().max() > 1e-2
    x.domain = "libero"
    with pytest.raises(ValueError, match="domain"):
        model(x)
