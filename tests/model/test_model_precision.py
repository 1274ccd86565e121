"""Precision plumbing: CPU bf16 detection, autocast contexts, WorldModel bf16 close to fp32, candidate packing."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from tests.conftest import random_flow_clip

from pointworld.config import ModelConfig
from pointworld.data.collate import collate_clips
from pointworld.model.inference import WorldModel, pack_candidates
from pointworld.model.pointworld import PointWorldModel
from pointworld.model.precision import autocast, bf16_support, cpu_flags, resolve_precision
from pointworld.types import FlowClip

HAS_BF16 = bf16_support("cpu")[0]


def small_model() -> PointWorldModel:
    torch.manual_seed(0)
    cfg = ModelConfig(enc_depths=(1, 1), enc_channels=(16, 32), enc_heads=(2, 4), enc_strides=(1, 2),
                      enc_patch_size=(64, 64), dec_depths=(1,), dec_channels=(16,), dec_heads=(2,),
                      dec_patch_size=(64,), drop_path=0.0, horizon=3)  # fmt: skip
    return PointWorldModel(cfg).eval()


def test_cpu_flags_are_read_from_a_cpuinfo_file(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nflags\t\t: fpu sse avx512f amx_bf16 amx_tile\n\nprocessor\t: 1\nflags\t: fpu\n")
    assert cpu_flags(str(info)) == {"fpu", "sse", "avx512f", "amx_bf16", "amx_tile"}
    assert cpu_flags(str(tmp_path / "absent")) == frozenset()


def test_bf16_support_names_the_missing_flags_and_explicit_bf16_is_refused():
    ok, why = bf16_support("cpu", flags=frozenset({"avx512f"}))
    assert not ok and "amx_bf16" in why and "avx512_bf16" in why
    assert bf16_support("cpu", flags=frozenset({"avx512_bf16"}))[0]
    with pytest.raises(ValueError, match="precision: expected one of"):
        resolve_precision("fp16")
    assert resolve_precision("fp32") == "fp32"
    assert resolve_precision("auto") == ("bf16" if HAS_BF16 else "fp32")
    if not HAS_BF16:
        with pytest.raises(ValueError, match="neither amx_bf16 nor avx512_bf16"):
            resolve_precision("bf16")


def test_autocast_context_runs_linear_layers_in_bf16_only_when_asked():
    lin = torch.nn.Linear(4, 4)
    x = torch.randn(2, 4)
    with autocast("fp32"):
        assert lin(x).dtype == torch.float32
    with autocast("bf16"):
        assert lin(x).dtype == torch.bfloat16
    with pytest.raises(ValueError, match="resolve 'auto' first"):
        autocast("auto")


def test_pack_candidates_equals_collate_clips(rng):
    clip = random_flow_clip(rng, num_points=50, num_robot=7, horizon=3)
    flows = [dataclasses.replace(clip.robot, positions=clip.robot.positions + np.float32(0.01 * k)) for k in range(3)]
    packed = pack_candidates(clip.scene, flows)
    ref = collate_clips([FlowClip(scene=clip.scene, robot=f, domain="real") for f in flows])
    for name in (
        "scene_points",
        "scene_colors",
        "scene_normals",
        "scene_depth_valid",
        "scene_offsets",
        "robot_positions",
        "robot_normals",
        "robot_openness",
        "robot_offsets",
        "gripper_openness",
        "is_sim",
    ):
        torch.testing.assert_close(getattr(packed, name), getattr(ref, name), rtol=0, atol=0, msg=name)


@pytest.fixture
def bf16_anywhere(monkeypatch):
    """bf16 also where the CPU only emulates it (slower, the same rounding): the bf16 code paths are tested on every
    machine, CI's too, not only on one with AMX / AVX-512 BF16."""
    import pointworld.model.precision as precision

    if not HAS_BF16:
        monkeypatch.setattr(precision, "bf16_support", lambda *a, **k: (True, "emulated for the test"))


def test_world_model_bf16_predictions_are_float32_and_close_to_fp32(rng, bf16_anywhere):
    m = small_model()
    clip = random_flow_clip(rng, num_points=300, num_robot=20, horizon=3)
    batch = collate_clips([clip])
    m.fit_normalization([batch])
    p32, v32 = WorldModel(m, device="cpu", precision="fp32").predict_batch(batch)
    p16, v16 = WorldModel(m, device="cpu", precision="bf16").predict_batch(batch)
    assert p16.dtype == v16.dtype == torch.float32
    diff = (p16 - p32).norm(dim=-1)
    assert 0 < float(diff.max())  # bf16 really ran
    assert float(diff.mean()) < 1e-3  # within 1 mm on average (the bar), displacements are ~cm here
    torch.testing.assert_close(v16, v32, rtol=0.05, atol=0.05)


def test_bf16_training_step_gives_float32_gradients_close_to_fp32(rng):
    m = small_model().train()
    batch = collate_clips([random_flow_clip(rng, num_points=300, num_robot=20, horizon=3)])
    grads = {}
    for precision in ("fp32", "bf16"):
        m.zero_grad(set_to_none=True)
        torch.manual_seed(0)  # same order shuffling in both
        with autocast(precision):
            positions, log_var = m(batch)
        assert positions.dtype == log_var.dtype == torch.float32
        (positions.square().mean() + log_var.square().mean()).backward()
        grads[precision] = torch.cat([p.grad.flatten() for p in m.parameters() if p.grad is not None])
    assert grads["bf16"].dtype == torch.float32
    rel = float((grads["bf16"] - grads["fp32"]).norm() / grads["fp32"].norm())
    assert 0 < rel < 0.05
