"""SGBM depth against exact synthetic truth: a textured fronto-parallel plane; a textured strip in front of
a textured wall, seen from the left and from the right camera; the edge fix on a textured square in front of
a textured plane."""

import cv2
import numpy as np
import pytest

from pointworld.annotate.depth import (
    StereoConfig,
    edge_fix_disparity,
    sanitize_depth,
    sgbm_disparity,
    sized_for,
    stereo_depth,
    stereo_depth_right,
)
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


def _strip_scene(h: int, w: int, f: float, b: float, z_fg: float, z_bg: float, x_fg: tuple[float, float]):
    """A rectified pair of a textured vertical strip (x in x_fg m, depth z_fg) in front of a textured wall
    (depth z_bg), both cameras sharing intrinsics, the right one at +b along x. Returns left, right (h, w, 3)
    uint8, the true depth (h, w) of each camera and the intrinsics. Textures live on the surfaces (sampled
    every 2 mm in x, about a third of a pixel's footprint), so each camera sees them where its rays hit."""
    rng = np.random.default_rng(3)
    res = 0.002
    x_lo = -1.4  # world x range covered by both textures (m): wider than either camera's view of the wall
    n = int(round(3.0 / res))
    tex_bg, tex_fg = texture(rng, h, n).astype(np.float32), texture(rng, h, n).astype(np.float32)
    cx = (w - 1) / 2
    u = np.arange(w, dtype=np.float64)

    def view(cam_x: float):
        x_hit_fg = cam_x + (u - cx) * z_fg / f
        on_fg = (x_hit_fg >= x_fg[0]) & (x_hit_fg <= x_fg[1])
        x_hit = np.where(on_fg, x_hit_fg, cam_x + (u - cx) * z_bg / f)
        s = (x_hit - x_lo) / res
        i0 = np.floor(s).astype(int)
        a = (s - i0)[None, :, None]
        img = np.where(on_fg[None, :, None], (1 - a) * tex_fg[:, i0] + a * tex_fg[:, i0 + 1],
                       (1 - a) * tex_bg[:, i0] + a * tex_bg[:, i0 + 1])
        depth = np.broadcast_to(np.where(on_fg, z_fg, z_bg), (h, w)).astype(np.float32)
        return img.round().astype(np.uint8), depth

    (left, d_left), (right, d_right) = view(0.0), view(b)
    return left, right, d_left, d_right, CameraIntrinsics(f, f, cx, (h - 1) / 2, w, h)


def test_right_referenced_depth_matches_the_right_camera():
    """The strip (0.8 m, 18 px disparity) sits 18 px further left in the right image than in the left one:
    the right-referenced map must show it where the right camera does (the left map's silhouette would
    disagree on ~18 columns per row)."""
    h, w, f, b = 90, 200, 120.0, 0.12
    left, right, d_left, d_right, intr = _strip_scene(h, w, f, b, 0.8, 1.5, (-0.05, 0.05))
    cfg = StereoConfig(num_disparities=32)
    depth_r, valid_r = stereo_depth_right(left, right, intr, b, cfg)
    depth_l, valid_l = stereo_depth(left, right, intr, b, cfg)
    rows = slice(10, -10)
    for depth, valid, truth in ((depth_r, valid_r, d_right), (depth_l, valid_l, d_left)):
        # within 0.75 px of the true disparity (the wall's 9.6 px carry SGBM's few-tenths sub-pixel bias)
        disp = np.where(valid, f * b / np.maximum(depth, 1e-6), 0.0)[rows]
        good = valid[rows] & (np.abs(disp - f * b / truth[rows]) < 0.75)
        assert good[:, 40:-40].mean() > 0.9
        # the strip's pixels in this camera: nearly all valid and at the strip's depth
        fg = truth[rows] < 1.0
        assert good[fg].mean() > 0.9
    # the two maps see the strip at different columns: read against the other camera's truth, they fail
    wrong = valid_r[rows] & (d_left[rows] < 1.0) & (d_right[rows] > 1.0)
    assert wrong.sum() > 0 and (depth_r[rows][wrong] > 1.2).mean() > 0.9
    # mirrored validity: the right map loses its right border (no match beyond it), not its left
    assert valid_r[rows, :30].mean() > 0.9 and valid_l[rows, -30:].mean() > 0.9


def test_right_referenced_depth_rejects_a_bad_pair():
    intr = CameraIntrinsics(10, 10, 4.5, 4.5, 10, 10)
    with pytest.raises(ValueError, match="left/right"):
        stereo_depth_right(np.zeros((10, 10, 3), np.uint8), np.zeros((10, 12, 3), np.uint8), intr, 0.1)
    with pytest.raises(ValueError, match="baseline"):
        stereo_depth_right(np.zeros((10, 10, 3), np.uint8), np.zeros((10, 10, 3), np.uint8), intr, 0.0)


def test_stereo_modes():
    """Every aggregation mode finds the plane; an unknown one is named in the error."""
    h, w, f, b = 60, 120, 120.0, 0.12
    left, right, _, _, intr = _strip_scene(h, w, f, b, 1.2, 1.2, (10.0, 10.1))  # the strip out of view: a wall
    for mode in ("sgbm_3way", "sgbm", "hh", "hh4"):
        depth, valid = stereo_depth(left, right, intr, b, StereoConfig(num_disparities=32, mode=mode))
        core = valid[10:-10, 40:-10]
        assert core.mean() > 0.9, mode
        assert np.median(np.abs(depth[10:-10, 40:-10][core] - 1.2)) < 0.03, mode
    with pytest.raises(ValueError, match="mode: expected one of"):
        stereo_depth(left, right, intr, b, StereoConfig(num_disparities=32, mode="census"))


def test_disparity_range_is_sized_from_the_camera():
    """The default range reaches min_depth (0.25 m) whatever the resolution: a strip at 0.3 m (48 px of
    disparity at fx 120) is found with the default config (64 disparities), and missed by a fixed range that
    stops at 0.45 m."""
    cam320 = CameraIntrinsics(175.0, 175.0, 159.5, 89.5, 320, 180)
    cam640 = CameraIntrinsics(350.0, 350.0, 319.5, 179.5, 640, 360)
    assert sized_for(StereoConfig(), cam320, 0.12).num_disparities == 96
    assert sized_for(StereoConfig(), cam640, 0.12).num_disparities == 176
    assert sized_for(StereoConfig(num_disparities=48), cam640, 0.12).num_disparities == 48
    h, w, f, b = 60, 200, 120.0, 0.12
    left, right, d_left, _, intr = _strip_scene(h, w, f, b, 0.3, 1.2, (-0.06, 0.06))
    strip = (d_left < 1.0)[10:-10]
    for cfg, found in ((StereoConfig(), True), (StereoConfig(num_disparities=32), False)):
        depth, valid = stereo_depth(left, right, intr, b, cfg)
        near = valid[10:-10] & (np.abs(depth[10:-10] - 0.3) < 0.01)
        assert (near[strip].mean() > 0.9) == found, cfg.num_disparities
    with pytest.raises(ValueError, match="num_disparities: None"):
        sgbm_disparity(left, right, StereoConfig())
    with pytest.raises(ValueError, match="min_depth"):
        stereo_depth(left, right, intr, b, StereoConfig(min_depth=0.0))


def _square_scene(h: int, w: int, d_fg: float, d_bg: float, box: tuple[int, int, int, int], seed: int):
    """A rectified pair of a textured square (rows box[0]:box[1], left-image columns box[2]:box[3], disparity
    d_fg) in front of a textured plane (disparity d_bg), rendered by shifting each surface's texture by its
    disparity (a left pixel u shows at u - d in the right image; linear interpolation for the sub-pixel part).
    Returns left, right (h, w, 3) uint8, the exact left disparity (h, w) and the square's mask (h, w)."""
    rng = np.random.default_rng(seed)
    pad = 40
    tex_bg, tex_fg = (texture(rng, h, w + 2 * pad).astype(np.float32) for _ in range(2))
    y0, y1, x0, x1 = box

    def sample(tex, u):  # texture columns indexed by left-image column u
        s = u + pad
        i0 = np.floor(s).astype(int)
        a = (s - i0)[None, :, None]
        return (1 - a) * tex[:, i0] + a * tex[:, i0 + 1]

    x = np.arange(w, dtype=np.float64)
    rows = ((np.arange(h) >= y0) & (np.arange(h) < y1))[:, None]
    on_left = rows & ((x >= x0) & (x < x1))[None, :]
    on_right = rows & ((x + d_fg >= x0) & (x + d_fg < x1))[None, :]  # right column x shows left column x + d
    left = np.where(on_left[..., None], sample(tex_fg, x), sample(tex_bg, x))
    right = np.where(on_right[..., None], sample(tex_fg, x + d_fg), sample(tex_bg, x + d_bg))
    disparity = np.where(on_left, d_fg, d_bg).astype(np.float32)
    return left.round().astype(np.uint8), right.round().astype(np.uint8), disparity, on_left


@pytest.mark.parametrize("seed", [5, 6])
def test_edge_fix_shrinks_the_fattening_band(seed):
    """SGBM's 5x5 block straddles the square's edge, so disparities within a few pixels of it are off (the
    square's spread onto the plane, the plane's pulled into the square). edge_fix re-decides them with
    one-sided 3x3 windows: measured against the exact disparity, the gross errors (> 1 px) within 3 px of
    the silhouette nearly vanish and the mean error there drops several-fold."""
    h, w = 100, 200
    left, right, truth, square = _square_scene(h, w, 20.4, 10.3, (30, 70, 100, 150), seed)
    k = np.ones((7, 7), np.uint8)
    band = (cv2.dilate(square.astype(np.uint8), k) > 0) & ~(cv2.erode(square.astype(np.uint8), k) > 0)
    band[:, :40] = False  # SGBM matches nothing in the first num_disparities columns
    stats = {}
    for fix in (False, True):
        disp = sgbm_disparity(left, right, StereoConfig(num_disparities=32, edge_fix=fix))
        ok = band & (disp > 0)
        err = np.abs(disp - truth)[ok]
        stats[fix] = dict(gross=int((err > 1.0).sum()), mean=float(err.mean()), valid=ok.sum() / band.sum())
    assert stats[False]["gross"] > 30  # the band the fix is for exists
    assert stats[True]["gross"] <= 0.1 * stats[False]["gross"]
    assert stats[True]["mean"] < 0.3 * stats[False]["mean"]
    assert stats[True]["mean"] < 0.2  # px
    assert stats[True]["valid"] > 0.8  # it re-decides, it does not just drop the band


def test_edge_fix_is_off_by_default_and_local():
    """The default is SGBM's own disparity, untouched; with the fix, pixels farther than edge_radius from any
    disparity jump or invalid pixel of SGBM's map keep it."""
    left, right, truth, square = _square_scene(100, 200, 20.4, 10.3, (30, 70, 100, 150), 5)
    assert StereoConfig().edge_fix is False
    b = StereoConfig().block_size
    raw = cv2.StereoSGBM_create(
        minDisparity=0, numDisparities=32, blockSize=b, P1=8 * 3 * b * b, P2=32 * 3 * b * b, disp12MaxDiff=1,
        uniquenessRatio=10, speckleWindowSize=100, speckleRange=2, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    ).compute(left, right).astype(np.float32) / 16.0
    default = sgbm_disparity(left, right, StereoConfig(num_disparities=32))
    np.testing.assert_array_equal(default, raw)
    fixed = sgbm_disparity(left, right, StereoConfig(num_disparities=32, edge_fix=True))
    jump = default <= 0
    jump[:, 1:] |= np.abs(np.diff(default, axis=1)) > StereoConfig().edge_jump
    jump[1:] |= np.abs(np.diff(default, axis=0)) > StereoConfig().edge_jump
    far = ~(cv2.dilate(jump.astype(np.uint8), np.ones((11, 11), np.uint8)) > 0)
    assert far.mean() > 0.5
    np.testing.assert_array_equal(fixed[far], default[far])
    # through stereo_depth as well (the path the pipeline takes)
    intr = CameraIntrinsics(120.0, 120.0, 99.5, 49.5, 200, 100)
    d_fix, v_fix = stereo_depth(left, right, intr, 0.12, StereoConfig(num_disparities=32, edge_fix=True))
    np.testing.assert_allclose(d_fix[v_fix], 120.0 * 0.12 / fixed[v_fix], rtol=1e-5)
    with pytest.raises(ValueError, match="edge_radius"):
        edge_fix_disparity(left, right, default, StereoConfig(edge_radius=0))
