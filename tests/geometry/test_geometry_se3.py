"""SE(3) and rotation utilities: inverse property, quaternion round trips, torch/numpy agreement."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pointworld.geometry import se3

quats = st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1)
vec3 = st.lists(st.floats(-5, 5), min_size=3, max_size=3)


@settings(max_examples=60, deadline=None)
@given(q=quats, t=vec3)
def test_inverse_composes_to_identity(q, t):
    T = se3.make_transform(se3.quat_to_matrix(np.array(q)), np.array(t))
    Ti = se3.invert(T)
    np.testing.assert_allclose(T @ Ti, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(Ti @ T, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(Ti, np.linalg.inv(T), atol=1e-10)


@settings(max_examples=60, deadline=None)
@given(q=quats, t=vec3, p=vec3)
def test_apply_then_apply_inverse_is_identity(q, t, p):
    T = se3.make_transform(se3.quat_to_matrix(np.array(q)), np.array(t))
    pts = np.array([p, [0.0, 0.0, 0.0]])
    np.testing.assert_allclose(se3.apply(se3.invert(T), se3.apply(T, pts)), pts, atol=1e-10)


@settings(max_examples=100, deadline=None)
@given(q=quats)
def test_quaternion_matrix_round_trip(q):
    q = np.array(q) / np.linalg.norm(q)
    R = se3.quat_to_matrix(q)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    q2 = se3.matrix_to_quat(R)
    # q and -q are the same rotation; matrix_to_quat picks w >= 0.
    assert np.allclose(q2, q, atol=1e-9) or np.allclose(q2, -q, atol=1e-9)
    assert q2[0] >= 0


def test_quaternion_conventions_known_values():
    # 90 degrees about z, wxyz: x axis -> y axis.
    q = np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    np.testing.assert_allclose(se3.quat_to_matrix(q) @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(se3.quat_to_matrix(q), se3.rotation_z(np.pi / 2), atol=1e-12)
    np.testing.assert_allclose(
        se3.axis_angle_to_matrix([0, 0, 2.0], np.pi / 2), se3.rotation_z(np.pi / 2), atol=1e-12
    )
    # 180 degrees about x: Shepperd pivot on x.
    np.testing.assert_allclose(se3.matrix_to_quat(np.diag([1.0, -1, -1])), [0, 1, 0, 0], atol=1e-12)


def test_quat_multiply_matches_matrix_product(rng):
    a, b = rng.normal(size=(2, 5, 4))
    a /= np.linalg.norm(a, axis=-1, keepdims=True)
    b /= np.linalg.norm(b, axis=-1, keepdims=True)
    np.testing.assert_allclose(
        se3.quat_to_matrix(se3.quat_multiply(a, b)), se3.quat_to_matrix(a) @ se3.quat_to_matrix(b), atol=1e-12
    )


def test_torch_variants_match_numpy(rng):
    q = rng.normal(size=(6, 4))
    t = rng.normal(size=(6, 3))
    angle = rng.uniform(-3, 3, size=6)
    axis = rng.normal(size=(6, 3))
    R = se3.quat_to_matrix(q)
    Rt = se3.quat_to_matrix_torch(torch.from_numpy(q))
    np.testing.assert_allclose(Rt.numpy(), R, atol=1e-12)
    T = se3.make_transform(R, t)
    Tt = se3.make_transform_torch(Rt, torch.from_numpy(t))
    np.testing.assert_allclose(Tt.numpy(), T, atol=1e-12)
    np.testing.assert_allclose(se3.invert_torch(Tt).numpy(), se3.invert(T), atol=1e-12)
    pts = rng.normal(size=(4, 3))
    np.testing.assert_allclose(
        se3.apply_torch(Tt[0], torch.from_numpy(pts)).numpy(), se3.apply(T[0], pts), atol=1e-12
    )
    np.testing.assert_allclose(
        se3.axis_angle_to_matrix_torch(torch.from_numpy(axis), torch.from_numpy(angle)).numpy(),
        se3.axis_angle_to_matrix(axis, angle),
        atol=1e-12,
    )
    np.testing.assert_allclose(
        se3.rotation_z_torch(torch.from_numpy(angle)).numpy(), se3.rotation_z(angle), atol=1e-12
    )


def test_make_transform_rejects_bad_shapes():
    with pytest.raises(ValueError, match="make_transform"):
        se3.make_transform(np.eye(3), np.zeros(2))
