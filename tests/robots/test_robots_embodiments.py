"""Embodiment registry, qpos layouts and the openness -> finger joint table."""

from __future__ import annotations

import time

import numpy as np
import pytest

from pointworld.robots import EMBODIMENTS, get_embodiment
from pointworld.robots.assets import FINGER_CLOSED, GRIPPER_JOINTS
from pointworld.robots.gripper_table import finger_qpos, openness_table
from pointworld.types import RobotTrajectory


def test_unknown_embodiment_lists_known_names():
    with pytest.raises(ValueError, match="droid_panda_2f85"):
        get_embodiment("ur5")


def test_joint_layouts():
    assert EMBODIMENTS == ("droid_panda_2f85", "free_2f85")
    panda, free = get_embodiment("droid_panda_2f85"), get_embodiment("free_2f85")
    assert panda.nq == 13 and free.nq == 13
    model_joints = [panda.model.joint(j).name for j in range(panda.model.njnt)]
    assert tuple(model_joints) == panda.joint_names
    assert [free.model.joint(j).name for j in range(free.model.njnt)][1:] == list(GRIPPER_JOINTS)


def test_openness_table_monotone_with_matching_endpoints():
    openness_table.cache_clear()
    start = time.perf_counter()
    o, q = openness_table()
    assert time.perf_counter() - start < 2.0
    assert o[0] == 0.0 and o[-1] == 1.0 and (np.diff(o) >= 0).all()
    assert np.allclose(q[-1], 0.0)  # open
    assert abs(q[0, 0] - FINGER_CLOSED) < 2e-3  # closed
    # Closing (openness falling) turns the outer knuckles monotonically; the linkage keeps both sides equal.
    assert (np.diff(q[:, 0]) <= 1e-6).all() and (np.diff(q[:, 3]) <= 1e-6).all()
    assert np.allclose(q[:, 0], q[:, 3], atol=2e-3)
    ends = finger_qpos(np.array([1.0, 0.0]))
    assert np.allclose(ends[0], 0) and abs(ends[1, 0] - FINGER_CLOSED) < 2e-3


def test_qpos_from_pose_and_openness_layout():
    free = get_embodiment("free_2f85")
    q = free.qpos_from_pose_and_openness(np.array([[1, 2, 3, 2.0, 0, 0, 0]]), np.array([0.5]))
    assert q.shape == (1, 13)
    assert np.allclose(q[0, :7], [1, 2, 3, 1, 0, 0, 0])  # quaternion normalised
    assert abs(q[0, 7] - 0.5 * FINGER_CLOSED) < 5e-3
    with pytest.raises(ValueError, match="pose"):
        free.qpos_from_pose_and_openness(np.zeros((2, 6)), np.zeros(2))
    with pytest.raises(ValueError, match="openness"):
        free.qpos_from_pose_and_openness(np.tile([0, 0, 0, 1.0, 0, 0, 0], (2, 1)), np.full(2, 1.5))


def test_robot_flows_checks_embodiment_name():
    traj = RobotTrajectory("free_2f85", np.zeros((2, 13)), np.ones((2, 1), np.float32))
    with pytest.raises(ValueError, match="embodiment"):
        get_embodiment("droid_panda_2f85").robot_flows(traj)
