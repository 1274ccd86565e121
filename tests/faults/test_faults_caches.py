"""Damaged caches: a feature-map cache entry is recomputed (and rewritten whole); a damaged expert-filter
cache stops `eval` with one line naming the file (the cache folder is the user's to delete)."""

from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pytest
import torch

from pointworld.cli import main
from pointworld.data.shards import ShardWriter
from pointworld.errors import CorruptFileError
from pointworld.model.encoders import FeatureCache, FeatureLevel, SceneEncoder, fill_scene_features
from pointworld.types import CameraIntrinsics, RGBDView
from tests.conftest import random_flow_clip, random_raw_clip
from tests.faults import damage

W, H = 32, 24


class CountingEncoder(SceneEncoder):
    """Two channels: each stride-4 token's (column, row); counts how often it really runs."""

    name = "coords"
    dim = 2
    levels = (FeatureLevel(4, 0.0),)
    runs = 0

    def feature_maps(self, rgb):
        CountingEncoder.runs += 1
        v, _, h, w = rgb.shape
        rows, cols = torch.meshgrid(torch.arange((h + 3) // 4), torch.arange((w + 3) // 4), indexing="ij")
        return [torch.stack([cols, rows]).float()[None].expand(v, -1, -1, -1)]


def _clip(rng):
    clip = random_flow_clip(rng, num_points=30, num_robot=5)
    src = np.stack([rng.uniform(-0.2, 0.2, 30), rng.uniform(-0.1, 0.1, 30), np.ones(30)], 1).astype(np.float32)
    intr = CameraIntrinsics(fx=25.0, fy=25.0, cx=(W - 1) / 2, cy=(H - 1) / 2, width=W, height=H)
    view = RGBDView(name="a", rgb=np.zeros((H, W, 3), np.uint8), depth=np.ones((H, W), np.float32),
                    intrinsics=intr, T_world_cam=np.eye(4))
    return dataclasses.replace(clip, scene=dataclasses.replace(clip.scene, source_points=src), views=(view,))


@pytest.mark.parametrize("hurt", [lambda p: damage.truncate(p, 0.5), lambda p: damage.flip_byte(p, -3),
                                  lambda p: damage.wrong_type(p, "json")], ids=["truncated", "flipped", "json"])
def test_damaged_feature_cache_entry_is_recomputed(tmp_path, rng, hurt):
    clip, enc, cache = _clip(rng), CountingEncoder(image_size=(W, H)), FeatureCache(tmp_path)
    first = fill_scene_features(clip, enc, cache).scene.features
    entry = tmp_path / "coords" / f"{clip.clip_id}.safetensors"
    intact = entry.read_bytes()
    hurt(entry)
    runs = CountingEncoder.runs
    again = fill_scene_features(clip, enc, cache).scene.features
    assert CountingEncoder.runs == runs + 1  # the damaged entry was not used
    np.testing.assert_array_equal(again, first)
    assert entry.read_bytes() == intact  # rewritten whole
    fill_scene_features(clip, enc, cache)
    assert CountingEncoder.runs == runs + 1  # and used from then on


@pytest.fixture
def filter_setup(tmp_path):
    """A shard folder and an expert-filter cache built for it (an 'expert' of random confidences)."""
    from pointworld.data.opening import open_shards
    from pointworld.eval.expert_filter import build_expert_filter

    rng = np.random.default_rng(2)
    with ShardWriter(tmp_path / "data", max_clips_per_shard=2) as writer:
        for i in range(2):
            writer.write(random_raw_clip(rng, f"clip{i}", frames=4, points=40, size=(8, 6)))
    clips = open_shards(str(tmp_path / "data"), train=False, seed=0, num_cameras=None, augment=False)

    def log_variance(batch):
        return [rng.normal(size=(c.horizon, c.scene.num_points)) for c in batch]

    build_expert_filter(log_variance, iter(clips), tmp_path / "cache", keep_quantile=0.8, voxel_size=0.015)
    return tmp_path


def test_intact_filter_cache_is_used(filter_setup, capsys):
    argv = ["eval", "--data", str(filter_setup / "data"), "--baselines", "zero_motion", "--json",
            "--filter-cache", str(filter_setup / "cache")]
    assert main(argv) == 0, capsys.readouterr().err


@pytest.mark.parametrize("target,hurt,words", [
    ("filter.json", lambda p: damage.truncate(p, 0.5), "not a valid filter cache JSON"),
    ("filter.json", lambda p: damage.wrong_type(p, "json"), "not a valid filter cache JSON"),
    ("clip0.npz", lambda p: damage.truncate(p, 0.5), "not a valid filter cache mask"),
    ("clip0.npz", lambda p: damage.wrong_type(p, "text"), "not a valid filter cache mask"),
], ids=["json-truncated", "json-list", "npz-truncated", "npz-text"])
def test_damaged_filter_cache_fails_eval_in_one_line(filter_setup, capsys, target, hurt, words):
    hurt(filter_setup / "cache" / target)
    before = damage.snapshot(filter_setup)
    argv = ["eval", "--data", str(filter_setup / "data"), "--baselines", "zero_motion",
            "--filter-cache", str(filter_setup / "cache")]
    assert main(argv) == 1
    damage.assert_one_line_error(capsys.readouterr().err, "eval", filter_setup / "cache" / target, words)
    assert damage.snapshot(filter_setup) == before


def test_filter_cache_of_another_format_is_named(filter_setup, tmp_path):
    from pointworld.eval.expert_filter import ExpertFilter

    shutil.copy(filter_setup / "data" / "manifest.json", filter_setup / "cache" / "filter.json")
    with pytest.raises(CorruptFileError, match="filter.json: unknown filter cache format"):
        ExpertFilter(filter_setup / "cache")
