"""Robot flows and their mid-point finite differences."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pointworld.robots import compute_robot_flows, finite_differences, get_embodiment
from pointworld.types import RobotTrajectory


def test_constant_velocity_gives_exact_interior_velocity_and_zero_acc():
    T, R = 11, 4
    rng = np.random.default_rng(0)
    start, vel = rng.normal(size=(R, 3)), rng.normal(size=(R, 3))
    positions = start[None] + 0.1 * np.arange(T)[:, None, None] * vel[None]
    v, a = finite_differences(positions, dt=0.1)
    assert np.allclose(v[1:-1], vel[None]) and np.all(v[0] == 0) and np.all(v[-1] == 0)
    # Velocity jumps from 0 to vel at the ends, so acceleration is nonzero next to them and zero inside.
    assert np.allclose(a[2:-2], 0) and np.all(a[0] == 0) and np.all(a[-1] == 0)
    assert np.allclose(a[1], vel / 0.2)


def test_quadratic_motion_gives_constant_interior_acceleration():
    t = 0.1 * np.arange(11)
    positions = np.zeros((11, 1, 3))
    positions[:, 0, 0] = 0.5 * 3.0 * t**2  # acceleration 3 m/s^2
    v, a = finite_differences(torch.tensor(positions), dt=0.1)
    assert isinstance(v, torch.Tensor)
    assert torch.allclose(v[1:-1, 0, 0], torch.tensor(3.0 * t[1:-1], dtype=torch.float64))
    assert torch.allclose(a[2:-2, 0, 0], torch.full((7,), 3.0, dtype=torch.float64))


def test_finite_differences_rejects_bad_input():
    with pytest.raises(ValueError, match="positions"):
        finite_differences(np.zeros((5, 3)))
    with pytest.raises(ValueError, match="dt"):
        finite_differences(np.zeros((5, 2, 3)), dt=0.0)


@pytest.mark.parametrize("name", ["droid_panda_2f85", "free_2f85"])
def test_static_trajectory_has_zero_velocity(name):
    emb = get_embodiment(name)
    base = (
        [0.0, -0.4, 0.0, -2.0, 0.0, 1.6, 0.8] if name == "droid_panda_2f85" else [0.3, 0.1, 0.4, 0, 1, 0, 0]
    )
    qpos = emb.qpos_from_pose_and_openness(np.tile(base, (11, 1)), np.full(11, 0.6))
    flows = compute_robot_flows(RobotTrajectory(name, qpos, np.full((11, 1), 0.6, np.float32)))
    assert flows.positions.shape == (11, 500, 3) and flows.gripper_index.shape == (500,)
    v, a = finite_differences(flows.positions)
    assert np.all(v == 0) and np.all(a == 0)
    assert np.allclose(np.linalg.norm(flows.normals, axis=-1), 1, atol=1e-5)


def test_flows_follow_a_translating_free_gripper():
    emb = get_embodiment("free_2f85")
    T = 6
    pose = np.tile([0.0, 0.0, 0.5, 1, 0, 0, 0], (T, 1))
    pose[:, 0] = 0.02 * np.arange(T)  # 0.2 m/s along x
    traj = RobotTrajectory("free_2f85", pose, np.ones((T, 1), np.float32))  # 7-D pose: fingers from openness
    flows = emb.robot_flows(traj)
    disp = flows.positions - flows.positions[:1]
    assert np.allclose(disp[..., 0], 0.02 * np.arange(T)[:, None], atol=1e-6)
    assert np.allclose(disp[..., 1:], 0, atol=1e-6)
    v, _ = finite_differences(flows.positions)
    assert np.allclose(v[1:-1, :, 0], 0.2, atol=1e-4)


def test_closing_moves_fingers_inward():
    emb = get_embodiment("free_2f85")
    pose = np.tile([0.0, 0.0, 0.0, 1, 0, 0, 0], (2, 1))
    openness = np.array([1.0, 0.0])
    traj = RobotTrajectory("free_2f85", emb.qpos_from_pose_and_openness(pose, openness), openness[:, None])
    flows = emb.robot_flows(traj)
    tips = flows.positions[:, :, 2] > 0.12  # fingertip region, near the grasp centre at z = 0.145
    spread = [np.abs(flows.positions[t, tips[t], 1]).max() for t in range(2)]
    assert spread[1] < spread[0] - 0.02  # the fingertips close by several centimetres
    assert flows.gripper_openness[:, 0].tolist() == [1.0, 0.0]
