"""The A.9 execution path: workspace clip, interpolation in steps of at most 5 mm and 1 degree, IK per tick,
20 Hz joint targets tracked by the simulated arm."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pointworld.plan.executor import ExecutorConfig, clip_to_workspace, interpolate_path
from tests.plan.arm_env import fresh, push_box_env


def _pose(pos, rotvec=(0.0, 0.0, 0.0)):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = pos
    return T


def _steps(start, ticks):
    """Per-tick translation (m) and rotation (rad) of an interpolated path that starts at `start`."""
    path = np.concatenate([start[None], ticks])
    dp = np.linalg.norm(np.diff(path[:, :3, 3], axis=0), axis=-1)
    rel = np.einsum("nji,njk->nik", path[:-1, :3, :3], path[1:, :3, :3])
    return dp, np.linalg.norm(Rotation.from_matrix(rel).as_rotvec(), axis=-1)


def test_interpolation_never_exceeds_5_mm_or_1_degree():
    cfg = ExecutorConfig()
    rng = np.random.default_rng(0)
    start = _pose([0.0, 0.0, 0.2], [math.pi, 0, 0])
    # Targets with jumps of up to 12 cm and 40 degrees between frames, and some tiny ones.
    targets = [start]
    for _ in range(12):
        prev = targets[-1]
        step = rng.choice([0.0005, 0.03, 0.12]) * rng.normal(size=3)
        rot = Rotation.from_rotvec(rng.choice([0.001, 0.3, 0.7]) * rng.normal(size=3)).as_matrix()
        T = prev.copy()
        T[:3, 3] += step
        T[:3, :3] = prev[:3, :3] @ rot
        targets.append(T)
    targets = np.stack(targets[1:])
    ticks, ends = interpolate_path(start, targets, cfg)
    dp, dr = _steps(start, ticks)
    assert dp.max() <= 0.005 + 1e-9
    assert dr.max() <= math.radians(1.0) + 1e-9
    # Every frame ends exactly on its target, after at least the 2 ticks of a 0.1 s frame at 20 Hz.
    np.testing.assert_allclose(ticks[ends], targets, atol=1e-12)
    assert (np.diff(np.r_[-1, ends]) >= 2).all()
    # A big jump really was split: more ticks than frames x 2.
    assert len(ticks) > 2 * len(targets)


def test_slow_plans_keep_their_timing():
    cfg = ExecutorConfig()
    start = _pose([0.0, 0.0, 0.2])
    targets = np.stack([_pose([0.004 * (i + 1), 0.0, 0.2]) for i in range(10)])  # 4 mm per 0.1 s frame
    ticks, ends = interpolate_path(start, targets, cfg)
    assert len(ticks) == 20 and ends.tolist() == list(range(1, 20, 2))
    np.testing.assert_allclose(ticks[0, :3, 3], [0.002, 0.0, 0.2], atol=1e-12)  # halfway, linearly


def test_clip_to_workspace():
    cfg = ExecutorConfig()
    poses = np.stack([_pose([1.0, -1.0, -0.2]), _pose([0.1, 0.1, 0.1])])
    out = clip_to_workspace(poses, cfg)
    np.testing.assert_allclose(out[0, :3, 3], [cfg.workspace_high[0], cfg.workspace_low[1], cfg.workspace_low[2]])
    np.testing.assert_allclose(out[1], poses[1])
    np.testing.assert_allclose(out[:, :3, :3], poses[:, :3, :3])


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="max_translation"):
        ExecutorConfig(max_translation=0.0)
    with pytest.raises(ValueError, match="workspace_low"):
        ExecutorConfig(workspace_low=(0.0, 0.0, 0.6))


def test_execute_moves_the_arm_to_the_targets():
    env = fresh(push_box_env())
    start = env.tcp_pose()
    # Move up and sideways away from the box, 1 cm per frame, then hold three frames.
    L = 8
    poses = np.repeat(start[None], L, axis=0)
    poses[:, :3, 3] += np.minimum(np.arange(1, L + 1), 5)[:, None] * np.array([0.0, 0.0, 0.01])
    out = env.execute(poses, np.zeros(L))
    assert out["reached"].shape == (L, 4, 4) and out["q_targets"].shape == (len(out["ticks"]), 7)
    assert out["ik_residual"].max() < 1e-4
    # The measured TCP followed: at the end (held for three frames) it sits within 2 mm of the target.
    assert np.linalg.norm(env.tcp_pose()[:3, 3] - poses[-1, :3, 3]) < 0.002
    assert np.linalg.norm(env.tcp_pose()[:3, 3] - start[:3, 3]) > 0.045
    # The servos got IK solutions of the interpolated poses.
    np.testing.assert_allclose(env.ik.forward(out["q_targets"][-1])[:3, 3], poses[-1, :3, 3], atol=1e-4)


def test_execute_rejects_bad_input():
    env = fresh(push_box_env())
    poses = np.repeat(env.tcp_pose()[None], 3, axis=0)
    with pytest.raises(ValueError, match="openness"):
        env.execute(poses, np.zeros(2))
    poses[1, 0, 3] = np.nan
    with pytest.raises(ValueError, match="poses"):
        env.execute(poses, np.zeros(3))
