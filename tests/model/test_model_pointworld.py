"""PointWorldModel: equivariance, packing, gradients, small clips, input validation, normalisation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from tests.conftest import random_flow_clip

from pointworld.config import MODEL_PRESETS, ModelConfig
from pointworld.data.collate import collate_clips
from pointworld.data.features import scene_features
from pointworld.model.pointworld import PointWorldModel


def fast_config(**kw) -> ModelConfig:
    """Two stages, narrow, patch 64: every code path of the backbone at test speed."""
    base = dict(enc_depths=(2, 1), enc_channels=(16, 32), enc_heads=(2, 4), enc_strides=(1, 2),
                enc_patch_size=(64, 64), dec_depths=(1,), dec_channels=(16,), dec_heads=(2,),
                dec_patch_size=(64,), drop_path=0.0)  # fmt: skip
    base.update(kw)
    return ModelConfig(**base)


def model(cfg: ModelConfig | None = None, seed: int = 0) -> PointWorldModel:
    torch.manual_seed(seed)
    return PointWorldModel(cfg or fast_config()).eval()


def permuted(clip, rng):
    p = rng.permutation(clip.scene.num_points)
    q = rng.permutation(clip.robot.num_points)
    s, r = clip.scene, clip.robot
    scene = dataclasses.replace(s, points=s.points[p], colors=s.colors[p], normals=s.normals[p],
                                depth_valid=s.depth_valid[p])  # fmt: skip
    robot = dataclasses.replace(
        r, positions=r.positions[:, q], normals=r.normals[:, q], gripper_index=r.gripper_index[q]
    )
    return dataclasses.replace(clip, scene=scene, robot=robot, future_positions=clip.future_positions[:, p],
                               visibility=clip.visibility[:, p]), p  # fmt: skip


@pytest.mark.parametrize("preset", ["fast", "tiny"])
def test_permuting_points_permutes_outputs(rng, preset):
    m = model(MODEL_PRESETS["tiny"] if preset == "tiny" else None)
    clip = random_flow_clip(rng, num_points=400, num_robot=30)
    clip2, p = permuted(clip, rng)
    with torch.no_grad():
        pos, var = m(collate_clips([clip]))
        pos2, var2 = m(collate_clips([clip2]))
    torch.testing.assert_close(pos[:, p], pos2, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(var[:, p], var2, rtol=1e-4, atol=1e-5)


def test_packed_batch_equals_each_clip_alone(rng):
    m = model()
    clips = [random_flow_clip(rng, num_points=n, num_robot=r) for n, r in [(150, 20), (5, 3), (300, 40)]]
    with torch.no_grad():
        pos, var = m(collate_clips(clips))
        start = 0
        for c in clips:
            p1, v1 = m(collate_clips([c]))
            n = c.scene.num_points
            torch.testing.assert_close(pos[:, start : start + n], p1, rtol=1e-4, atol=1e-5)
            torch.testing.assert_close(var[:, start : start + n], v1, rtol=1e-4, atol=1e-5)
            start += n


def test_outputs_depend_on_the_robot_motion_and_start_at_x0(rng):
    m = model()
    clip = random_flow_clip(rng, num_points=200, num_robot=20)
    moved = dataclasses.replace(clip, robot=dataclasses.replace(clip.robot, positions=clip.robot.positions + 0.05))
    with torch.no_grad():
        pos, var = m(collate_clips([clip]))
        pos2, _ = m(collate_clips([moved]))
    assert pos.shape == (10, 200, 3) and var.shape == (10, 200)
    assert (pos - pos2).abs().max() > 1e-3
    # zero displacement scale -> exactly the input positions: outputs are x0 + displacement
    m.displacement_scale.fill_(0.0)
    with torch.no_grad():
        pos0, _ = m(collate_clips([clip]))
    torch.testing.assert_close(pos0, torch.from_numpy(clip.scene.points)[None].expand(10, -1, -1))


def test_every_parameter_gets_a_gradient(rng):
    m = model(fast_config(drop_path=0.2)).train()
    pos, var = m(collate_clips([random_flow_clip(rng, num_points=300, num_robot=20) for _ in range(2)]))
    (pos.square().mean() + var.mean()).backward()
    missing = [name for name, p in m.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing
    zero = [name for name, p in m.named_parameters() if p.grad.abs().max() == 0]
    assert not zero


def test_clip_smaller_than_one_patch_is_exact(rng):
    clip = random_flow_clip(rng, num_points=4, num_robot=2)  # 4 + 11 * 2 = 26 points, far below a patch
    small = model(fast_config(), seed=5)
    big = model(fast_config(enc_patch_size=(1024, 1024), dec_patch_size=(1024,)), seed=5)
    with torch.no_grad():
        p1, v1 = small(collate_clips([clip]))
        p2, v2 = big(collate_clips([clip]))
    assert torch.isfinite(p1).all() and torch.isfinite(v1).all()
    torch.testing.assert_close(p1, p2)  # padding to 64 or to 1024 changes nothing
    torch.testing.assert_close(v1, v2)


def test_bad_inputs_raise_clear_errors(rng):
    m = model()
    batch = collate_clips([random_flow_clip(rng, num_points=50, num_robot=5)])
    nan = dataclasses.replace(batch, scene_points=batch.scene_points.clone())
    nan.scene_points[3, 1] = float("nan")
    with pytest.raises(ValueError, match="scene_points: contains NaN"):
        m(nan)
    empty = dataclasses.replace(batch, scene_points=batch.scene_points[:0], scene_colors=batch.scene_colors[:0],
                                scene_normals=batch.scene_normals[:0], scene_depth_valid=batch.scene_depth_valid[:0],
                                scene_offsets=torch.tensor([0, 0]))  # fmt: skip
    with pytest.raises(ValueError, match="no scene points"):
        m(empty)
    two = collate_clips([random_flow_clip(rng, num_points=50, num_robot=5) for _ in range(2)])
    one_empty = dataclasses.replace(two, scene_offsets=torch.tensor([0, 0, two.scene_points.shape[0]]))
    with pytest.raises(ValueError, match=r"clips \[0\] have no scene points"):
        m(one_empty)
    short = collate_clips([random_flow_clip(rng, num_points=50, num_robot=5, horizon=5)])
    with pytest.raises(ValueError, match="robot_positions: expected T = horizon \\+ 1 = 11 robot steps, got 6"):
        m(short)
    for name in ("gripper_openness", "robot_openness"):
        inf = dataclasses.replace(batch, **{name: getattr(batch, name).clone()})
        getattr(inf, name)[0, 0] = float("inf")
        with pytest.raises(ValueError, match=f"{name}: contains NaN or inf"):
            m(inf)
    bad_normals = dataclasses.replace(batch, robot_normals=batch.robot_normals[:5])
    with pytest.raises(ValueError, match="robot_normals"):
        m(bad_normals)
    with pytest.raises(ValueError, match="scene_features"):
        model(fast_config(encoder="efficientnet_lite0"))(batch)
    with pytest.raises(ValueError, match="encoder"):
        PointWorldModel(fast_config(encoder="resnet"))
    with pytest.raises(ValueError, match="enc_heads"):
        PointWorldModel(fast_config(enc_heads=(2,)))


def test_fit_normalization_standardises_inputs(rng):
    m = model()
    batches = [collate_clips([random_flow_clip(rng, num_points=120, num_robot=10) for _ in range(2)]) for _ in range(3)]
    counts = m.fit_normalization(batches)
    assert counts["scene_points"] == 720
    feats = torch.cat([scene_features(b) for b in batches])
    z = (feats - m.scene_mean) / m.scene_std
    varying = feats.std(0) > 1e-6
    torch.testing.assert_close(z.mean(0), torch.zeros_like(z.mean(0)), atol=1e-4, rtol=0)
    torch.testing.assert_close(z.std(0, unbiased=False)[varying], torch.ones(int(varying.sum())), atol=1e-3, rtol=0)
    d = torch.cat([(b.future_positions - b.scene_points[None])[b.visibility] for b in batches])
    assert m.displacement_scale.item() == pytest.approx(d.square().mean().sqrt().item(), rel=1e-4)
    with pytest.raises(ValueError, match="no batches"):
        m.fit_normalization([])


def test_model_trains_on_one_clip(rng):
    torch.manual_seed(0)
    m = PointWorldModel(fast_config()).train()
    clip = random_flow_clip(rng, num_points=60, num_robot=6)
    # a learnable target: points left of the gripper's path slide along x, 1 cm per step, the rest stay
    steps = np.arange(1, 11, dtype=np.float32)[:, None, None] * np.array([0.01, 0, 0], np.float32)
    moving = (clip.scene.points[:, 1] > 0)[None, :, None]
    clip = dataclasses.replace(clip, future_positions=clip.scene.points[None] + steps * moving)
    batch = collate_clips([clip])
    m.fit_normalization([batch])
    opt = torch.optim.AdamW(m.parameters(), lr=3e-3)
    losses = []
    for _ in range(20):
        pos, _ = m(batch)
        loss = (pos - batch.future_positions).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.3 * losses[0]


def test_model_with_2d_features_uses_them(rng):
    m = model(fast_config(encoder="efficientnet_lite0"))
    clip = random_flow_clip(rng, num_points=80, num_robot=8)
    feats = rng.normal(size=(80, 496)).astype(np.float32)
    c1 = dataclasses.replace(clip, scene=dataclasses.replace(clip.scene, features=feats))
    c2 = dataclasses.replace(clip, scene=dataclasses.replace(clip.scene, features=feats * 0.5 + 1))
    with torch.no_grad():
        p1, _ = m(collate_clips([c1]))
        p2, _ = m(collate_clips([c2]))
    assert (p1 - p2).abs().max() > 1e-4
    batch = collate_clips([c1])  # SceneState refuses NaN features; a hand-made batch must be caught too
    batch.scene_features[7, 3] = float("nan")
    with pytest.raises(ValueError, match="scene_features: contains NaN"):
        m(batch)
