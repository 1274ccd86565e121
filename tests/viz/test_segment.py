"""Geometric segmentation (table plane + connected components) and screen picking."""

from __future__ import annotations

import numpy as np

from pointworld.viz.segment import fit_plane, pick_on_ray, points_in_rect, project_to_screen, segment_objects


def _table_with_two_boxes(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A slightly tilted 1 cm grid table with two 5 cm cubes of 1 cm points on it; (points, truth labels)."""
    g = np.arange(-0.3, 0.3, 0.01)
    xx, yy = np.meshgrid(g, g)
    table = np.stack([xx.ravel(), yy.ravel(), 0.02 * xx.ravel()], axis=1)  # tilted: z = 0.02 x
    c = np.arange(0.0, 0.05, 0.01)
    cube = np.stack(np.meshgrid(c, c, c + 0.012), -1).reshape(-1, 3)  # starts 1.2 cm above the table
    a, b = cube + [0.05, 0.05, 0.001], cube + [-0.2, -0.1, -0.004]
    points = np.concatenate([table, a, b]) + rng.normal(scale=0.0005, size=(len(table) + 2 * len(cube), 3))
    truth = np.r_[np.full(len(table), -1), np.zeros(len(cube)), np.ones(len(cube))].astype(int)
    return points, truth


def test_plane_and_components_find_the_objects(rng):
    points, truth = _table_with_two_boxes(rng)
    normal, offset, inliers = fit_plane(points, rng=rng)
    assert np.allclose(normal, np.array([-0.02, 0, 1]) / np.hypot(0.02, 1), atol=2e-3) and abs(offset) < 2e-3
    assert inliers[truth == -1].mean() > 0.99 and not inliers[truth >= 0].any()
    seg = segment_objects(points, rng=rng)
    assert seg.num_segments == 2
    assert (seg.labels[truth == -1] == -1).all()
    # each true cube is exactly one found segment (which label is which does not matter: equal sizes)
    for k in (0, 1):
        found = np.unique(seg.labels[truth == k])
        assert len(found) == 1 and found[0] >= 0
    assert len(set(seg.labels[truth >= 0].tolist())) == 2


def test_ray_picks_the_nearest_point_it_passes():
    points = np.array([[0, 0, 0.0], [0, 0, 0.5], [0.1, 0, 0.8], [0, 0, -1.0]])
    assert pick_on_ray(points, [0, 0, 1], [0, 0, -1]) == 1  # the first point along the ray
    assert pick_on_ray(points, [0, 0, 1], [0, 0, -1], candidates=np.array([0, 2, 3])) == 0
    assert pick_on_ray(points, [0.5, 0.5, 1], [0, 0, -1]) is None
    assert pick_on_ray(points, [0, 0, -0.5], [0, 0, -1]) == 3  # points behind the origin are ignored


def test_screen_projection_of_a_camera_looking_down():
    wxyz = (0.0, 1.0, 0.0, 0.0)  # 180 deg about x: the camera's +z looks along world -z, its +y along world -y
    points = np.array([[0.1, 0.0, 0.0], [0.0, 0.2, 0.0], [0.0, 0.0, 2.0]])
    uv, front = project_to_screen(points, wxyz, (0, 0, 1), fov=np.pi / 2, aspect=2.0)
    np.testing.assert_allclose(uv[0], [0.5 + 0.5 * 0.1 / 2.0, 0.5], atol=1e-12)
    np.testing.assert_allclose(uv[1], [0.5, 0.5 - 0.5 * 0.2], atol=1e-12)  # world +y is up on the screen
    assert front.tolist() == [True, True, False]
    inside = points_in_rect(points, wxyz, (0, 0, 1), np.pi / 2, 2.0, (0.51, 0.45), (0.6, 0.55))
    assert inside.tolist() == [True, False, False]
