"""RawClip -> FlowClip (Table 1): determinism, budgets, and flows that transform with their points."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from tests.conftest import sliding_robot_flows

from pointworld.config import PreprocessConfig
from pointworld.data.augment import GeometricAugmentation
from pointworld.data.pipeline import build_flow_clip
from pointworld.data.preprocess import resize_view
from pointworld.geometry import cameras, se3
from pointworld.types import CameraFlows, CameraIntrinsics, RawClip, RGBDView, RobotFlows, RobotTrajectory

T = 6


def _camera(rng, name, position, width=32, height=24):
    """A camera at `position` looking at the origin, seeing a tilted plane; its points drift in x."""
    forward = -np.asarray(position, dtype=np.float64)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    T_world_cam = se3.make_transform(np.stack([right, down, forward], axis=1), position)
    intr = CameraIntrinsics(fx=30, fy=30, cx=(width - 1) / 2, cy=(height - 1) / 2, width=width, height=height)
    depth = (np.linalg.norm(position) + rng.uniform(-0.05, 0.05, size=(height, width))).astype(np.float32)
    depth[0, :3] = 0  # a few unknown pixels
    view = RGBDView(name, rng.integers(0, 256, (height, width, 3), dtype=np.uint8), depth, intr, T_world_cam)
    pts = cameras.unproject_depth(depth, intr, T_world_cam).reshape(-1, 3)[view.depth_valid.reshape(-1)]
    motion = np.linspace(0, 1, T)[:, None, None] * rng.normal(scale=0.02, size=(1, len(pts), 3))
    flows = (pts[None] + motion).astype(np.float32)  # (T, Nc, 3)
    normals = np.broadcast_to(-forward, pts.shape).astype(np.float32)
    return CameraFlows(
        view=view,
        flows=flows,
        colors=rng.integers(0, 256, (len(pts), 3), dtype=np.uint8),
        normals=normals,
        visibility=rng.uniform(size=(T, len(pts))) > 0.2,
        depth_valid=rng.uniform(size=len(pts)) > 0.1,
    )


def _robot(rng, R=80):
    return sliding_robot_flows(rng, T, R)


def _raw(rng, num_cameras=2):
    positions = [[1.0, 0.2, 0.8], [-0.9, 0.5, 0.7], [0.1, -1.0, 0.9]][:num_cameras]
    cams = tuple(_camera(rng, f"cam{i}", p) for i, p in enumerate(positions))
    # The stored trajectory is not used when robot_flows are passed in.
    traj = RobotTrajectory("free_2f85", np.zeros((T, 13)), np.ones((T, 1), dtype=np.float32))
    return RawClip("clip0", "real", cams, traj, {"source": "test"})


# voxel size small enough that every point survives, so selections are known
SMALL_VOXEL = PreprocessConfig(voxel_size=1e-4, image_size=(32, 24))


def _fused(raw):
    flows = np.concatenate([c.flows for c in raw.cameras], axis=1)
    normals = np.concatenate([c.normals for c in raw.cameras])
    vis = np.concatenate([c.visibility for c in raw.cameras], axis=1)
    dv = np.concatenate([c.depth_valid for c in raw.cameras])
    return flows, normals, vis, dv


def _source_index(clip, flows):
    """Index of each output point in the fused input, found from its untouched source position."""
    lookup = {p.tobytes(): i for i, p in enumerate(flows[0])}
    return np.array([lookup[p.tobytes()] for p in clip.scene.source_points])


def _clip_arrays(clip):
    scene, robot = clip.scene, clip.robot
    return [
        scene.points, scene.colors, scene.normals, scene.depth_valid, scene.source_points,
        robot.positions, robot.normals, robot.gripper_index, clip.future_positions, clip.visibility,
    ]  # fmt: skip


def _matrices_by_hand(aug: dict) -> tuple[np.ndarray, np.ndarray]:
    """(positions map A = F s Rz(yaw), normals map F Rz(yaw)) rebuilt from the recorded parameters."""
    c, s = np.cos(aug["yaw"]), np.sin(aug["yaw"])
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    F = {"none": np.eye(3), "x": np.diag([1.0, -1, 1]), "y": np.diag([-1.0, 1, 1])}[aug["reflection"]]
    return aug["scale"] * F @ Rz, F @ Rz


def test_deterministic_without_rng(rng):
    raw, robot = _raw(rng), _robot(rng)
    cfg = PreprocessConfig(max_scene_points=500, max_robot_points=50)
    a = build_flow_clip(raw, cfg, None, robot_flows=robot)
    b = build_flow_clip(raw, cfg, None, robot_flows=robot)
    for x, y in zip(_clip_arrays(a), _clip_arrays(b)):
        assert x.tobytes() == y.tobytes()
    assert a.metadata["preprocess"]["augmentation"] is None
    assert a.metadata["source"] == "test"


def test_no_augmentation_keeps_raw_values(rng):
    raw, robot = _raw(rng), _robot(rng)
    clip = build_flow_clip(raw, SMALL_VOXEL, None, robot_flows=robot)
    flows, normals, vis, dv = _fused(raw)
    assert clip.scene.num_points == flows.shape[1]  # nothing dropped at this voxel size
    idx = _source_index(clip, flows)
    np.testing.assert_array_equal(idx, np.arange(flows.shape[1]))
    # centring: the mean of first-frame scene and robot points together
    centre = np.concatenate([flows[0], robot.positions[0]]).astype(np.float64).mean(0)
    np.testing.assert_allclose(clip.metadata["preprocess"]["centre"], centre, atol=1e-9)
    np.testing.assert_allclose(clip.scene.points, flows[0] - centre, atol=1e-6)
    np.testing.assert_allclose(clip.future_positions, flows[1:] - centre, atol=1e-6)
    np.testing.assert_allclose(clip.robot.positions, robot.positions - centre, atol=1e-6)
    np.testing.assert_array_equal(clip.scene.normals, normals)
    colors = np.concatenate([c.colors for c in raw.cameras]).astype(np.float32) / 255
    np.testing.assert_array_equal(clip.scene.colors, colors)
    np.testing.assert_array_equal(clip.visibility, vis[1:] & dv[None])
    np.testing.assert_array_equal(clip.scene.depth_valid, dv)
    assert clip.domain == "real" and clip.clip_id == "clip0" and clip.horizon == T - 1


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2**31))
def test_augmented_flows_equal_augmentation_of_original_flows(seed):
    rng = np.random.default_rng(seed)
    raw, robot = _raw(rng), _robot(rng)
    clip = build_flow_clip(raw, SMALL_VOXEL, np.random.default_rng(100 + seed), robot_flows=robot)
    flows, normals, _, _ = _fused(raw)
    meta = clip.metadata["preprocess"]
    geo = GeometricAugmentation(**meta["augmentation"])
    centre = np.array(meta["centre"])
    idx = _source_index(clip, flows)
    A, F_R = _matrices_by_hand(meta["augmentation"])  # applied by hand to the original arrays
    np.testing.assert_allclose(clip.scene.points, (flows[0, idx] - centre) @ A.T, atol=1e-5)
    np.testing.assert_allclose(clip.future_positions, (flows[1:, idx] - centre) @ A.T, atol=1e-5)
    np.testing.assert_allclose(clip.robot.positions, (robot.positions - centre) @ A.T, atol=1e-5)
    np.testing.assert_allclose(clip.scene.normals, normals[idx] @ F_R.T, atol=1e-6)
    np.testing.assert_allclose(clip.robot.normals, robot.normals @ F_R.T, atol=1e-6)
    # distances scale with s and are otherwise preserved: the flow (displacement) transforms with A
    disp_in = flows[1:, idx] - flows[:1, idx]
    disp_out = clip.future_positions - clip.scene.points[None]
    np.testing.assert_allclose(
        np.linalg.norm(disp_out, axis=-1), geo.scale * np.linalg.norm(disp_in, axis=-1), atol=1e-5
    )
    assert 0.9 <= geo.scale <= 1.1 and -np.pi <= geo.yaw <= np.pi
    assert ((clip.scene.colors >= 0) & (clip.scene.colors <= 1)).all()


def test_reflections_flip_handedness_and_all_kinds_occur():
    seen = set()
    for seed in range(40):
        rng = np.random.default_rng(seed)
        raw, robot = _raw(rng, num_cameras=1), _robot(rng)
        clip = build_flow_clip(raw, SMALL_VOXEL, rng, robot_flows=robot)
        geo = GeometricAugmentation(**clip.metadata["preprocess"]["augmentation"])
        seen.add(geo.reflection)
        assert np.linalg.det(geo.rotation) == pytest.approx(-1.0 if geo.reflection != "none" else 1.0)
    assert seen == {"none", "x", "y"}


def test_crop_and_caps_keep_budgets_and_consistent_flows(rng):
    raw, robot = _raw(rng, num_cameras=3), _robot(rng, R=120)
    cfg = dataclasses.replace(SMALL_VOXEL, max_scene_points=600, max_robot_points=40)
    flows, _, _, _ = _fused(raw)
    for gen in (None, np.random.default_rng(5)):
        clip = build_flow_clip(raw, cfg, gen, robot_flows=robot)
        assert clip.scene.num_points <= 600 and clip.robot.num_points == 40
        idx = _source_index(clip, flows)
        assert len(np.unique(idx)) == len(idx)
        meta = clip.metadata["preprocess"]
        A = _matrices_by_hand(meta["augmentation"])[0] if gen is not None else np.eye(3)
        np.testing.assert_allclose(
            clip.future_positions, (flows[1:, idx] - np.array(meta["centre"])) @ A.T, atol=1e-5
        )


def test_voxel_sampling_applies_t0_indices_to_all_steps(rng):
    raw, robot = _raw(rng), _robot(rng)
    cfg = dataclasses.replace(SMALL_VOXEL, voxel_size=0.05)
    clip = build_flow_clip(raw, cfg, None, robot_flows=robot)
    flows, _, _, _ = _fused(raw)
    assert clip.scene.num_points < flows.shape[1]
    keys = np.floor(clip.scene.points / 0.05).astype(np.int64)
    assert len({tuple(k) for k in keys}) == clip.scene.num_points  # one point per voxel (centred frame)
    idx = _source_index(clip, flows)
    centre = np.array(clip.metadata["preprocess"]["centre"])
    np.testing.assert_allclose(clip.future_positions, flows[1:, idx] - centre, atol=1e-6)


def test_bounds_filter_drops_points_that_leave(rng):
    raw, robot = _raw(rng, num_cameras=1), _robot(rng)
    cam = raw.cameras[0]
    cam.flows[3, :10, 2] = 5.0  # ten points jump out of the 3 m cube at one step
    clip = build_flow_clip(raw, SMALL_VOXEL, None, robot_flows=robot)
    assert clip.scene.num_points == cam.flows.shape[1] - 10
    idx = _source_index(clip, cam.flows)
    assert idx.min() >= 10


def test_camera_choice(rng):
    raw, robot = _raw(rng, num_cameras=3), _robot(rng)
    clip = build_flow_clip(raw, SMALL_VOXEL, None, camera_names=["cam2"], robot_flows=robot)
    assert clip.metadata["preprocess"]["cameras"] == ["cam2"] and [v.name for v in clip.views] == ["cam2"]
    assert clip.scene.num_points == raw.cameras[2].flows.shape[1]
    cfg = dataclasses.replace(SMALL_VOXEL, num_cameras=2)
    picks = set()
    for seed in range(10):
        names = build_flow_clip(raw, cfg, np.random.default_rng(seed), robot_flows=robot).metadata[
            "preprocess"
        ]
        assert len(names["cameras"]) == 2
        picks.add(tuple(names["cameras"]))
    assert len(picks) > 1
    assert len(build_flow_clip(raw, cfg, None, robot_flows=robot).views) == 3  # evaluation uses all views
    with pytest.raises(ValueError, match="camera_names"):
        build_flow_clip(raw, SMALL_VOXEL, None, camera_names=["nope"], robot_flows=robot)


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("max_scene_points", 0, "must be positive"),
        ("voxel_size", -0.01, "must be positive"),
        ("crop_buffer", -1.0, "must be non-negative"),
        ("reflect_prob", 1.5, r"must lie in \[0, 1\]"),
        ("scale_range", (1.1, 0.9), "0 < min <= max"),
        ("image_size", (320, 0), "positive"),
        ("num_cameras", 0, "at least 1"),  # an error even in evaluation, where it would not be used
    ],
)
def test_bad_settings_name_the_field(rng, field, value, message):
    raw, robot = _raw(rng, num_cameras=1), _robot(rng)
    cfg = dataclasses.replace(SMALL_VOXEL, **{field: value})
    with pytest.raises(ValueError, match=rf"PreprocessConfig\.{field}: .*{message}"):
        build_flow_clip(raw, cfg, None, robot_flows=robot)


def test_views_are_resized_with_matching_intrinsics(rng):
    raw, robot = _raw(rng, num_cameras=1), _robot(rng)
    cfg = dataclasses.replace(SMALL_VOXEL, image_size=(16, 12))
    clip = build_flow_clip(raw, cfg, None, robot_flows=robot)
    view = clip.views[0]
    assert view.rgb.shape == (12, 16, 3) and view.depth.shape == (12, 16)
    # scene points still land on consistent depth in the resized view (nearest-pixel depth resample)
    ok = cameras.depth_consistent(clip.scene.source_points, view, tol=0.12)
    assert ok.mean() > 0.9


def test_resize_view_samples_nearest_pixels(rng):
    view = _raw(rng, num_cameras=1).cameras[0].view
    small = resize_view(view, 16, 12)
    np.testing.assert_array_equal(small.depth, view.depth[1::2, 1::2])  # target j <- source 2j + 1
    assert small.intrinsics.fx == pytest.approx(15.0)
    assert resize_view(view, 32, 24) is view


def test_robot_frame_mismatch_is_an_error(rng):
    raw = _raw(rng, num_cameras=1)
    robot = _robot(rng)
    short = RobotFlows(
        robot.positions[:3], robot.normals[:3], robot.gripper_openness[:3], robot.gripper_index
    )
    with pytest.raises(ValueError, match="robot_flows"):
        build_flow_clip(raw, SMALL_VOXEL, None, robot_flows=short)


def test_robot_flows_from_the_stored_trajectory(rng):
    """Without robot_flows the pipeline runs forward kinematics on raw.robot (free-floating 2F-85)."""
    from pointworld.robots import compute_robot_flows

    raw = _raw(rng, num_cameras=1)
    pose = np.zeros((T, 7))
    pose[:, 2] = np.linspace(0.4, 0.3, T)  # descending along z, identity orientation
    pose[:, 3] = 1.0
    raw.robot = RobotTrajectory("free_2f85", pose, np.linspace(1, 0, T, dtype=np.float32)[:, None])
    cfg = dataclasses.replace(SMALL_VOXEL, max_robot_points=64)
    clip = build_flow_clip(raw, cfg, None)
    expected = compute_robot_flows(raw.robot, num_points=64)
    centre = np.array(clip.metadata["preprocess"]["centre"])
    assert clip.robot.num_points == 64
    np.testing.assert_allclose(clip.robot.positions, expected.positions - centre, atol=1e-5)
    np.testing.assert_array_equal(clip.robot.gripper_openness, expected.gripper_openness)
