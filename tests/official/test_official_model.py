"""The converted fixture checkpoint reproduces the official model stage by stage (tests/fixtures/official).

Tolerances: the fixture README expects about 1e-4 (normalised) and 1e-5 m for the unique-voxel clip after
13 conv + attention blocks; the port matches the shard clips (shared voxels) to the same bound because it
feeds the stored point order and reproduces spconv's duplicate-voxel pairs and the stable tie order.
Everything before the backbone is the same arithmetic as the release and must agree to fp32 rounding.
"""

from __future__ import annotations

import math

import pytest
import torch
from fixture_data import CHECKPOINT, clip_inputs, reference

from pointworld.model.official.convert import convert_checkpoint, load_converted

# before the backbone: identical operations, but fp32 sums in another order: the CPU's BLAS kernels differ by
# machine (0 on the machine that made the fixture, up to 9.7e-6 on an AMD EPYC with AVX-512 and no AMX)
EXACT = 3e-5
DEEP = 1e-4  # after the backbone (pred_norm, log_var, every PTv3 level)
METRES = 1e-5  # predicted positions


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    out = convert_checkpoint(CHECKPOINT, tmp_path_factory.mktemp("converted"))
    return load_converted(out)


@pytest.fixture(scope="module")
def runs(model):
    results = {}
    for clip in ("unique_voxel", "clip0", "clip1"):
        capture = {}
        with torch.no_grad():
            out = model(clip_inputs(clip), capture)
        results[clip] = (out, capture)
    return results


def _close(name: str, got: torch.Tensor, want: torch.Tensor, tol: float) -> None:
    got = got.float().reshape(want.shape) if got.numel() == want.numel() else got.float()
    assert tuple(got.shape) == tuple(want.shape), f"{name}: shape {tuple(got.shape)} vs {tuple(want.shape)}"
    err = (got - want.float()).abs().max().item()
    assert err <= tol, f"{name}: max |diff| {err:.3e} > {tol:.0e}"


PRE_BACKBONE = ("scene_features_norm", "dino_patch_tokens", "dino_aggregated", "dino_point_has_feature",
                "scene_encoder2d_out", "scene_feat0", "robot_features_norm", "robot_feat", "ptv3_in_coord")  # fmt: skip


@pytest.mark.parametrize("clip", ["unique_voxel", "clip0", "clip1"])
def test_stages_before_backbone_match(runs, clip):
    ref = reference()
    _, cap = runs[clip]
    checked = 0
    for name in PRE_BACKBONE:
        key = f"{clip}/mid/{name}"
        if key in ref:
            _close(key, cap[name], ref[key], EXACT)
            checked += 1
    assert checked >= 2


def test_every_backbone_level_of_unique_voxel_matches(runs):
    ref = reference()
    _, cap = runs["unique_voxel"]
    _close("embedding", cap["ptv3_embedding_out"], ref["unique_voxel/mid/ptv3_embedding_out"], EXACT)
    for s in range(5):
        level = cap[f"ptv3_enc{s}_level"]
        p = f"unique_voxel/mid/ptv3_enc{s}"
        assert torch.equal(level.grid, ref[p + "_grid_coord"].long()), f"enc{s} grid coordinates"
        assert torch.equal(level.order, ref[p + "_serialized_order"].long()), f"enc{s} serialization orders"
        if s:
            assert torch.equal(level.parent, ref[p + "_pooling_inverse"].long()), f"enc{s} pooling clusters"
        _close(f"enc{s}_out", cap[f"ptv3_enc{s}_out"], ref[p + "_out"], DEEP)
    for s in (3, 2, 1):
        _close(f"dec{s}_out", cap[f"ptv3_dec{s}_out"], ref[f"unique_voxel/mid/ptv3_dec{s}_out"], DEEP)
    _close("ptv3_out", cap["ptv3_out"], ref["unique_voxel/mid/ptv3_out"], DEEP)


def test_shared_voxel_level_matches_spconv(runs):
    """clip0's first level has 3094 of 5635 points in shared voxels: spconv's pairs, not a mean, give this."""
    ref = reference()
    _, cap = runs["clip0"]
    level = cap["ptv3_enc0_level"]
    assert level.neighbours().num_voxels < level.num_points  # the case this test is about
    assert torch.equal(level.order, ref["clip0/mid/ptv3_enc0_serialized_order"].long())
    _close("enc0_out", cap["ptv3_enc0_out"], ref["clip0/mid/ptv3_enc0_out"], DEEP)


@pytest.mark.parametrize("clip", ["unique_voxel", "clip0", "clip1"])
def test_outputs_match(runs, clip):
    ref = reference()
    out, cap = runs[clip]
    _close("head_in", cap["head_in"], ref[f"{clip}/mid/head_in"], DEEP)
    _close("pred_norm", out["pred_norm"], ref[f"{clip}/out/pred_norm"], DEEP)
    _close("log_var", out["log_var"], ref[f"{clip}/out/log_var"], DEEP)
    _close("scene_flows", out["scene_flows"], ref[f"{clip}/out/pred_scene_flows"], METRES)
    # Frame 0 is not predicted, yet its position moves by the (non-zero) step-0 statistics mean.
    assert torch.equal(out["pred_norm"][0], torch.zeros_like(out["pred_norm"][0]))


def test_scrambled_weights_break_the_match(model):
    """Guard against a comparison that cannot fail: one perturbed head weight moves the outputs."""
    x = clip_inputs("unique_voxel")
    state = {k: v.clone() for k, v in model.state_dict().items()}
    try:
        with torch.no_grad():
            model.disp_out.weight.mul_(1.01)
            out = model(x)
        err = (out["pred_norm"] - reference()["unique_voxel/out/pred_norm"]).abs().max().item()
        assert err > 10 * DEEP
    finally:
        model.load_state_dict(state)


def test_input_validation_names_the_field(model):
    x = clip_inputs("unique_voxel")
    x.robot_features = x.robot_features[..., :15]
    with pytest.raises(ValueError, match="robot_features"):
        model(x)


def test_confidence_follows_the_release_formula():
    from pointworld.model.official.model import confidence

    log_var = torch.tensor([-20.0, 0.0, math.log(50.0), 10.0])
    expected = torch.tensor([1.0, 1 - (1 - 1e-6) / (1e2 - 1e-6), 1 - (50 - 1e-6) / (1e2 - 1e-6), 0.0])
    torch.testing.assert_close(confidence(log_var), expected, rtol=0, atol=1e-6)


def test_bf16_vit_stays_within_the_release_default_settings_spread(model):
    """The release's own default eval settings move pred_norm by up to 3.4e-3 (fixture tolerances.json)."""
    model.vit_dtype = torch.bfloat16
    try:
        with torch.no_grad():
            out = model(clip_inputs("unique_voxel"))
    finally:
        model.vit_dtype = None
    err = (out["pred_norm"] - reference()["unique_voxel/out/pred_norm"]).abs().max().item()
    assert 10 * DEEP < err < 1e-2


def test_batch_of_two_clips_matches_the_release_batch(model):
    """The release's collated B=2 batch: one grid origin for both clips, so not the B=1 result."""
    ref = reference()
    with torch.no_grad():
        outs = model.forward_batch([clip_inputs("clip0"), clip_inputs("clip1")])
    for b, clip in enumerate(("clip0", "clip1")):
        n = outs[b]["pred_norm"].shape[1]
        _close(f"batch2 pred_norm {clip}", outs[b]["pred_norm"], ref["batch2/pred_norm"][b, :, :n], DEEP)
        _close(f"batch2 log_var {clip}", outs[b]["log_var"], ref["batch2/log_var"][b, :, :n], DEEP)
        assert not bool(ref["batch2/scene_exists"][b, n:].any())  # the rest is the release's padding
        assert (outs[b]["pred_norm"] - ref[f"{clip}/out/pred_norm"]).abs().max() > 0.1
