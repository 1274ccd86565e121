"""The scaling study's helper scripts (recipes/subset_shards.py, recipes/scaling_fit.py) on synthetic inputs."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest
from tests.conftest import random_raw_clip

from pointworld.data.shards import ShardWriter, list_clip_ids, read_shards

RECIPES = Path(__file__).resolve().parents[2] / "recipes"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"recipe_{name}", RECIPES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


subset = _load("subset_shards")
fit = _load("scaling_fit")


def _folder(path: Path, prefix: str, n: int, seed: int) -> Path:
    rng = np.random.default_rng(seed)
    with ShardWriter(path, prefix="sim", max_clips_per_shard=3) as writer:
        for i in range(n):
            writer.write(random_raw_clip(rng, f"{prefix}-{i:03d}", points=11))
    return path


@pytest.fixture(scope="module")
def pool(tmp_path_factory):
    root = tmp_path_factory.mktemp("pool")
    return [str(_folder(root / "a", "a", 4, 0)), str(_folder(root / "b", "b", 5, 1))]


def test_subsets_of_a_two_folder_pool_nest_and_keep_the_clips(pool, tmp_path):
    pool_ids = list_clip_ids(pool[0]) + list_clip_ids(pool[1])
    originals = {c.clip_id: c for src in pool for c in read_shards(src)}
    for n in (2, 4, 7, 9):  # inside the first folder, at its end, across both, the whole pool
        assert subset.main([*pool, str(tmp_path / f"s{n}"), str(n)]) == 0
        ids = list_clip_ids(tmp_path / f"s{n}")
        assert ids == pool_ids[:n]
        for clip in read_shards(tmp_path / f"s{n}"):  # compact re-encoding is lossless
            want = originals[clip.clip_id]
            np.testing.assert_array_equal(clip.cameras[0].flows, want.cameras[0].flows)
            np.testing.assert_array_equal(clip.cameras[-1].visibility, want.cameras[-1].visibility)
    manifest = json.loads((tmp_path / "s7" / "manifest.json").read_text())
    assert manifest["stats"]["subset_of"] == pool and manifest["stats"]["source_clips"] == [4, 5]


def test_subset_resumes_a_prefix_and_refuses_a_foreign_folder(pool, tmp_path):
    dst = str(tmp_path / "s")
    subset.main([*pool, dst, "3"])
    subset.main([*pool, dst, "6"])  # grows: keeps the first 3
    assert list_clip_ids(dst) == (list_clip_ids(pool[0]) + list_clip_ids(pool[1]))[:6]
    with pytest.raises(ValueError, match="outside the first 4"):  # clips 4-5 of the pool are not in a 4-subset
        subset.main([*pool, dst, "4"])
    with pytest.raises(ValueError, match="outside the first"):  # another pool order
        subset.main([pool[1], pool[0], dst, "6"])


def test_subset_bad_input_is_named(pool, tmp_path):
    with pytest.raises(ValueError, match="holds 9 clips, fewer than 10"):
        subset.main([*pool, str(tmp_path / "x"), "10"])
    with pytest.raises(ValueError, match="in both"):
        subset.main([pool[0], pool[0], str(tmp_path / "y"), "2"])
    with pytest.raises(SystemExit):
        subset.main([pool[0], str(tmp_path / "z"), "0"])


def test_log_linear_fit_recovers_slope_intercept_and_r2():
    x = np.array([32.0, 64, 128, 512])
    y = 0.04 - 0.003 * np.log10(x)
    out = fit.log_linear_fit(x, y)
    assert out["slope"] == pytest.approx(-0.003) and out["intercept"] == pytest.approx(0.04)
    assert out["r2"] == pytest.approx(1.0) and out["slope_per_doubling"] == pytest.approx(-0.003 * np.log10(2))
    noisy = fit.log_linear_fit(x, y + np.array([1e-3, -1e-3, 1e-3, -1e-3]))
    assert 0 < noisy["r2"] < 1
    with pytest.raises(ValueError, match="positive"):
        fit.log_linear_fit([0.0, 1.0], [1.0, 2.0])
    with pytest.raises(ValueError, match="two different values"):
        fit.log_linear_fit([5.0, 5.0], [1.0, 2.0])


def test_slope_interval_is_paired_over_clips():
    x = np.array([32.0, 64, 128, 512])
    rng = np.random.default_rng(0)
    clip_level = rng.uniform(0.01, 0.06, size=40)  # hard and easy clips, shared by every point
    exact = clip_level[None, :] - 0.002 * np.log10(x)[:, None]  # (points, clips): every clip gains the same
    out = fit.slope_interval(exact, x)
    assert out["ci"][0] == pytest.approx(-0.002) and out["ci"][1] == pytest.approx(-0.002)
    assert out["share_negative"] == 1.0 and out["num_clips"] == 40
    exact[:, 3] = np.nan  # a clip without moving points is left out of every point
    assert fit.slope_interval(exact, x)["num_clips"] == 39
    noisy = exact + rng.normal(0, 0.004, size=exact.shape)
    wide = fit.slope_interval(noisy, x)
    assert wide["ci"][0] < -0.002 < wide["ci"][1] and 0.5 < wide["share_negative"] <= 1.0


def _fake_point(work: Path, name: str, l2_moved: float, steps: int) -> None:
    (work / name).mkdir(parents=True)
    (work / name / "config.json").write_text(json.dumps({"train_config": {"batch_size": 2, "lr": 5e-4}}))
    (work / f"{name}.train.json").write_text(json.dumps({"steps": steps, "elapsed_s": 10.0}))
    (work / f"{name}.time.jsonl").write_text('{"user_s": 3, "sys_s": 1, "wall_s": 9}\n'
                                             '{"user_s": 2, "sys_s": 0, "wall_s": 1}\n')
    (work / f"{name}.eval.json").write_text(json.dumps({
        "l2_moved": l2_moved, "l2_static": 0.001, "num_clips": 3, "l2_moved_per_step": [0.002] + [0.03] * 9,
        "l2_moved_per_clip": [l2_moved - 0.001, None, l2_moved + 0.001], "clip_ids": ["c0", "c1", "c2"],
        "l2_moved_vs_zero_motion": {"ratio": l2_moved / 0.04, "ci": [0.5, 0.9]},
        "baselines": {"zero_motion": {"l2_moved": 0.04}}}))  # fmt: skip


def test_fit_main_reads_points_and_budgets_and_refuses_mixed_budgets(tmp_path, capsys):
    sizes = [32, 64, 128, 512]
    for n in sizes:
        _fake_point(tmp_path, f"nano_{n}", 0.03 - 0.002 * np.log10(n), 600)
    for preset, v in (("micro", 0.024), ("tiny", 0.023)):
        _fake_point(tmp_path, f"{preset}_512", v, 600)
    args = ["--work", str(tmp_path), "--sizes", *map(str, sizes), "--presets", "nano", "micro", "tiny",
            "--data-preset", "nano", "--model-clips", "512", "--steps", "600"]
    assert fit.main([*args, "--png", str(tmp_path / "s.png")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["data"]["fit"]["slope"] == pytest.approx(-0.002) and out["data"]["fit"]["r2"] == pytest.approx(1.0)
    assert out["model"]["points"][0]["x"] < out["model"]["points"][1]["x"] < out["model"]["points"][2]["x"]
    assert out["model"]["fit"]["slope"] < 0
    assert out["data"]["fit"]["slope_bootstrap"]["ci"] == pytest.approx([-0.002, -0.002])
    first, last = out["data"]["points"][0]["l2_moved"], out["data"]["points"][-1]["l2_moved"]
    assert out["data"]["last_vs_first"]["ratio"] == pytest.approx(last / first)
    assert out["data"]["points"][0]["budget"] == {"steps": 600, "batch_size": 2, "lr": 5e-4, "trainer_s": 10.0,
                                                  "wall_s": 10, "cpu_s": 6}  # fmt: skip
    assert (tmp_path / "s.png").stat().st_size > 0
    assert fit.main([*args, "--markdown"]) == 0
    table = capsys.readouterr().out
    assert "| data | nano |" in table and "R^2 1.000" in table
    data_only = ["--work", str(tmp_path), "--sizes", *map(str, sizes), "--data-preset", "nano", "--model-clips", "512",
                 "--steps", "600"]  # fmt: skip
    assert fit.main([*data_only, "--png", str(tmp_path / "d.png")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["model"] is None and out["data"]["fit"]["slope"] == pytest.approx(-0.002)
    with pytest.raises(SystemExit):  # neither axis
        fit.main(["--work", str(tmp_path), "--data-preset", "nano", "--model-clips", "512", "--steps", "600"])
    (tmp_path / "nano_64.train.json").write_text(json.dumps({"steps": 900, "elapsed_s": 10.0}))
    with pytest.raises(ValueError, match="nano_64 trained 900 steps, not 600"):
        fit.main(args)
    (tmp_path / "nano_64.train.json").write_text(json.dumps({"steps": 600, "elapsed_s": 10.0}))
    other = json.loads((tmp_path / "tiny_512.eval.json").read_text())
    (tmp_path / "tiny_512.eval.json").write_text(json.dumps(dict(other, clip_ids=["c0", "c1", "c9"])))
    with pytest.raises(ValueError, match="different clips"):
        fit.main(args)
