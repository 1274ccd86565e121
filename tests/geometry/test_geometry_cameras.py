"""Pinhole cameras: project∘unproject round trips (property tests) and depth consistency."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pointworld.geometry import cameras, se3
from pointworld.types import CameraIntrinsics, RGBDView


@st.composite
def camera_setups(draw):
    width = draw(st.integers(4, 40))
    height = draw(st.integers(4, 40))
    f = draw(st.floats(5.0, 500.0))
    intr = CameraIntrinsics(
        fx=f,
        fy=f * draw(st.floats(0.8, 1.25)),
        cx=draw(st.floats(0, width - 1)),
        cy=draw(st.floats(0, height - 1)),
        width=width,
        height=height,
    )
    q = np.array(
        draw(st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda v: np.linalg.norm(v) > 0.1))
    )
    t = np.array(draw(st.lists(st.floats(-3, 3), min_size=3, max_size=3)))
    seed = draw(st.integers(0, 2**31))
    return intr, se3.make_transform(se3.quat_to_matrix(q), t), seed


@settings(max_examples=60, deadline=None)
@given(setup=camera_setups())
def test_project_unproject_round_trip(setup):
    intr, T_world_cam, seed = setup
    depth = np.random.default_rng(seed).uniform(0.05, 8.0, size=(intr.height, intr.width))
    world = cameras.unproject_depth(depth, intr, T_world_cam)
    uv, z = cameras.project_points(world.reshape(-1, 3), intr, T_world_cam)
    u, v = cameras.pixel_grid(intr)
    np.testing.assert_allclose(z, depth.reshape(-1), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(uv, np.stack([u.ravel(), v.ravel()], -1), atol=1e-6)
    assert cameras.in_image(uv, z, intr).all()
    col, row = cameras.nearest_pixel(uv, intr)
    np.testing.assert_array_equal(col, u.ravel().astype(int))
    np.testing.assert_array_equal(row, v.ravel().astype(int))


@settings(max_examples=40, deadline=None)
@given(setup=camera_setups())
def test_unproject_project_round_trip_for_world_points(setup):
    intr, T_world_cam, seed = setup
    rng = np.random.default_rng(seed)
    cam = np.stack([rng.uniform(-1, 1, 50), rng.uniform(-1, 1, 50), rng.uniform(0.2, 5, 50)], -1)
    world = se3.apply(T_world_cam, cam)
    uv, z = cameras.project_points(world, intr, T_world_cam)
    np.testing.assert_allclose(z, cam[:, 2], atol=1e-9)
    # back along the ray by the measured depth: x = z K^-1 [u v 1]
    rays = np.concatenate([uv, np.ones((50, 1))], 1) @ np.linalg.inv(intr.K).T
    np.testing.assert_allclose(se3.apply(T_world_cam, rays * z[:, None]), world, atol=1e-8)


def test_projection_known_values():
    intr = CameraIntrinsics(fx=100, fy=50, cx=10, cy=5, width=21, height=11)
    uv, z = cameras.project_points(np.array([[0.1, 0.2, 2.0], [0, 0, -1.0]]), intr, np.eye(4))
    np.testing.assert_allclose(uv[0], [100 * 0.05 + 10, 50 * 0.1 + 5])
    assert z[0] == 2.0
    assert np.isfinite(uv).all()
    np.testing.assert_array_equal(cameras.in_image(uv, z, intr), [True, False])
    edge = np.array([[-0.5, 3], [-0.51, 3], [20.49, 3], [20.5, 3]])
    np.testing.assert_array_equal(cameras.in_image(edge, np.ones(4), intr), [True, False, True, False])


def _view(rng, depth_value=1.0):
    intr = CameraIntrinsics(fx=30, fy=30, cx=15.5, cy=11.5, width=32, height=24)
    T = se3.make_transform(se3.rotation_z(0.3), [0.1, -0.2, 0.5])
    depth = np.full((24, 32), depth_value, dtype=np.float32)
    depth[:, :4] = 0  # unknown column band
    rgb = rng.integers(0, 255, size=(24, 32, 3), dtype=np.uint8)
    return RGBDView("cam0", rgb, depth, intr, T)


def test_depth_consistent(rng):
    view = _view(rng)
    world = cameras.unproject_depth(view.depth.astype(np.float64), view.intrinsics, view.T_world_cam)
    pts = world[10, 10:14]  # four valid surface points
    ones_world = cameras.unproject_depth(np.ones((24, 32)), view.intrinsics, view.T_world_cam)
    cam_axis = view.T_world_cam[:3, 2]
    queries = np.concatenate(
        [
            pts,
            pts[:1] + 0.003 * cam_axis,  # within 5 mm behind the surface
            pts[:1] + 0.02 * cam_axis,  # occluded: 2 cm behind
            pts[:1] - 0.02 * cam_axis,  # 2 cm in front
            ones_world[10, 1:2],  # lands on a pixel whose depth is unknown (0)
            se3.apply(view.T_world_cam, np.array([[100.0, 0, 1]])),  # outside the image
            se3.apply(view.T_world_cam, np.array([[0.0, 0, -1]])),  # behind the camera
        ]
    )
    got = cameras.depth_consistent(queries, view, tol=0.005)
    np.testing.assert_array_equal(got, [True] * 5 + [False] * 5)
    # depth_valid mask is honoured even where depth > 0
    view.depth_valid[10, 10] = False
    assert not cameras.depth_consistent(pts[:1], view)[0]
    with pytest.raises(ValueError, match="tol"):
        cameras.depth_consistent(pts, view, tol=-1)


def test_torch_projection_matches_numpy(rng):
    intrs = [
        CameraIntrinsics(fx=40, fy=42, cx=15, cy=12, width=32, height=24),
        CameraIntrinsics(fx=80, fy=80, cx=30, cy=20, width=64, height=40),
    ]
    Ts = np.stack(
        [se3.make_transform(se3.quat_to_matrix(rng.normal(size=4)), rng.normal(size=3)) for _ in intrs]
    )
    pts = rng.normal(size=(100, 3)) * 2
    K = cameras.intrinsics_matrix_torch(intrs, dtype=torch.float64)
    uv_t, z_t = cameras.project_points_torch(torch.from_numpy(pts), K, torch.from_numpy(Ts))
    mask_t = cameras.in_image_torch(uv_t, z_t, torch.tensor([32, 64]), torch.tensor([24, 40]))
    for v, intr in enumerate(intrs):
        uv, z = cameras.project_points(pts, intr, Ts[v])
        np.testing.assert_allclose(uv_t[v].numpy(), uv, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(z_t[v].numpy(), z, atol=1e-12)
        np.testing.assert_array_equal(mask_t[v].numpy(), cameras.in_image(uv, z, intr))


def test_unproject_rejects_wrong_shape():
    intr = CameraIntrinsics(fx=1, fy=1, cx=0, cy=0, width=4, height=3)
    with pytest.raises(ValueError, match="depth"):
        cameras.unproject_depth(np.ones((4, 3)), intr, np.eye(4))
