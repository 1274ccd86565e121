"""PCA normals: planes give ±plane normal, oriented toward the viewpoint."""

from __future__ import annotations

import numpy as np
import pytest

from pointworld.geometry import se3
from pointworld.geometry.normals import estimate_normals


def _plane(rng, n=800, normal=(0.0, 0.0, 1.0)):
    normal = np.asarray(normal) / np.linalg.norm(normal)
    # two in-plane axes
    a = np.cross(normal, [1.0, 0, 0] if abs(normal[0]) < 0.9 else [0, 1.0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    uv = rng.uniform(-0.5, 0.5, size=(n, 2))
    return uv[:, :1] * a + uv[:, 1:] * b + 0.2 * normal, normal


def test_plane_normals_face_viewpoint(rng):
    pts, normal = _plane(rng, normal=(0.3, -0.5, 0.8))
    above = 0.2 * normal + 2.0 * normal  # viewpoint on the +normal side
    n = estimate_normals(pts, viewpoint=above)
    assert n.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(n @ normal, 1.0, atol=1e-5)
    below = 0.2 * normal - 2.0 * normal
    np.testing.assert_allclose(estimate_normals(pts, viewpoint=below) @ normal, -1.0, atol=1e-5)


def test_per_point_viewpoints(rng):
    pts, normal = _plane(rng)
    vps = np.where(np.arange(len(pts))[:, None] % 2 == 0, [0, 0, 3.0], [0, 0, -3.0])
    n = estimate_normals(pts, viewpoint=vps)
    np.testing.assert_allclose(n[::2, 2], 1.0, atol=1e-5)
    np.testing.assert_allclose(n[1::2, 2], -1.0, atol=1e-5)


def test_sphere_normals_are_radial(rng):
    d = rng.normal(size=(3000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pts = 0.5 * d
    n = estimate_normals(pts, k=20, radius=0.1, viewpoint=np.zeros(3))  # viewed from inside
    assert np.median(-(n * d).sum(1)) > 0.99  # radial, pointing inward to the viewpoint


def test_isolated_points_fall_back_to_view_direction():
    pts = np.array([[0.0, 0, 1], [5.0, 0, 1], [0, 5.0, 1]])
    vp = np.array([0.0, 0, -1])
    n = estimate_normals(pts, viewpoint=vp)
    want = vp - pts
    want /= np.linalg.norm(want, axis=1, keepdims=True)
    np.testing.assert_allclose(n, want, atol=1e-6)


def test_rotation_equivariance(rng):
    pts, _ = _plane(rng, n=300)
    pts = pts + rng.normal(scale=0.002, size=pts.shape)
    R = se3.quat_to_matrix(rng.normal(size=4))
    n1 = estimate_normals(pts, viewpoint=[0, 0, 2.0])
    n2 = estimate_normals(pts @ R.T, viewpoint=R @ [0, 0, 2.0])
    np.testing.assert_allclose(n1 @ R.T, n2, atol=1e-4)


def test_bad_inputs():
    with pytest.raises(ValueError, match="viewpoint"):
        estimate_normals(np.zeros((4, 3)), viewpoint=np.zeros((2, 3)))
    with pytest.raises(ValueError, match="points"):
        estimate_normals(np.zeros((4, 2)))
