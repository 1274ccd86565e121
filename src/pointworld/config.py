"""Frozen dataclass configs and named presets.

Each section belongs to one subsystem; add a section by appending, keep one docstring line per field.
"""

from __future__ import annotations

from dataclasses import dataclass

# ----------------------------------------------------------------------------------------------
# data preprocessing and augmentation (supplementary Table 1)


@dataclass(frozen=True)
class PreprocessConfig:
    """Table 1 of the supplementary. Augmentations apply only when a random generator is given."""

    workspace_half_extent: float = 3.0
    """Points that ever leave the cube [-a, a]^3 (world frame) during the clip are dropped."""
    voxel_size: float = 0.015
    """Voxel-grid downsampling at t = 0, metres (1.5 cm)."""
    max_scene_points: int = 12_000
    """Random subsampling cap on scene points after cropping."""
    max_robot_points: int = 500
    """Robot surface points sampled per step (a cap by construction)."""
    crop_max_spheres: int = 3
    """Multi-sphere cropping: at most this many spheres removed."""
    crop_radius_range: tuple[float, float] = (0.10, 0.80)
    """Radius range of each removed sphere, metres."""
    crop_buffer: float = 0.25
    """Sphere centres are chosen at least this far from every robot point, metres."""
    image_size: tuple[int, int] = (320, 180)
    """(width, height) RGB-D images are resized to."""
    yaw_range: float = 3.141592653589793
    """Random yaw uniform in [-yaw_range, yaw_range] about the vertical (z) axis."""
    scale_range: tuple[float, float] = (0.9, 1.1)
    """Isotropic scaling factor range."""
    reflect_prob: float = 0.5
    """Probability of reflecting across the x- or y-axis."""
    autocontrast_prob: float = 0.2
    """Probability of chromatic auto-contrast."""
    autocontrast_blend_max: float = 0.2
    """Largest blend factor of auto-contrast."""
    color_translate_prob: float = 0.95
    """Probability of a global RGB offset."""
    color_translate_ratio: float = 0.02
    """Magnitude of the global RGB offset (fraction of full range)."""
    color_jitter_prob: float = 0.95
    """Probability of per-point RGB noise."""
    color_jitter_std: float = 0.02
    """Standard deviation of per-point RGB noise (fraction of full range)."""
