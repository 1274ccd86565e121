"""Metric depth from a rectified stereo pair (A.5.1): OpenCV semi-global matching by default,
FoundationStereo through `pointworld.annotate.adapters` when its weights are available.

Depth z = fx * baseline / disparity. Depth is sanitised as in A.5.1: values outside the trusted range
[0, 4] m are dropped, giving a per-pixel validity mask that later becomes each point's depth-valid flag.
SGBM also fails where the left-right consistency check or the uniqueness test reject a match; those
pixels are invalid too. StereoConfig.edge_fix (off by default) re-decides the disparity near depth edges
with one-sided matching windows (`edge_fix_disparity`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import cv2
import numpy as np

from pointworld.types import CameraIntrinsics

TRUSTED_RANGE = (0.0, 4.0)
"""A.5.1: depth outside [0, 4] m is untrusted."""


@dataclass(frozen=True)
class StereoConfig:
    """Semi-global matching settings (OpenCV StereoSGBM)."""

    num_disparities: int | None = None
    """Disparity search range in pixels (a multiple of 16): the nearest depth SGBM sees is fx * baseline / this.
    None sizes it per camera (`sized_for`): the smallest multiple of 16 that reaches `min_depth`. A fixed range
    is right for one resolution only: 96 covers 0.22 m on a 320-pixel-wide DROID-like camera (fx ~175, 12 cm
    baseline) but stops at 0.44 m at 640 pixels, above the refinement's trusted 0.3 m."""
    min_depth: float = 0.25
    """Nearest depth (m) the per-camera disparity range reaches (num_disparities None); below the refinement's
    trusted 0.3 m: 96 disparities on the simulated episodes' cameras at 320 x 180, 160-192 at 640 x 360."""
    block_size: int = 5
    """Matching window (odd)."""
    uniqueness: int = 10
    """Percent margin by which the best match must beat the second best."""
    speckle_window: int = 100
    """Largest connected blob (pixels) treated as a speckle and removed."""
    speckle_range: int = 2
    """Disparity variation (pixels) within a blob."""
    lr_max_diff: int = 1
    """Largest left-right disparity disagreement (pixels)."""
    max_depth: float = TRUSTED_RANGE[1]
    """Depth beyond this (m) is invalid (A.5.1)."""
    mode: str = "sgbm_3way"
    """OpenCV's path aggregation: 'sgbm_3way' (the fast default), 'sgbm' (5 paths), 'hh' (8 paths, full
    DP) or 'hh4'. 'hh' is ~3x slower here; on 15 held-out sim episodes its refined extrinsics were no
    better (28 of 30 cameras within 5 mm / 0.5 deg either way, different misses)."""
    edge_fix: bool = False
    """Re-decide SGBM's disparity near depth edges (`edge_fix_disparity`): its block window straddles an
    edge, so disparities within a few pixels of it mix both sides (the foreground fattens onto the
    background, the foreground's own edge pixels are biased), and textureless regions are filled with a
    neighbour's disparity. Adds ~1.5x SGBM's time. Off, as measured on 15 held-out sim episodes (seeds 221-223,
    231-236, 241-246): it lowers the depth error within 3 px of the robot's edges (mean |error| 19-23 ->
    11-14 mm on 232, 236, 223) and fixes SGBM's two extrinsic misses (232 ext2 6.12 -> 3.93 mm, 236 ext1
    0.516 -> 0.165 deg; median 2.62 -> 1.92 mm) but makes others: 27 of 30 cameras within 5 mm / 0.5 deg
    instead of 28 (223 ext1 0.58 deg, 243 ext1 0.60 deg, 242 ext1 15.7 mm, the last one Gauss-Newton stopping
    short at 30 steps; 28 of 30 with 100 steps). Seeds 251-253 stay 6 of 6. It removes the up/down bias of
    the robot's edge depth and the spill onto the background, not a left/right one that no window shape
    changed (likely the two views' different foreshortening near the robot's limbs)."""
    edge_radius: int = 4
    """Pixels within this many pixels (Chebyshev) of a jump or an invalid pixel are re-decided; the
    candidates are the largest and smallest valid disparity within that window."""
    edge_jump: float = 1.5
    """A disparity step (px) above this between 4-neighbours counts as a jump."""
    edge_margin: float = 0.15
    """A candidate must cost below (1 - margin) x the other to win; neither winning leaves the pixel invalid."""
    edge_max_cost: float = 12.0
    """Largest mean absolute colour difference (0-255 per channel) of the winning window; above it (e.g. a
    half-occluded pixel, which has no match at all) the pixel is invalid."""
    edge_refit: bool = True
    """Re-fit each kept or switched band pixel's disparity (within about +-1.5 px) to the minimum of the
    colour SSD of its one-sided 3x3 window."""
    edge_min_texture: float = 1.0
    """A pixel none of whose nine containing 3x3 windows has a mean horizontal colour gradient (0-255 per
    channel) above this is invalid: nothing there can be matched, and SGBM's smoothness fills such regions
    with a neighbour's disparity (the sim's black void takes the robot's depth up to its silhouette).
    0 turns the test off."""


_MODES = {"sgbm_3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY, "sgbm": cv2.STEREO_SGBM_MODE_SGBM,
          "hh": cv2.STEREO_SGBM_MODE_HH, "hh4": cv2.STEREO_SGBM_MODE_HH4}


def _matcher(cfg: StereoConfig) -> cv2.StereoSGBM:
    if cfg.mode not in _MODES:
        raise ValueError(f"mode: expected one of {sorted(_MODES)}, got {cfg.mode!r}")
    b = cfg.block_size
    return cv2.StereoSGBM_create(
        minDisparity=0, numDisparities=cfg.num_disparities, blockSize=b, P1=8 * 3 * b * b, P2=32 * 3 * b * b,
        disp12MaxDiff=cfg.lr_max_diff, uniquenessRatio=cfg.uniqueness, speckleWindowSize=cfg.speckle_window,
        speckleRange=cfg.speckle_range, mode=_MODES[cfg.mode],
    )


def sized_for(cfg: StereoConfig, intrinsics: CameraIntrinsics, baseline: float) -> StereoConfig:
    """cfg with num_disparities fixed for this camera: as given, or (None) the smallest multiple of 16 whose
    nearest depth fx * baseline / num_disparities is at most cfg.min_depth."""
    if cfg.num_disparities is not None:
        return cfg
    if not cfg.min_depth > 0:
        raise ValueError(f"min_depth: expected a positive nearest depth in metres, got {cfg.min_depth}")
    n = 16 * max(1, math.ceil(intrinsics.fx * baseline / cfg.min_depth / 16))
    return dataclasses.replace(cfg, num_disparities=n)


def sgbm_disparity(left: np.ndarray, right: np.ndarray, cfg: StereoConfig) -> np.ndarray:
    """(H, W) float32 disparity in pixels of a rectified pair (H, W, 3) uint8; <= 0 where no match.
    cfg.num_disparities must be set (stereo_depth sizes a None one from the camera)."""
    if cfg.num_disparities is None:
        raise ValueError("num_disparities: None means 'sized from the camera', which needs its intrinsics and "
                         "baseline: call stereo_depth, or set a multiple of 16")
    if left.shape != right.shape or left.ndim != 3 or left.dtype != np.uint8:
        raise ValueError(f"left/right: expected two (H, W, 3) uint8 images of one size, got {left.shape} "
                         f"{left.dtype} and {right.shape} {right.dtype}")
    if cfg.num_disparities % 16 or cfg.num_disparities <= 0:
        raise ValueError(f"num_disparities: must be a positive multiple of 16, got {cfg.num_disparities}")
    if left.shape[1] <= cfg.num_disparities + cfg.block_size:
        raise ValueError(f"num_disparities: {cfg.num_disparities} leaves nothing to match in a {left.shape[1]}-pixel "
                         "wide image; lower it")
    disp = _matcher(cfg).compute(left, right).astype(np.float32) / 16.0  # fixed point, 4 fractional bits
    if cfg.edge_fix:
        disp = edge_fix_disparity(left, right, disp, cfg)
    return disp


def _box3(x: np.ndarray) -> np.ndarray:
    """(..., 5, 5, N) -> (..., 3, 3, N): the 3x3 sums of a 5x5 stack of per-offset costs, one per 3x3
    sub-window (shift of the window relative to its pixel)."""
    rows = x[..., 0:3, :, :] + x[..., 1:4, :, :] + x[..., 2:5, :, :]
    return rows[..., 0:3, :] + rows[..., 1:4, :] + rows[..., 2:5, :]


def _planes(img: np.ndarray) -> np.ndarray:
    """(H, W, 3) image -> (3, H * W) float32 colour planes, for np.take along axis 1 (channel-first keeps
    the per-channel sums contiguous; reductions over a trailing axis of 3 are slow in numpy)."""
    return np.ascontiguousarray(np.moveaxis(np.asarray(img, np.float32), -1, 0)).reshape(3, -1)


def _window_costs(L: np.ndarray, R: np.ndarray, H: int, W: int, ys: np.ndarray, xs: np.ndarray,
                  cand: np.ndarray) -> np.ndarray:
    """(C, 9, N) colour SAD of each of the nine 3x3 windows containing pixel (ys, xs) (N,), every window
    pixel matched at the centre's candidate disparity cand (C, N): left pixel x against right x - d, the
    right image linearly interpolated. L, R: (3, H * W) float32 (_planes). Taps beyond the right image cost
    the most (255 per channel)."""
    off = np.arange(-2, 3)
    yy = np.clip(ys[None, None, :] + off[:, None, None], 0, H - 1)
    xx = np.clip(xs[None, None, :] + off[None, :, None], 0, W - 1)
    lv = np.take(L, yy * W + xx, axis=1)  # (3, 5, 5, N)
    xxf = xx.astype(np.float32)
    cost = np.empty((len(cand), 5, 5, ys.size), np.float32)
    for c in range(len(cand)):
        xr = xxf - cand[c][None, None, :].astype(np.float32)
        x0 = np.floor(xr)
        a = xr - x0
        x0i = x0.astype(np.int64)
        outside = (x0i < 0) | (x0i > W - 2)
        i0 = yy * W + np.clip(x0i, 0, W - 2)
        r0 = np.take(R, i0, axis=1)
        ad = np.abs(lv - r0 - a * (np.take(R, i0 + 1, axis=1) - r0))
        cost[c] = np.where(outside, 255.0 * 3, ad[0] + ad[1] + ad[2])
    return _box3(cost).reshape(len(cand), 9, ys.size)


def _refit(L: np.ndarray, R: np.ndarray, H: int, W: int, ys: np.ndarray, xs: np.ndarray, d: np.ndarray,
           shift: np.ndarray) -> np.ndarray:
    """(N,) disparity re-fitted per pixel (ys, xs) (N,) near d (N,): the d minimising the colour SSD of
    its 3x3 window number shift (N,) in 0..8 (row-major offset (shift // 3 - 1, shift % 3 - 1) of the
    window centre), searched over the three whole-pixel intervals of the right image around x - d (about
    d - 1.5 .. d + 1.5). All taps share d's fractional part, so with linear interpolation the SSD within one
    interval is a quadratic in that fraction a, minimised in closed form: with e = l - r0, g = r1 - r0,
    SSD(a) = sum e^2 - 2 a sum e g + a^2 sum g^2. L, R: (3, H * W) float32 (_planes)."""
    o = np.arange(-1, 2)
    cy, cx = ys + shift // 3 - 1, xs + shift % 3 - 1
    yy = np.broadcast_to(np.clip(cy[None, None, :] + o[:, None, None], 0, H - 1), (3, 3, ys.size)).reshape(9, -1)
    xx = np.broadcast_to(np.clip(cx[None, None, :] + o[None, :, None], 0, W - 1), (3, 3, ys.size)).reshape(9, -1)
    lv = np.take(L, yy * W + xx, axis=1)  # (3, 9, N)
    f = np.floor(-d).astype(np.int64)  # x - d lies in [x + f, x + f + 1)
    cols = [xx + f[None, :] + j for j in range(-1, 3)]  # right-image columns (9, N) of the 4 taps
    rv = [np.take(R, yy * W + np.clip(cj, 0, W - 1), axis=1) for cj in cols]  # each (3, 9, N)
    best_cost = np.full(ys.size, np.inf, np.float32)
    best_d = d.astype(np.float32).copy()
    for j in range(3):  # interval [x + f + j - 1, x + f + j]: disparity -(f + j - 1) - a
        e, g = lv - rv[j], rv[j + 1] - rv[j]
        A, B, C = ((g * g).sum(0).sum(0), (e * g).sum(0).sum(0), (e * e).sum(0).sum(0))
        a = np.clip(B / np.maximum(A, 1e-6), 0.0, 1.0)
        cost = C - 2 * a * B + a * a * A
        inside = (cols[j].min(0) >= 0) & (cols[j + 1].max(0) <= W - 1)
        better = inside & (cost < best_cost)
        best_cost = np.where(better, cost, best_cost)
        best_d = np.where(better, -(f + j - 1) - a, best_d)
    return best_d.astype(np.float32)


def edge_fix_disparity(left: np.ndarray, right: np.ndarray, disp: np.ndarray,
                       cfg: StereoConfig | None = None) -> np.ndarray:
    """SGBM's disparity re-decided near depth edges: (H, W) float32 disparity, <= 0 = invalid.

    left, right: (H, W, 3) uint8 rectified pair (a left pixel x matches right pixel x - d); disp: (H, W) the
    SGBM disparity of the left image. Steps:
    1. Textureless pixels (cfg.edge_min_texture) become invalid.
    2. The band: valid pixels within r = cfg.edge_radius of a jump (a step above cfg.edge_jump between valid
       4-neighbours) or of an invalid pixel (the robot against a textureless or unmatched background has
       no step, only a border).
    3. Candidates per band pixel: SGBM's own value and the largest (foreground) and smallest (background)
       valid disparity of its (2r+1)^2 window. Each is scored by the colour SAD of the left image against the
       right one (linearly interpolated at x - d) over the best of the nine 3x3 windows containing the
       pixel: next to an edge one of them lies entirely on the pixel's own side, so the other side's texture
       cannot vote (what makes SGBM's centred 5x5 block fatten). SGBM's value is kept unless a candidate more
       than cfg.edge_jump away beats it by cfg.edge_margin. A pixel where neither clearly wins, or whose
       winning window's mean cost per channel exceeds cfg.edge_max_cost (half-occluded: no match at all),
       becomes invalid.
    4. Sub-pixel re-fit (cfg.edge_refit): each remaining band pixel takes the disparity minimising the SSD
       of that one-sided window (`_refit`), since SGBM's own sub-pixel value came from the straddling block.
    SGBM's invalid pixels stay invalid; pixels farther than r from any jump or invalid pixel are untouched.
    Vectorised over the band: about 1-2x SGBM's own time on a 320x180 sim frame."""
    cfg = cfg or StereoConfig()
    if cfg.edge_radius < 1:
        raise ValueError(f"edge_radius: expected >= 1 pixel, got {cfg.edge_radius}")
    H, W = disp.shape
    L, R = _planes(left), _planes(right)
    out = disp.copy()
    disp = disp.copy()
    if cfg.edge_min_texture > 0:
        gx = np.zeros(disp.shape, np.float32)
        g = np.abs(np.diff(L.reshape(3, H, W), axis=2))
        gx[:, :-1] = (g[0] + g[1] + g[2]) / 3
        tex = cv2.erode(cv2.blur(gx, (3, 3), borderType=cv2.BORDER_REPLICATE), np.ones((3, 3), np.uint8))
        flat = tex <= cfg.edge_min_texture
        disp[flat] = 0.0  # not matchable: a border for the band, no candidate
        out[flat] = 0.0
    valid = disp > 0
    step = np.zeros(disp.shape, bool)
    for a, b in ((disp[:, 1:], disp[:, :-1]), (disp[1:], disp[:-1])):
        # a jump between valid neighbours, or the border of an invalid region (behind which SGBM may have
        # had to match across an edge, e.g. the robot against textureless void)
        s = ((a > 0) & (b > 0) & (np.abs(a - b) > cfg.edge_jump)) | ((a > 0) != (b > 0))
        if a.shape[1] < disp.shape[1]:
            step[:, 1:] |= s
            step[:, :-1] |= s
        else:
            step[1:] |= s
            step[:-1] |= s
    k = np.ones((2 * cfg.edge_radius + 1,) * 2, np.uint8)
    band = valid & (cv2.dilate(step.astype(np.uint8), k) > 0)
    ys, xs = np.nonzero(band)
    if ys.size == 0:
        return out
    big = np.float32(1e6)
    d_hi = cv2.dilate(np.where(valid, disp, 0).astype(np.float32), k)[ys, xs]
    d_lo = cv2.erode(np.where(valid, disp, big).astype(np.float32), k)[ys, xs]
    d0 = disp[ys, xs]
    cand = np.stack([d0, d_hi, d_lo])  # (3, N)
    far = np.abs(cand[1:] - d0) > cfg.edge_jump  # (2, N) candidates that differ from SGBM's value
    # a candidate within edge_jump of SGBM's value is no alternative: score only the others (each pixel
    # has about one: the far side of its edge)
    win = np.full((3, 9, ys.size), np.inf, np.float32)  # (3, 9, N)
    win[0] = _window_costs(L, R, H, W, ys, xs, d0[None])[0]
    for c in (1, 2):
        m = np.nonzero(far[c - 1])[0]
        if m.size:
            win[c][:, m] = _window_costs(L, R, H, W, ys[m], xs[m], cand[c][m][None])[0]
    shift = win.argmin(1)  # (3, N) each candidate's best window
    cost = np.take_along_axis(win, shift[:, None], 1)[:, 0]  # (3, N)
    alt_cost = np.where(far, cost[1:], np.inf)
    alt = alt_cost.argmin(0)
    c_alt = np.take_along_axis(alt_cost, alt[None], 0)[0]
    switch = c_alt < (1.0 - cfg.edge_margin) * cost[0]
    keep = cost[0] < (1.0 - cfg.edge_margin) * c_alt
    new = np.where(switch, np.take_along_axis(cand[1:], alt[None], 0)[0], d0)
    c_new = np.where(switch, c_alt, cost[0])
    ok = (switch | keep) & (c_new / 27.0 <= cfg.edge_max_cost)
    if cfg.edge_refit and ok.any():
        # SGBM's sub-pixel value comes from its straddling block; re-fit it in the one-sided window (the one
        # best at the chosen candidate), which also corrects a switched candidate for the surface's slant
        sh = np.where(switch, np.take_along_axis(shift[1:], alt[None], 0)[0], shift[0])
        o = np.nonzero(ok)[0]
        new[o] = _refit(L, R, H, W, ys[o], xs[o], new[o], sh[o])
    out[ys, xs] = np.where(ok, new, 0.0)
    return out


def disparity_to_depth(disparity: np.ndarray, intrinsics: CameraIntrinsics, baseline: float,
                       max_depth: float = TRUSTED_RANGE[1]) -> tuple[np.ndarray, np.ndarray]:
    """Depth (H, W) float32 metres (0 = invalid) and validity (H, W) bool from a disparity map."""
    if not baseline > 0:
        raise ValueError(f"baseline: expected a positive stereo baseline in metres, got {baseline}")
    valid = disparity > 0
    depth = np.zeros(disparity.shape, np.float32)
    depth[valid] = intrinsics.fx * baseline / disparity[valid]
    return sanitize_depth(depth, max_depth)


def sanitize_depth(depth: np.ndarray, max_depth: float = TRUSTED_RANGE[1]) -> tuple[np.ndarray, np.ndarray]:
    """Clamp to the trusted range (A.5.1): returns (depth with untrusted pixels set to 0, validity mask)."""
    depth = np.asarray(depth, dtype=np.float32)
    valid = np.isfinite(depth) & (depth > TRUSTED_RANGE[0]) & (depth <= max_depth)
    return np.where(valid, depth, 0.0).astype(np.float32), valid


def stereo_depth(left: np.ndarray, right: np.ndarray, intrinsics: CameraIntrinsics, baseline: float,
                 cfg: StereoConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """SGBM depth of a rectified pair: ((H, W) float32 metres, 0 = invalid; (H, W) bool validity)."""
    cfg = cfg or StereoConfig()
    if not baseline > 0:
        raise ValueError(f"baseline: expected a positive stereo baseline in metres, got {baseline}")
    cfg = sized_for(cfg, intrinsics, baseline)
    return disparity_to_depth(sgbm_disparity(left, right, cfg), intrinsics, baseline, cfg.max_depth)


def stereo_depth_right(left: np.ndarray, right: np.ndarray, intrinsics: CameraIntrinsics, baseline: float,
                       cfg: StereoConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """SGBM depth referenced to the RIGHT image of a rectified pair: ((H, W) float32 metres per right-image
    pixel, 0 = invalid; (H, W) bool validity). The right camera shares the left one's intrinsics and sits at
    +baseline along its x axis.

    SGBM only searches the reference pixel's match to its left (x_right = x_left - d), so the pair is
    mirrored: the flipped right image becomes the reference and the flipped left image the match (a point at
    x_r, x_l = x_r + d lands at W-1-x_r and W-1-x_r - d), then the disparity map is flipped back. Half-
    occlusions and the foreground's fattening then sit on the other horizontal side of an object than in
    the left-referenced map, which is what the both-views extrinsic refinement exploits."""
    cfg = cfg or StereoConfig()
    if not baseline > 0:
        raise ValueError(f"baseline: expected a positive stereo baseline in metres, got {baseline}")
    if left.shape != right.shape or left.ndim != 3:
        raise ValueError(f"left/right: expected two (H, W, 3) uint8 images of one size, got {left.shape} "
                         f"and {right.shape}")
    cfg = sized_for(cfg, intrinsics, baseline)
    disp = sgbm_disparity(np.ascontiguousarray(right[:, ::-1]), np.ascontiguousarray(left[:, ::-1]), cfg)
    return disparity_to_depth(np.ascontiguousarray(disp[:, ::-1]), intrinsics, baseline, cfg.max_depth)
