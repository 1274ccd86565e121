"""Factorized flows without rendering: flex surfaces, barycentric tracking, body tracking, depth tests, normals."""

from __future__ import annotations

import mujoco
import numpy as np

from pointworld.sim.flows import (
    PointAssignment,
    assign_flex_points,
    depth_image_normals,
    depth_visibility,
    flex_surface_triangles,
    rebuild_trajectories,
)
from pointworld.types import CameraIntrinsics


def _rot(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def test_surface_of_a_3d_flex_cube_is_its_twelve_boundary_triangles():
    xml = """<mujoco><worldbody><flexcomp name="c" type="grid" count="2 2 2" spacing="0.1 0.1 0.1" dim="3"
             radius="0.001" mass="0.1"><edge equality="true"/></flexcomp></worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    tris = flex_surface_triangles(model, 0)
    verts = data.flexvert_xpos
    lo, hi = verts.min(0), verts.max(0)
    assert tris.shape == (12, 3)
    # Each boundary triangle lies in one face plane of the cube (a min or max coordinate shared by its vertices).
    faces = set()
    for tri in tris:
        p = verts[tri]
        on = [(k, side) for k in range(3) for side, b in ((0, lo[k]), (1, hi[k])) if np.allclose(p[:, k], b)]
        assert len(on) == 1
        faces.add(on[0])
    assert len(faces) == 6


def test_flex_points_follow_a_moving_deforming_triangle_mesh(rng):
    # Two triangles forming a square patch; points on it (with a normal offset, like a shell's thickness).
    V0 = np.array([[0, 0, 0], [0.1, 0, 0], [0.1, 0.1, 0], [0, 0.1, 0]], float)
    tris = np.array([[0, 1, 2], [0, 2, 3]])
    w = rng.dirichlet(np.ones(3), size=50)
    which = rng.integers(0, 2, 50)
    off = rng.uniform(-0.003, 0.003, 50)
    pts = np.einsum("nk,nkj->nj", w, V0[tris[which]]) + off[:, None] * np.array([0, 0, 1.0])
    ids, weights, offsets = assign_flex_points(pts, tris, V0)
    assign = PointAssignment(np.full(50, -1), np.zeros((50, 3)), ids, weights, offsets)
    # Move the vertices: lift one corner (a fold), then rotate and translate the whole patch.
    T = 3
    lifted = V0 + [[0, 0, 0], [0, 0, 0], [0, 0, 0.05], [0, 0, 0]]
    V = np.stack([V0, lifted, V0 @ _rot([1, 2, 3], 0.7).T + [0.2, 0, 0.1]])
    flows = rebuild_trajectories(assign, np.zeros((T, 1, 3)), np.zeros((T, 1, 3, 3)), V)
    np.testing.assert_allclose(flows[0], pts, atol=1e-9)
    # Independent expectation: the same barycentric combination of the moved triangle + offset along its normal.
    for t in range(T):
        tri = V[t][tris[which]]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        expect = np.einsum("nk,nkj->nj", w, tri) + off[:, None] * n
        np.testing.assert_allclose(flows[t], expect, atol=1e-9)
    assert np.linalg.norm(flows[2] - flows[0], axis=1).min() > 0.05


def test_body_points_follow_the_body_pose(rng):
    local = rng.normal(size=(20, 3)) * 0.05
    body = np.array([1] * 10 + [2] * 10)
    T = 4
    pos = rng.normal(size=(T, 3, 3))
    mat = np.stack([np.stack([_rot(rng.normal(size=3), rng.uniform(0, 3)) for _ in range(3)]) for _ in range(T)])
    assign = PointAssignment(body, local, np.full((20, 3), -1), np.zeros((20, 3)), np.zeros(20))
    flows = rebuild_trajectories(assign, pos, mat, np.zeros((T, 0, 3)))
    for t in range(T):
        for i in range(20):
            np.testing.assert_allclose(flows[t, i], mat[t, body[i]] @ local[i] + pos[t, body[i]], atol=1e-12)


def _camera():
    K = CameraIntrinsics(100.0, 100.0, 31.5, 23.5, 64, 48)
    return K, np.eye(4)  # camera at the origin looking down +z (OpenCV)


def test_depth_visibility_flags_occluded_and_out_of_view_points():
    K, T = _camera()
    depth = np.full((48, 64), 1.0, np.float32)
    depth[10:30, 10:30] = 0.5  # an occluder in front of part of the wall
    depth[40:, 50:] = 0.0  # no surface rendered here
    # Wall points at z = 1 behind the occluder, in the open, where nothing is rendered, and outside the image.
    def at(u, v, z):
        return [(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z]
    pts = np.array([at(20, 20, 1.0), at(45, 10, 1.0), at(20, 20, 0.5), at(60, 45, 1.0), at(200, 20, 1.0),
                    at(45, 10, 1.004), at(45, 10, 1.02)])
    vis = depth_visibility(pts, depth, K, T, tol=0.005)
    assert vis.tolist() == [False, True, True, False, False, True, False]


def test_depth_image_normals_of_a_tilted_plane_face_the_camera():
    K, T = _camera()
    v, u = np.mgrid[0:48, 0:64].astype(float)
    # Plane z = 1 + 0.5 x (tilted about y): back-project each pixel onto it.
    rx, ry = (u - K.cx) / K.fx, (v - K.cy) / K.fy
    z = 1.0 / (1.0 - 0.5 * rx)
    P = np.stack([rx * z, ry * z, z], -1)
    n = depth_image_normals(P, np.ones((48, 64), bool), np.zeros((48, 64), int), np.zeros(3))
    expect = np.array([0.5, 0.0, -1.0]) / np.linalg.norm([0.5, 0.0, -1.0])  # towards the camera (-z side)
    np.testing.assert_allclose(n.reshape(-1, 3), np.broadcast_to(expect, (48 * 64, 3)), atol=1e-5)
