"""Metric depth from a rectified stereo pair (A.5.1): OpenCV semi-global matching by default,
FoundationStereo through `pointworld.annotate.adapters` when its weights are available.

Depth z = fx * baseline / disparity. Depth is sanitised as in A.5.1: values outside the trusted range
[0, 4] m are dropped, giving a per-pixel validity mask that later becomes each point's depth-valid flag.
SGBM also fails where the left-right consistency check or the uniqueness test reject a match; those
pixels are invalid too.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pointworld.types import CameraIntrinsics

TRUSTED_RANGE = (0.0, 4.0)
"""A.5.1: depth outside [0, 4] m is untrusted."""


@dataclass(frozen=True)
class StereoConfig:
    """Semi-global matching settings (OpenCV StereoSGBM)."""

    num_disparities: int = 96
    """Disparity search range in pixels (multiple of 16): the nearest depth is fx * baseline / this."""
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


def sgbm_disparity(left: np.ndarray, right: np.ndarray, cfg: StereoConfig | None = None) -> np.ndarray:
    """(H, W) float32 disparity in pixels of a rectified pair (H, W, 3) uint8; <= 0 where no match."""
    cfg = cfg or StereoConfig()
    if left.shape != right.shape or left.ndim != 3 or left.dtype != np.uint8:
        raise ValueError(f"left/right: expected two (H, W, 3) uint8 images of one size, got {left.shape} "
                         f"{left.dtype} and {right.shape} {right.dtype}")
    if cfg.num_disparities % 16 or cfg.num_disparities <= 0:
        raise ValueError(f"num_disparities: must be a positive multiple of 16, got {cfg.num_disparities}")
    if left.shape[1] <= cfg.num_disparities + cfg.block_size:
        raise ValueError(f"num_disparities: {cfg.num_disparities} leaves nothing to match in a {left.shape[1]}-pixel "
                         "wide image; lower it")
    disp = _matcher(cfg).compute(left, right)  # fixed point, 4 fractional bits
    return disp.astype(np.float32) / 16.0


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
    disp = sgbm_disparity(np.ascontiguousarray(right[:, ::-1]), np.ascontiguousarray(left[:, ::-1]), cfg)
    return disparity_to_depth(np.ascontiguousarray(disp[:, ::-1]), intrinsics, baseline, cfg.max_depth)
