"""The released model as the planner's dynamics: it reproduces the release's forward on the fixture clips."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from fixture_data import CHECKPOINT, clip_inputs, reference

from pointworld.model.official.convert import convert_checkpoint, load_converted
from pointworld.plan.candidates import CandidateFlows, Candidates
from pointworld.plan.official_dynamics import official_dynamics, official_window_fn
from pointworld.types import CameraIntrinsics, RGBDView, SceneState


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return load_converted(convert_checkpoint(CHECKPOINT, tmp_path_factory.mktemp("conv")))


def _scene_and_views(clip: str) -> tuple[SceneState, list[RGBDView], CandidateFlows]:
    x = clip_inputs(clip)
    views = [RGBDView(f"cam{c}", x.rgb[c].numpy(), x.depth[c].numpy(),
                      CameraIntrinsics.from_matrix(x.intrinsic[c].double().numpy(), 320, 180),
                      np.linalg.inv(x.extrinsic[c].double().numpy())) for c in range(2)]  # fmt: skip
    feat = x.scene_features.numpy()
    scene = SceneState(points=x.scene_coord0.numpy(), colors=feat[:, 3:6].copy(), normals=feat[:, 6:9].copy(),
                       depth_valid=np.ones(len(feat), dtype=bool))  # fmt: skip
    flows = CandidateFlows(positions=x.robot_flows[None], normals=x.robot_features[None, ..., 6:9].contiguous(),
                           openness=x.robot_features[None, :, 0, 9].contiguous(),
                           gripper_index=torch.zeros(x.robot_flows.shape[1], dtype=torch.long))  # fmt: skip
    return scene, views, flows


@pytest.mark.parametrize("clip", ["unique_voxel", "clip0"])
def test_window_reproduces_the_release_forward(model, clip):
    scene, views, flows = _scene_and_views(clip)
    window = official_window_fn(model, views)
    got = window(torch.from_numpy(scene.points)[None], scene, flows)  # (1, H, N, 3)
    want = reference()[f"{clip}/out/pred_scene_flows"][1:]
    assert got.shape == (1, *want.shape)
    assert (got[0] - want).abs().max().item() < 1e-5


def test_dynamics_scores_candidates(model):
    scene, views, _ = _scene_and_views("unique_voxel")
    poses = np.tile(np.eye(4), (2, 11, 1, 1))
    poses[..., :3, 3] = [0.0, 0.0, 0.25]
    poses[1, :, 0, 3] += np.linspace(0, 0.1, 11)  # the second candidate sweeps 10 cm in x
    dyn = official_dynamics(model, views)
    out = dyn(scene, Candidates(poses=poses, openness=np.ones((2, 11))))
    assert out.shape == (2, 10, scene.points.shape[0], 3) and np.isfinite(out).all()
    assert np.abs(out[0] - out[1]).max() > 1e-4 and dyn.calls == 1
    with pytest.raises(ValueError, match="views"):
        official_window_fn(model, [])


def test_plan_builds_the_official_dynamics_from_a_converted_checkpoint(tmp_path):
    from types import SimpleNamespace

    from pointworld.plan.commands import load_planning_model
    from pointworld.plan.config import MPPIConfig
    from pointworld.plan.runner import build_dynamics

    conv = convert_checkpoint(CHECKPOINT, tmp_path / "conv")
    model, folder = load_planning_model(conv)
    assert folder == conv and model.cfg.ptv3_size == "fixture_tiny"
    scene, views, flows = _scene_and_views("unique_voxel")
    dyn = build_dynamics("model", SimpleNamespace(start_capture=SimpleNamespace(views=views)), MPPIConfig(), model)
    assert dyn.name == "official"
    got = dyn.window_fn(torch.from_numpy(scene.points)[None], scene, flows)
    assert (got[0] - reference()["unique_voxel/out/pred_scene_flows"][1:]).abs().max().item() < 1e-5
