"""`pointworld demo --out DIR --json` writes its picture and reports its numbers."""

from __future__ import annotations

import json

from pointworld.cli import main


def test_demo_writes_png_and_json(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    png = tmp_path / "demo.png"
    assert result["output"] == str(png)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert result["num_robot_points"] == 500 and result["frames"] == 11
    assert result["num_scene_points"] > 10_000
    assert 0.005 < result["robot_pixel_fraction"] < 0.3
