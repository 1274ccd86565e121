"""Shared test helpers: small random clips built directly from the core types."""

from __future__ import annotations

import numpy as np
import pytest

from pointworld.types import FlowClip, RobotFlows, SceneState


def random_flow_clip(
    rng: np.random.Generator, num_points: int = 200, num_robot: int = 50, horizon: int = 10, domain: str = "sim"
) -> FlowClip:
    """A random but well-formed FlowClip: a box of points, a gripper cloud sweeping across it."""
    T = horizon + 1
    points = rng.uniform(-0.3, 0.3, size=(num_points, 3)).astype(np.float32)
    normals = rng.normal(size=(num_points, 3)).astype(np.float32)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    start = rng.uniform(-0.05, 0.05, size=(num_robot, 3)).astype(np.float32) + np.array([-0.4, 0, 0.1], np.float32)
    sweep = np.linspace(0, 0.3, T, dtype=np.float32)[:, None, None] * np.array([1, 0, 0], np.float32)
    robot_pos = start[None] + sweep
    robot_n = np.broadcast_to(normals[:1], (T, num_robot, 3)).copy()
    future = points[None] + rng.normal(scale=0.01, size=(horizon, num_points, 3)).astype(np.float32)
    return FlowClip(
        scene=SceneState(
            points=points,
            colors=rng.uniform(0, 1, size=(num_points, 3)).astype(np.float32),
            normals=normals,
            depth_valid=np.ones(num_points, dtype=bool),
        ),
        robot=RobotFlows(
            positions=robot_pos,
            normals=robot_n,
            gripper_openness=np.linspace(1, 0, T, dtype=np.float32)[:, None],
            gripper_index=np.zeros(num_robot, dtype=np.int64),
        ),
        domain=domain,
        future_positions=future,
        visibility=rng.uniform(size=(horizon, num_points)) > 0.1,
        clip_id=f"clip{int(rng.integers(1 << 30))}",
    )


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)
