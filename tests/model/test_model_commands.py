"""`pointworld model info`: preset sizes against the paper's 411M and 1B models."""

from __future__ import annotations

import json

import pytest

from pointworld.cli import main
from pointworld.model.commands import model_info


@pytest.mark.parametrize("preset, target", [("base", 411e6), ("large", 1.0e9)])
def test_paper_presets_match_the_tables(preset, target):
    info = model_info(preset)
    assert abs(info["params"] - target) / target < 0.03
    assert info["grid_size"] == 0.015
    assert all(s["patch_size"] == 256 for s in info["stages"]["encoder"] + info["stages"]["decoder"])


def test_cpu_presets_are_small():
    assert 1e6 <= model_info("tiny")["params"] <= 3e6
    assert 10e6 <= model_info("small")["params"] <= 30e6


def test_info_command_prints_json(capsys):
    assert main(["model", "info", "--preset", "base", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["preset"] == "base" and len(out["stages"]["encoder"]) == 7 and len(out["stages"]["decoder"]) == 6
    assert [s["channels"] for s in out["stages"]["encoder"]] == [256, 256, 256, 384, 384, 512, 768]
    assert out["params"] == out["backbone_params"] + out["head_params"] + out["embedding_params"]
    # a 2D encoder adds the fusion layers on top of the raw-feature embedding
    assert model_info("base", "dinov3")["params"] > out["params"]
