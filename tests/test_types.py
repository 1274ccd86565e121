"""Validation of the core types: clear errors for malformed input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pointworld.types import (
    CameraFlows,
    CameraIntrinsics,
    FlowClip,
    RGBDView,
    RobotFlows,
    SceneState,
    batch_index,
    offsets_from_counts,
)


def _view(**overrides) -> RGBDView:
    intr = CameraIntrinsics(100.0, 100.0, 15.5, 11.5, 32, 24)
    args = dict(
        name="cam0",
        rgb=np.zeros((24, 32, 3), np.uint8),
        depth=np.ones((24, 32), np.float32),
        intrinsics=intr,
        T_world_cam=np.eye(4),
    )
    args.update(overrides)
    return RGBDView(**args)


def test_intrinsics_reject_bad_focal_and_size():
    with pytest.raises(ValueError, match="focal"):
        CameraIntrinsics(0.0, 1.0, 0, 0, 10, 10)
    with pytest.raises(ValueError, match="image size"):
        CameraIntrinsics(1.0, 1.0, 0, 0, 0, 10)
    with pytest.raises(ValueError, match="finite"):
        CameraIntrinsics(float("nan"), 1.0, 0, 0, 10, 10)


def test_intrinsics_reject_fractional_size_and_skew():
    with pytest.raises(ValueError, match="intrinsics.width: must be a whole number"):
        CameraIntrinsics(1.0, 1.0, 0, 0, 10.5, 10)
    intr = CameraIntrinsics(1.0, 1.0, 0, 0, np.int64(10), 12.0)
    assert type(intr.width) is int and type(intr.height) is int and intr.height == 12
    K = np.array([[100.0, 0.3, 16.0], [0, 100.0, 12.0], [0, 0, 1]])
    with pytest.raises(ValueError, match=r"K: expected .*\(no skew\)"):
        CameraIntrinsics.from_matrix(K, 32, 24)


def test_rgb_and_colors_must_fit_uint8():
    rgb = np.zeros((24, 32, 3), np.int64)
    assert _view(rgb=rgb).rgb is rgb  # integer RGB within 0..255 is accepted as given
    rgb[1, 2, 0] = 256
    with pytest.raises(ValueError, match=r"view\[cam0\]\.rgb: values must lie in 0\.\.255"):
        _view(rgb=rgb)
    flows = np.zeros((2, 3, 3), np.float32)
    colors = np.array([[0, 0, 0], [1, 2, 3], [-1, 0, 0]])
    with pytest.raises(ValueError, match=r"camera\[cam0\]\.colors: values must lie in 0\.\.255"):
        CameraFlows(_view(), flows, colors, np.zeros((3, 3), np.float32), np.ones((2, 3), bool), np.ones(3, bool))


def test_intrinsics_matrix_round_trip_and_scaling():
    intr = CameraIntrinsics(500.0, 400.0, 319.5, 179.5, 640, 360)
    assert CameraIntrinsics.from_matrix(intr.K, 640, 360) == intr
    half = intr.scaled(320, 180)
    # Pixel-centre aligned: the centre pixel of the full image maps to the centre of the half image.
    assert half.cx == pytest.approx(159.5) and half.fx == pytest.approx(250.0)


def test_view_checks_shapes_depth_and_pose():
    view = _view()
    assert view.depth_valid.all()
    with pytest.raises(ValueError, match=r"rgb: expected shape \(24, 32, 3\)"):
        _view(rgb=np.zeros((24, 31, 3), np.uint8))
    with pytest.raises(ValueError, match="negative depths"):
        _view(depth=-np.ones((24, 32), np.float32))
    bad_pose = np.eye(4)
    bad_pose[0, 0] = 2.0
    with pytest.raises(ValueError, match="proper rotation"):
        _view(T_world_cam=bad_pose)
    depth = np.ones((24, 32), np.float32)
    depth[3, 4] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        _view(depth=depth)


def test_scene_rejects_empty_and_nan(rng):
    with pytest.raises(ValueError, match="empty"):
        SceneState(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32),
                   np.zeros(0, bool))
    pts = rng.normal(size=(5, 3)).astype(np.float32)
    pts[2, 1] = np.nan
    with pytest.raises(ValueError, match="scene.points: 1 non-finite"):
        SceneState(pts, np.zeros((5, 3), np.float32), np.zeros((5, 3), np.float32), np.ones(5, bool))


def test_flow_clip_rejects_mismatched_robot_steps(rng):
    from tests.conftest import random_flow_clip

    clip = random_flow_clip(rng, horizon=10)
    robot = clip.robot
    short = RobotFlows(robot.positions[:5], robot.normals[:5], robot.gripper_openness[:5], robot.gripper_index)
    with pytest.raises(ValueError, match=r"future_positions: expected shape \(4, 200, 3\)"):
        FlowClip(scene=clip.scene, robot=short, domain="sim", future_positions=clip.future_positions)
    with pytest.raises(ValueError, match="domain"):
        FlowClip(scene=clip.scene, robot=robot, domain="game")
    with pytest.raises(ValueError, match="gripper_index"):
        RobotFlows(robot.positions, robot.normals, robot.gripper_openness, robot.gripper_index + 1)


def test_offsets_and_batch_index():
    offsets = offsets_from_counts([2, 0, 3])
    assert offsets.tolist() == [0, 2, 2, 5]
    assert batch_index(offsets).tolist() == [0, 0, 2, 2, 2]
    assert batch_index(offsets).dtype == torch.int64
