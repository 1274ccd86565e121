"""Robot flows (finite differences themselves are tested in tests/geometry/test_geometry_differences.py)."""

from __future__ import annotations

import numpy as np
import pytest

from pointworld.robots import compute_robot_flows, finite_differences, get_embodiment
from pointworld.types import RobotTrajectory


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
