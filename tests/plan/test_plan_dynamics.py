"""Dynamics callables: window chaining, batched robot flows, the model wrapper and the baselines."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from pointworld.config import ModelConfig
from pointworld.geometry.se3 import matrix_to_quat
from pointworld.model.baselines import GripperFollow
from pointworld.model.inference import WorldModel
from pointworld.model.pointworld import PointWorldModel
from pointworld.plan.candidates import Candidates, robot_flows_for, tcp_to_mount
from pointworld.plan.dynamics import (
    ChunkedDynamics,
    _nearest_at_start,
    gripper_follow_dynamics,
    gripper_follow_window,
    model_dynamics,
    pack_window,
    zero_motion_dynamics,
)
from pointworld.robots.embodiments import get_embodiment
from pointworld.types import RobotTrajectory, SceneState


def _scene(n: int = 120, seed: int = 0) -> SceneState:
    rng = np.random.default_rng(seed)
    pts = rng.uniform([0.3, -0.1, 0.0], [0.5, 0.1, 0.08], size=(n, 3)).astype(np.float32)
    nrm = np.tile(np.float32([0, 0, 1]), (n, 1))
    return SceneState(pts, rng.uniform(size=(n, 3)).astype(np.float32), nrm, np.ones(n, bool))


def _candidates(K: int, L: int, seed: int = 0) -> Candidates:
    """Top-down TCPs starting above the scene and sweeping down and along x, a different speed each."""
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (K, L + 1, 1, 1))
    poses[..., :3, :3] = np.diag([1.0, -1.0, -1.0])  # fingers pointing down
    s = np.linspace(0, 1, L + 1)[None, :, None]
    start, end = np.array([0.3, 0.0, 0.15]), np.array([0.5, 0.0, 0.03])
    speed = rng.uniform(0.5, 1.0, size=(K, 1, 1))
    poses[..., :3, 3] = start + speed * s * (end - start)
    return Candidates(poses, rng.uniform(0.3, 1.0, size=(K, 1)).repeat(L + 1, axis=1))


def test_robot_flows_for_candidates_equal_the_embodiment_fk():
    cands = _candidates(3, 10)
    flows = robot_flows_for(cands, 2, 8)
    assert flows.positions.shape == (3, 7, 500, 3)
    emb = get_embodiment("free_2f85")
    for k in range(3):
        mount = tcp_to_mount(cands.poses[k, 2:9])
        qpos = np.concatenate([mount[:, :3, 3], matrix_to_quat(mount[:, :3, :3])], axis=1)
        ref = emb.robot_flows(RobotTrajectory("free_2f85", qpos, cands.openness[k, 2:9, None].astype(np.float32)))
        np.testing.assert_allclose(flows.positions[k].numpy(), ref.positions, atol=1e-6)
        np.testing.assert_allclose(flows.normals[k].numpy(), ref.normals, atol=1e-6)


class Recorder:
    """A window function that moves every point by +1 cm in z per step and records its inputs."""

    def __init__(self):
        self.inputs = []

    def __call__(self, points, scene, flows):
        self.inputs.append(points.clone())
        H = flows.positions.shape[1] - 1
        step = torch.arange(1, H + 1, dtype=points.dtype)[None, :, None, None] * torch.tensor([0, 0, 0.01])
        return points[:, None] + step + 0.001 * torch.randn(points.shape[0], H, *points.shape[1:])


def test_chunked_rollout_hands_each_windows_end_to_the_next():
    scene, rec = _scene(), Recorder()
    torch.manual_seed(0)
    dyn = ChunkedDynamics(rec, window=10, batch_size=8)
    out = dyn(scene, _candidates(2, 25))  # 25 steps: windows 0-10, 10-20, 20-30 (the last one padded)
    assert out.shape == (2, 25, scene.num_points, 3) and dyn.calls == 3 and len(rec.inputs) == 3
    np.testing.assert_array_equal(rec.inputs[0].numpy(), np.broadcast_to(scene.points, (2, *scene.points.shape)))
    np.testing.assert_array_equal(rec.inputs[1].numpy(), out[:, 9])  # window 2 starts where window 1 ended
    np.testing.assert_array_equal(rec.inputs[2].numpy(), out[:, 19])
    np.testing.assert_allclose(out[:, -1, :, 2] - scene.points[None, :, 2], 0.25, atol=0.02)


def test_batches_of_candidates_give_the_same_rollout():
    scene, cands = _scene(), _candidates(5, 20)
    a = gripper_follow_dynamics(radius=0.05, batch_size=2)(scene, cands)
    b = gripper_follow_dynamics(radius=0.05, batch_size=5)(scene, cands)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a[:, -1] - scene.points[None]).max() > 0.01  # the gripper does move points
    z = zero_motion_dynamics()(scene, cands)
    np.testing.assert_array_equal(z, np.broadcast_to(scene.points, z.shape))


def test_gripper_follow_window_is_the_baseline_rule():
    scene, cands = _scene(), _candidates(3, 10)
    flows = robot_flows_for(cands)
    points = torch.as_tensor(scene.points).expand(3, -1, -1)
    ours = gripper_follow_window(0.05)(points, scene, flows)  # (K, H, N, 3)
    batch, centre = pack_window(points, scene, flows)
    ref, _ = GripperFollow(radius=0.05)(batch)  # (H, K N, 3) in the centred frame
    ref = ref.view(10, 3, -1, 3).transpose(0, 1) + centre[:, None, None]
    torch.testing.assert_close(ours, ref, atol=1e-5, rtol=0)


def test_gripper_follow_finds_the_exact_nearest_robot_point_where_float32_cdist_does_not():
    # 40 robot points 0.1 mm apart on a line, scene points 1 cm beside it, all 100 m from the origin: float32
    # cdist (|x|^2 + |y|^2 - 2xy) is then off by ~1e-3 m^2, ten times the squared distances themselves
    rng = np.random.default_rng(3)
    line = np.zeros((2, 40, 3))
    line[..., 0] = 100.0 + 1e-4 * np.arange(40)
    scene = 100.0 + np.stack([rng.uniform(0, 4e-3, (2, 25)), np.full((2, 25), 0.01), np.zeros((2, 25))], -1)
    points, robot = torch.tensor(scene, dtype=torch.float32), torch.tensor(line, dtype=torch.float32)
    truth = torch.cdist(points.double(), robot.double()).argmin(dim=-1)  # (2, 25) in float64
    assert torch.equal(_nearest_at_start(points, robot), truth)
    assert not torch.equal(torch.cdist(points, robot).argmin(dim=-1), truth)  # what the search replaced
    assert _nearest_at_start(points[:0], robot[:0]).shape == (0, 25)


def _world_model() -> WorldModel:
    torch.manual_seed(0)
    cfg = ModelConfig(enc_depths=(1, 1), enc_channels=(16, 32), enc_heads=(2, 4), enc_strides=(1, 2),
                      enc_patch_size=(64, 64), dec_depths=(1,), dec_channels=(16,), dec_heads=(2,),
                      dec_patch_size=(64,), drop_path=0.0)  # fmt: skip
    return WorldModel(PointWorldModel(cfg).eval(), device="cpu")


def test_model_dynamics_window_equals_world_model_predict_on_the_centred_scene():
    wm, scene, cands = _world_model(), _scene(), _candidates(2, 10)
    out = model_dynamics(wm, batch_size=1)(scene, cands)  # (2, 10, N, 3)
    for k, flows in enumerate(robot_flows_for(cands).to_robot_flows()):
        centre = np.concatenate([scene.points, flows.positions[0]]).astype(np.float64).mean(0)
        centred = dataclasses.replace(scene, points=(scene.points - centre).astype(np.float32))
        moved = dataclasses.replace(flows, positions=(flows.positions - centre).astype(np.float32))
        ref, _ = wm.predict(centred, moved)
        np.testing.assert_allclose(out[k], ref + centre, atol=1e-5)
    with pytest.raises(ValueError, match="flows"):
        model_dynamics(wm).window_fn(torch.as_tensor(scene.points)[None], scene, robot_flows_for(cands, 0, 5))


def test_model_dynamics_on_two_threads_predicts_what_one_thread_does():
    """Candidates forwarded by two threads at once (pointworld.parallel) get the predictions one thread gives them
    (to float rounding: the batches are split differently), and every window call is counted once."""
    wm, scene = _world_model(), _scene()
    cands = _candidates(5, 20)  # two windows of the model's H = 10
    one = model_dynamics(wm, batch_size=16, threads=1)
    two = model_dynamics(wm, batch_size=16, threads=2)
    np.testing.assert_allclose(two(scene, cands), one(scene, cands), atol=1e-5)
    assert (one.calls, two.calls) == (2, 4)  # one batch of 5 / batches of 3 and 2, two windows each
    with pytest.raises(ValueError, match="threads"):
        model_dynamics(wm, threads=0)
