"""Surface sampling: deterministic per seed, area-weighted, unit normals on the real gripper meshes."""

from __future__ import annotations

import numpy as np

from pointworld.robots import get_embodiment
from pointworld.robots.surface import sample_link_surfaces, sample_triangles


def test_two_triangles_sampled_by_area():
    # Triangle 0 has area 0.5, triangle 1 (in the z = 1 plane, scaled by 3) has area 4.5: a 1:9 split.
    verts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [3, 0, 1], [0, 3, 1]], dtype=np.float64)
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    points, normals, tri = sample_triangles(verts, faces, 20_000, np.random.default_rng(0))
    frac = (tri == 1).mean()
    assert abs(frac - 0.9) < 0.01
    # Points lie on their triangle, normals are the triangle's unit normal.
    assert np.allclose(points[tri == 0, 2], 0) and np.allclose(points[tri == 1, 2], 1)
    assert (points[:, :2] >= -1e-12).all() and (points[tri == 1, :2].sum(1) <= 3 + 1e-9).all()
    assert np.allclose(normals, [0, 0, 1])
    # Uniform inside the triangle: the mean is the centroid.
    assert np.allclose(points[tri == 1].mean(0), [1, 1, 1], atol=0.03)


def test_gripper_sample_deterministic_and_unit_normals():
    emb = get_embodiment("free_2f85")
    a = sample_link_surfaces(emb.model, emb.gripper_links, 500, np.random.default_rng(7))
    b = sample_link_surfaces(emb.model, emb.gripper_links, 500, np.random.default_rng(7))
    c = sample_link_surfaces(emb.model, emb.gripper_links, 500, np.random.default_rng(8))
    assert a.points.tobytes() == b.points.tobytes() and (a.body == b.body).all()
    assert not np.allclose(a.points, c.points)
    assert np.allclose(np.linalg.norm(a.normals, axis=1), 1)
    # Every gripper link gets points; points stay within a few cm of their link origin.
    names = {emb.model.body(int(i)).name for i in np.unique(a.body)}
    assert names == set(emb.gripper_links)
    assert np.linalg.norm(a.points, axis=1).max() < 0.12


def test_embodiment_surface_caps_at_500_points():
    emb = get_embodiment("droid_panda_2f85")
    sample = emb.surface()
    assert sample.num_points == 500
    assert {emb.model.body(int(i)).name for i in np.unique(sample.body)} <= set(emb.gripper_links)
