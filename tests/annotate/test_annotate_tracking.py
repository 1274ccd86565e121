"""Lucas-Kanade tracks of a translating texture, masks and the forward-backward check."""

import cv2
import numpy as np

from pointworld.annotate.tracking import TrackConfig, grid_queries, track_lk
from tests.annotate.helpers import texture


def shifted(base: np.ndarray, dx: float, dy: float) -> np.ndarray:
    M = np.float32([[1, 0, dx], [0, 1, dy]])
    return cv2.warpAffine(base, M, (base.shape[1], base.shape[0]), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REFLECT)


def test_translating_texture():
    base = cv2.cvtColor(texture(np.random.default_rng(0), 80, 120), cv2.COLOR_RGB2GRAY)
    v = np.array([1.3, -0.6])
    frames = np.stack([shifted(base, *(v * t)) for t in range(6)])
    allowed = np.zeros(frames.shape, bool)
    allowed[:, 20:60, 30:90] = True
    allowed[0] = False
    allowed[0, 25:55, 35:85] = True
    tr = track_lk(frames, allowed, TrackConfig(grid_stride=5))
    assert len(tr.query) == len(grid_queries(allowed[0], 5)) > 20
    assert tr.visible.all()
    expected = tr.query[:, ::-1][None] + v[None, None] * np.arange(6)[:, None, None]
    err = np.abs(tr.uv - expected)
    assert np.median(err) < 0.05 and err.max() < 0.3


def test_masks_and_occlusion_make_points_invisible():
    rng = np.random.default_rng(1)
    base = cv2.cvtColor(texture(rng, 60, 200), cv2.COLOR_RGB2GRAY)
    frames = np.stack([base] * 4)
    # an "arm" of fresh noise covers the left part from frame 2 on: LK + forward-backward must drop it
    frames[2:, :, :40] = rng.integers(0, 256, (2, 60, 40), dtype=np.uint8)
    allowed = np.ones(frames.shape, bool)
    allowed[3, :, 160:] = False  # and the mask removes the right part at frame 3
    tr = track_lk(frames, allowed, TrackConfig(grid_stride=4))
    left = tr.query[:, 1] < 36
    right = tr.query[:, 1] >= 164
    middle = (tr.query[:, 1] >= 90) & (tr.query[:, 1] < 110)  # far from both: LK's window and pyramid
    assert tr.visible[:2].all()
    assert tr.visible[2:, left].mean() < 0.1  # occluded
    assert tr.visible[3, right].sum() == 0 and tr.visible[2, right].all()
    assert tr.visible[:, middle].all()
    # a lost point holds its last position
    lost = np.nonzero(~tr.visible[2] & left)[0][0]
    np.testing.assert_array_equal(tr.uv[3, lost], tr.uv[1, lost])
