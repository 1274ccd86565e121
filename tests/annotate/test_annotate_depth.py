"""SGBM depth against exact synthetic truth: a textured fronto-parallel plane."""

import numpy as np
import pytest

from pointworld.annotate.depth import StereoConfig, sanitize_depth, stereo_depth
from pointworld.types import CameraIntrinsics
from tests.annotate.helpers import texture


@pytest.mark.parametrize("depth_m", [0.8, 1.5])
def test_sgbm_plane_depth(depth_m):
    h, w, f, b = 90, 160, 120.0, 0.12
    disparity = f * b / depth_m  # 18 px at 0.8 m, 9.6 px at 1.5 m
    wide = texture(np.random.default_rng(0), h, w + 40)
    x = np.arange(w, dtype=np.float32)
    # right image: the left one shifted by the (sub-pixel) disparity, by linear interpolation
    left = wide[:, 20 : 20 + w]
    src = x + 20 + disparity  # a left pixel u shows in the right image at u - disparity
    i0 = np.floor(src).astype(int)
    a = (src - i0)[None, :, None]
    right = ((1 - a) * wide[:, i0] + a * wide[:, i0 + 1]).round().astype(np.uint8)
    intr = CameraIntrinsics(f, f, (w - 1) / 2, (h - 1) / 2, w, h)
    depth, valid = stereo_depth(left, right, intr, b, StereoConfig(num_disparities=32))
    core = valid[10:-10, 40:-10]
    assert core.mean() > 0.9
    d_est = f * b / depth[10:-10, 40:-10][core]
    # semi-global matching is good to a fraction of a pixel (sub-pixel bias of a few tenths at worst)
    assert np.median(np.abs(d_est - disparity)) < 0.35
    assert np.percentile(np.abs(d_est - disparity), 90) < 0.6
    assert not valid[:, :5].any() or np.median(np.abs(depth[:, :5][valid[:, :5]] - depth_m)) < 0.05


def test_sanitize_clamps_to_trusted_range():
    d, v = sanitize_depth(np.array([[0.0, 0.5, 3.9, 4.2, np.inf, np.nan]]))
    assert v.tolist() == [[False, True, True, False, False, False]]
    assert d.tolist()[0][3:] == [0.0, 0.0, 0.0]


def test_bad_pair():
    intr = CameraIntrinsics(10, 10, 4.5, 4.5, 10, 10)
    with pytest.raises(ValueError, match="left/right"):
        stereo_depth(np.zeros((10, 10, 3), np.uint8), np.zeros((10, 12, 3), np.uint8), intr, 0.1)
    with pytest.raises(ValueError, match="baseline"):
        stereo_depth(np.zeros((10, 10, 3), np.uint8), np.zeros((10, 10, 3), np.uint8), intr, 0.0)
