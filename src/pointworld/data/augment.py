"""Training augmentations of Table 1: geometric (yaw, scaling, reflection) and chromatic.

Geometric augmentations are one linear map A = F · s · Rz(yaw) about the (centred) origin, with F a
reflection diag(1, -1, 1) ("across the x-axis") or diag(-1, 1, 1) ("across the y-axis") or the
identity. Positions map by A; unit normals by F · Rz(yaw), the normalised inverse transpose of A, so
a reflected surface keeps normals that point out of the same side. Scene points, their future flows
and the robot's points all use the same A, so flows stay consistent.

Chromatic augmentations act on RGB floats in [0, 1] and clip back into [0, 1].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pointworld.config import PreprocessConfig
from pointworld.geometry.se3 import rotation_z

REFLECTIONS: dict[str, np.ndarray] = {
    "none": np.eye(3),
    "x": np.diag([1.0, -1.0, 1.0]),  # across the x-axis: y -> -y
    "y": np.diag([-1.0, 1.0, 1.0]),  # across the y-axis: x -> -x
}


@dataclass(frozen=True)
class GeometricAugmentation:
    """One sampled geometric augmentation: yaw (radians), isotropic scale, reflection name."""

    yaw: float = 0.0
    scale: float = 1.0
    reflection: str = "none"

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) orthogonal part F · Rz(yaw) (det -1 when reflected), used for normals."""
        return REFLECTIONS[self.reflection] @ rotation_z(self.yaw)

    @property
    def matrix(self) -> np.ndarray:
        """(3, 3) linear map A applied to positions."""
        return self.scale * self.rotation

    def apply_points(self, points: np.ndarray) -> np.ndarray:
        """Positions (..., 3) -> (..., 3) float32."""
        return (np.asarray(points, dtype=np.float64) @ self.matrix.T).astype(np.float32)

    def apply_normals(self, normals: np.ndarray) -> np.ndarray:
        """Unit normals (..., 3) -> (..., 3) float32 (scale does not change directions)."""
        return (np.asarray(normals, dtype=np.float64) @ self.rotation.T).astype(np.float32)

    def to_dict(self) -> dict:
        return {"yaw": self.yaw, "scale": self.scale, "reflection": self.reflection}


def sample_geometric(rng: np.random.Generator, cfg: PreprocessConfig) -> GeometricAugmentation:
    """Yaw ~ U[-yaw_range, yaw_range], scale ~ U[scale_range], reflection with prob reflect_prob
    (then across x or y with equal odds)."""
    yaw = float(rng.uniform(-cfg.yaw_range, cfg.yaw_range))
    scale = float(rng.uniform(*cfg.scale_range))
    reflection = "none"
    if rng.random() < cfg.reflect_prob:
        reflection = "x" if rng.random() < 0.5 else "y"
    return GeometricAugmentation(yaw=yaw, scale=scale, reflection=reflection)


def auto_contrast(colors: np.ndarray, blend: float) -> np.ndarray:
    """Stretch each channel to span [0, 1] and blend: (1 - blend) · c + blend · stretched. (N, 3)."""
    lo = colors.min(axis=0, keepdims=True)
    hi = colors.max(axis=0, keepdims=True)
    span = np.where(hi - lo > 1e-6, hi - lo, 1.0)  # a flat channel stays as it is
    stretched = np.where(hi - lo > 1e-6, (colors - lo) / span, colors)
    return (1.0 - blend) * colors + blend * stretched


def augment_colors(colors: np.ndarray, rng: np.random.Generator, cfg: PreprocessConfig) -> np.ndarray:
    """Chromatic auto-contrast, translation and jitter (Table 1), in that order.

    colors: (N, 3) floats in [0, 1] -> (N, 3) float32 in [0, 1]. Each step fires with its own
    probability: auto-contrast with blend ~ U[0, autocontrast_blend_max]; a global offset per
    channel ~ U[-ratio, ratio]; per-point Gaussian noise with std color_jitter_std.
    """
    out = np.asarray(colors, dtype=np.float64)
    if rng.random() < cfg.autocontrast_prob:
        out = auto_contrast(out, float(rng.uniform(0.0, cfg.autocontrast_blend_max)))
    if rng.random() < cfg.color_translate_prob:
        offset = rng.uniform(-cfg.color_translate_ratio, cfg.color_translate_ratio, size=(1, 3))
        out = np.clip(out + offset, 0.0, 1.0)
    if rng.random() < cfg.color_jitter_prob:
        out = np.clip(out + rng.normal(scale=cfg.color_jitter_std, size=out.shape), 0.0, 1.0)
    return np.clip(out, 0.0, 1.0).astype(np.float32)
