"""Tiny synthetic inputs for the annotation tests."""

from __future__ import annotations

import cv2
import numpy as np

from pointworld.annotate.episode import Episode, EpisodeCamera
from pointworld.types import CameraIntrinsics


def texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """(h, w, 3) uint8 smooth multi-scale noise (what stereo and LK can lock onto)."""
    img = np.zeros((h, w, 3))
    for cell in (2, 6):
        small = rng.random((h // cell + 2, w // cell + 2, 3))
        img += cv2.resize(small, (w + 2 * cell, h + 2 * cell), interpolation=cv2.INTER_CUBIC)[cell:cell + h,
                                                                                              cell:cell + w]
    img -= img.min()
    return (255 * img / img.max()).astype(np.uint8)


def tiny_episode(rng: np.random.Generator, n: int = 12, fps: float = 10.0, h: int = 24, w: int = 32) -> Episode:
    """A well-formed small episode: two external cameras and a wrist camera, random images."""
    intr = CameraIntrinsics(30.0, 30.0, (w - 1) / 2, (h - 1) / 2, w, h)
    t = np.arange(n) / fps

    def cam(name, kind, offset):
        imgs = rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8)
        return EpisodeCamera(name, kind, intr, 0.12, t + offset, imgs, imgs[:, :, ::-1].copy(),
                             T_base_cam=np.eye(4) if kind == "external" else None,
                             T_ee_cam=np.eye(4) if kind == "wrist" else None)

    cams = {"ext1": cam("ext1", "external", 0.003), "ext2": cam("ext2", "external", -0.002),
            "wrist": cam("wrist", "wrist", 0.001)}
    q = rng.normal(0, 0.3, (n, 7))
    return Episode("tiny", "droid_panda_2f85", fps, t + 0.004, q, np.linspace(0, 1, n), cams, {"category": "rigid"})
