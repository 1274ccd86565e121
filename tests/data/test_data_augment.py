"""Table 1 augmentations: geometric maps and chromatic changes."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pointworld.config import PreprocessConfig
from pointworld.data.augment import GeometricAugmentation, augment_colors, auto_contrast, sample_geometric


def test_geometric_maps_by_hand():
    geo = GeometricAugmentation(yaw=np.pi / 2, scale=2.0, reflection="x")
    # yaw 90°: x -> y; scale 2; reflect across the x-axis: y -> -y
    np.testing.assert_allclose(geo.apply_points(np.array([[1.0, 0, 0]])), [[0, -2.0, 0]], atol=1e-6)
    np.testing.assert_allclose(geo.apply_points(np.array([[0, 0, 1.0]])), [[0, 0, 2.0]], atol=1e-6)
    np.testing.assert_allclose(geo.apply_normals(np.array([[1.0, 0, 0]])), [[0, -1.0, 0]], atol=1e-6)
    geo_y = GeometricAugmentation(yaw=0.0, scale=1.0, reflection="y")
    np.testing.assert_allclose(geo_y.apply_points(np.array([[1.0, 2, 3]])), [[-1.0, 2, 3]])


def test_normals_stay_normal_to_transformed_surfaces(rng):
    # a plane through the origin with normal n; tangent vectors map by A, normals by F Rz
    n = rng.normal(size=3)
    n /= np.linalg.norm(n)
    tangent = np.cross(n, rng.normal(size=3))
    for reflection in ("none", "x", "y"):
        geo = GeometricAugmentation(yaw=0.7, scale=1.08, reflection=reflection)
        n2 = geo.apply_normals(n[None])[0]
        t2 = geo.apply_points(tangent[None])[0]
        assert abs(n2 @ t2) < 1e-5
        assert np.linalg.norm(n2) == pytest.approx(1.0, abs=1e-6)


def test_sample_geometric_ranges_and_probabilities():
    cfg = PreprocessConfig()
    rng = np.random.default_rng(3)
    samples = [sample_geometric(rng, cfg) for _ in range(400)]
    yaws = np.array([s.yaw for s in samples])
    scales = np.array([s.scale for s in samples])
    assert yaws.min() >= -np.pi and yaws.max() <= np.pi and yaws.std() > 1.5
    assert scales.min() >= 0.9 and scales.max() <= 1.1
    reflected = np.mean([s.reflection != "none" for s in samples])
    assert 0.4 < reflected < 0.6
    never = dataclasses.replace(cfg, reflect_prob=0.0)
    assert all(sample_geometric(rng, never).reflection == "none" for _ in range(20))


def test_auto_contrast_known_values():
    colors = np.array([[0.2, 0.5, 0.3], [0.6, 0.5, 0.7], [0.4, 0.5, 0.5]])
    full = auto_contrast(colors, 1.0)
    np.testing.assert_allclose(full[:, 0], [0.0, 1.0, 0.5])
    np.testing.assert_allclose(full[:, 1], 0.5)  # flat channel untouched
    np.testing.assert_allclose(auto_contrast(colors, 0.2), 0.8 * colors + 0.2 * full)


def test_augment_colors_probabilities_and_ranges(rng):
    colors = rng.uniform(0, 1, size=(2000, 3)).astype(np.float32)
    off = PreprocessConfig(autocontrast_prob=0.0, color_translate_prob=0.0, color_jitter_prob=0.0)
    np.testing.assert_array_equal(augment_colors(colors, rng, off), colors)
    shift_only = dataclasses.replace(off, color_translate_prob=1.0)
    out = augment_colors(np.full((10, 3), 0.5, np.float32), rng, shift_only)
    delta = out - 0.5
    assert np.allclose(delta, delta[0]) and np.abs(delta).max() <= 0.02 + 1e-6  # one global offset
    jitter_only = dataclasses.replace(off, color_jitter_prob=1.0)
    noise = augment_colors(np.full((20000, 3), 0.5, np.float32), rng, jitter_only) - 0.5
    assert noise.std() == pytest.approx(0.02, rel=0.05)
    strong = PreprocessConfig(autocontrast_prob=1.0, color_translate_ratio=0.5, color_jitter_std=0.5)
    out = augment_colors(colors, rng, strong)
    assert out.dtype == np.float32 and out.min() >= 0.0 and out.max() <= 1.0
