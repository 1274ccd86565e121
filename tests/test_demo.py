"""`pointworld demo`: a new simulated scene, the shipped model's prediction, baselines, picture and JSON."""

from __future__ import annotations

import json

from pointworld.cli import main
from pointworld.demo import BASELINES, METRIC_KEYS, shipped_checkpoint
from pointworld.model.inference import WEIGHTS_FILE


def test_demo_writes_png_and_json(tmp_path, capsys):
    args = ["demo", "--out", str(tmp_path), "--json", "--max-scene-points", "1500",
            "--max-robot-points", "100"]  # fmt: skip
    assert main(args) == 0
    result = json.loads(capsys.readouterr().out)
    png = tmp_path / "demo.png"
    assert result["output"] == str(png)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    shipped = (shipped_checkpoint() / WEIGHTS_FILE).is_file()
    assert result["trained"] is shipped
    assert result["scene"]["seed"] == 7 and len(result["scene"]["cameras"]) == 3
    assert 0 < result["num_scene_points"] <= 1500 and result["num_robot_points"] <= 100
    assert result["horizon"] == 10
    blocks = {"model": result["model"], **result["baselines"]}
    assert set(result["baselines"]) == set(BASELINES)
    for name, block in blocks.items():
        assert set(METRIC_KEYS) <= set(block), name
        assert len(block["l2_moved_per_step"]) == 10
    zero = result["baselines"]["zero_motion"]
    # Nothing-moves is exact on static points and wrong by the true motion on moving ones.
    assert zero["l2_static"] < 0.01 < max(zero["l2_moved_per_step"])


def test_demo_rejects_missing_checkpoint(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path), "--checkpoint", str(tmp_path / "nothing")]) == 2
    assert "--checkpoint" in capsys.readouterr().err
