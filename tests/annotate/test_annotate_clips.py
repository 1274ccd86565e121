"""A.5.4 clip filter against hand-made end-effector paths."""

import numpy as np
import pytest

from pointworld.annotate.clips import ClipFilterConfig, filter_windows
from pointworld.geometry.se3 import rotation_z

CFG = ClipFilterConfig(window=4, stride=4)


def poses(dx_per_frame: float, n: int = 4, dyaw: float = 0.0) -> np.ndarray:
    P = np.tile(np.eye(4), (n, 1, 1))
    P[:, 0, 3] = dx_per_frame * np.arange(n)
    P[:, :3, :3] = np.stack([rotation_z(dyaw * i) for i in range(n)])
    return P


@pytest.mark.parametrize("dx, closed, kept", [
    (0.0, 0.0, False),      # static, open
    (0.002, 0.0, True),     # 6 mm > 5 mm while open
    (0.0015, 0.0, False),   # 4.5 mm < 5 mm while open
    (0.001, 1.0, True),     # 3 mm > 2 mm while closed
    (0.0005, 1.0, False),   # 1.5 mm < 2 mm while closed
])
def test_translation_thresholds(dx, closed, kept):
    w = filter_windows(poses(dx), np.full(4, closed), CFG)
    assert (len(w) == 1) == kept
    if kept:
        assert w[0].reason == "motion"


def test_rotation_threshold_and_gripper_change():
    assert len(filter_windows(poses(0.0, dyaw=0.04), np.zeros(4), CFG)) == 1  # 0.12 rad > 0.10
    assert len(filter_windows(poses(0.0, dyaw=0.03), np.zeros(4), CFG)) == 0  # 0.09 rad
    w = filter_windows(poses(0.0), np.array([0.0, 0.0, 0.9, 0.9]), CFG)
    assert [x.reason for x in w] == ["gripper_change"]


def test_stride_and_window_count():
    w = filter_windows(poses(0.01, n=20), np.zeros(20), ClipFilterConfig(window=16, stride=1))
    assert [x.start for x in w] == [0, 1, 2, 3, 4]
    with pytest.raises(ValueError, match="ee_poses"):
        filter_windows(poses(0.01, n=5), np.zeros(4), CFG)
