"""Lifting, DBSCAN outlier removal and normals against hand-made truth."""

import numpy as np

from pointworld.annotate.postprocess import PostConfig, dbscan_outliers, lift_tracks, normals_over_time
from pointworld.types import CameraIntrinsics


def test_lift_constant_depth_plane_is_exact():
    intr = CameraIntrinsics(50.0, 50.0, 19.5, 14.5, 40, 30)
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 3.0]
    depth = np.full((3, 30, 40), 2.0, np.float32)
    valid = np.ones(depth.shape, bool)
    valid[2, 10, 20] = False
    uv = np.array([[[19.5, 14.5], [20.0, 10.0]]] * 3, np.float32)
    vis = np.ones((3, 2), bool)
    pos, v = lift_tracks(uv, vis, depth, valid, intr, T)
    np.testing.assert_allclose(pos[0, 0], [1.0, 2.0, 5.0])
    np.testing.assert_allclose(pos[0, 1], [1.0 + 0.5 * 2 / 50, 2.0 - 4.5 * 2 / 50, 5.0], atol=1e-6)
    assert v[:, 0].all() and v[:2, 1].all() and not v[2, 1]  # no depth at frame 2
    np.testing.assert_array_equal(pos[2, 1], pos[1, 1])  # held


def test_dbscan_drops_planted_outliers():
    rng = np.random.default_rng(0)
    g = np.stack(np.meshgrid(np.arange(20), np.arange(20)), -1).reshape(-1, 2) * 0.01
    plane = np.c_[g, np.zeros(len(g))]  # 1 cm grid: dense at both radii
    flying = rng.uniform(1.0, 2.0, (8, 3))  # isolated points far from everything
    T = 5
    pos = np.stack([np.concatenate([plane + [0.01 * t, 0, 0], flying]) for t in range(T)])
    vis = np.ones(pos.shape[:2], bool)
    # a point that is an outlier in only one frame of five (20 %, not more) stays
    pos[2, 0] = [5.0, 5.0, 5.0]
    out = dbscan_outliers(pos, vis, PostConfig())
    assert out[len(plane):].all()
    assert not out[:len(plane)].any()


def test_normals_face_the_camera_and_stay_consistent():
    g = np.stack(np.meshgrid(np.linspace(-0.1, 0.1, 15), np.linspace(-0.1, 0.1, 15)), -1).reshape(-1, 2)
    plane = np.c_[g, np.zeros(len(g))]
    pos = np.stack([plane, plane])
    vis = np.ones((2, len(plane)), bool)
    n = normals_over_time(pos, vis, np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(n[0], np.tile([0, 0, 1.0], (len(plane), 1)), atol=1e-5)
    # frame 1 seen from below orients the per-frame normals to -z; temporal consistency flips them back
    n2 = normals_over_time(pos, vis, np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]))
    np.testing.assert_allclose(n2[1], np.tile([0, 0, 1.0], (len(plane), 1)), atol=1e-5)
