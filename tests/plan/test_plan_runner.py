"""Scene preparation for planning: the near-task region and the voxel thinning keep ids aligned."""

from __future__ import annotations

import numpy as np

from pointworld.plan.runner import near_task, thin_scene
from pointworld.types import SceneState


def test_near_task_region_and_thinning_keep_points_and_ids_together():
    rng = np.random.default_rng(0)
    pts = rng.uniform([-0.5, -0.5, 0.0], [0.5, 0.5, 0.05], size=(4000, 3)).astype(np.float32)
    ids = (np.linalg.norm(pts[:, :2] - [0.2, 0.0], axis=1) < 0.05).astype(np.int64)  # object 1: a disc
    scene = SceneState(pts, rng.uniform(size=(4000, 3)).astype(np.float32), np.tile(np.float32([0, 0, 1]), (4000, 1)),
                       np.ones(4000, bool), source_points=pts)  # fmt: skip
    region = near_task(scene, np.flatnonzero(ids == 1), np.array([-0.3, 0.0, 0.1]), radius=0.1)
    d_task = np.min(np.linalg.norm(pts[:, None, :2] - pts[ids == 1][None, :, :2], axis=-1), axis=1)
    d_tcp = np.linalg.norm(pts[:, :2] - [-0.3, 0.0], axis=1)
    np.testing.assert_array_equal(region, np.flatnonzero((d_task <= 0.1) | (d_tcp <= 0.1)))
    sub, sub_ids, keep = thin_scene(scene, ids, voxel=0.05, keep=region)
    assert set(keep.tolist()) <= set(region.tolist()) and len(keep) < len(region)
    np.testing.assert_array_equal(sub.points, pts[keep])
    np.testing.assert_array_equal(sub_ids, ids[keep])
    np.testing.assert_array_equal(sub.source_points, pts[keep])
    cells = np.floor(sub.points / 0.05).astype(int)
    assert len(np.unique(cells, axis=0)) == len(cells)  # one point per voxel
