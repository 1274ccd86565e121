"""Expert-confidence filtering: quantile cut, world-voxel caching, reuse, filtered metrics."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pointworld.config import EvalConfig
from pointworld.eval.expert_filter import ExpertFilter, build_expert_filter, confidence_from_log_variance
from pointworld.eval.runner import evaluate_models
from pointworld.model.baselines import ZeroMotion
from tests.conftest import random_flow_clip


def _grid_clip(rng, clip_id, offset):
    """25 points 5 cm apart (one per 1.5 cm voxel) plus a twin 3 mm beside point 0 (same voxel)."""
    clip = random_flow_clip(rng, num_points=26, horizon=2, domain="real")
    g = np.stack(np.meshgrid(np.arange(5), np.arange(5), [0], indexing="ij"), -1).reshape(-1, 3) * 0.05 + 0.0075
    world = np.concatenate([g, g[:1] + [0.003, 0, 0]]).astype(np.float32)
    scene = dataclasses.replace(clip.scene, points=world - offset, source_points=world)
    return dataclasses.replace(clip, scene=scene, clip_id=clip_id,
                               future_positions=clip.future_positions - clip.scene.points + scene.points)


def test_filter_cuts_quantile_caches_and_reuses(rng, tmp_path):
    clips = [_grid_clip(rng, f"c{i}", offset=np.float32(i)) for i in range(2)]
    # Expert log-variances: distinct per point-step, largest on the first 5 points at step 1 of clip c0.
    values = {c.clip_id: rng.uniform(-3, 0, size=(2, 26)) for c in clips}
    values["c0"][1, :5] = 5.0
    values["c0"][1, 25] = -5.0  # the twin is confident, but shares point 0's voxel

    def predict(batch_clips):
        return [values[c.clip_id] for c in batch_clips]

    flt = build_expert_filter(predict, iter(clips), tmp_path / "cache", keep_quantile=0.8, batch_size=1)
    assert sorted(p.name for p in (tmp_path / "cache").iterdir()) == ["c0.npz", "c1.npz", "filter.json"]
    all_conf = np.concatenate([confidence_from_log_variance(values[c.clip_id]).ravel() for c in clips])
    assert flt.meta["threshold"] == pytest.approx(np.quantile(all_conf, 0.2))
    masks = {c.clip_id: flt.mask(c) for c in clips}
    low = {k: confidence_from_log_variance(values[k]) < flt.meta["threshold"] for k in values}
    expected0 = ~low["c0"]
    shared = low["c0"][:, 0] | low["c0"][:, 25]  # point 0 and its twin share a voxel: dropped together
    expected0[:, 0] = expected0[:, 25] = ~shared
    assert not expected0[1, 25]  # the confident twin falls with point 0 at step 1
    np.testing.assert_array_equal(masks["c0"], expected0)
    np.testing.assert_array_equal(masks["c1"], ~low["c1"])
    assert not masks["c0"][1, :5].any()
    # A fresh filter from the cache alone gives the same masks (reuse across models and runs).
    again = ExpertFilter(tmp_path / "cache")
    for c in clips:
        np.testing.assert_array_equal(again.mask(c), masks[c.clip_id])
    with pytest.raises(ValueError, match="no cached mask"):
        again.mask(dataclasses.replace(clips[0], clip_id="other"))

    # Filtered metrics drop exactly the low-confidence point-steps.
    res = evaluate_models({"zero": ZeroMotion()}, iter(clips), EvalConfig(), expert_filter=again)["zero"]
    per_clip = []
    for c in clips:
        valid = c.visibility & c.scene.depth_valid[None] & masks[c.clip_id]
        err = np.linalg.norm(c.future_positions - c.scene.points[None], axis=-1)
        per_clip.append(np.mean([err[t][valid[t]].mean() for t in range(2)]))
    assert res["filtered"]["l2"] == pytest.approx(np.mean(per_clip), rel=1e-6)
    assert res["filtered"]["l2"] != pytest.approx(res["l2"], rel=1e-9)


def test_filter_cache_must_exist(tmp_path):
    with pytest.raises(FileNotFoundError):
        ExpertFilter(tmp_path)
