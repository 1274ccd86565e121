"""Task files: round trip, errors that name the field, selection and target resolution."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from pointworld.plan.task import load_task, resolve_task, rpy_matrix, save_task, task_from_dict
from pointworld.types import CameraIntrinsics, RGBDView, SceneState

NAMES = ["background", "box", "book"]


def _task(**over) -> dict:
    d = {
        "name": "push_box",
        "scene": {"family": "push_box", "seed": 0, "index": 3},
        "select": {"object": "box"},
        "target": {"positions": [[0.6, 0.1, 0.05]]},
        "gripper": {"openness": 1.0, "pregrasp": None},
        "success": {"kind": "points_within", "threshold_m": 0.03, "fraction": 0.8},
    }
    d.update(over)
    return d


def _scene():
    pts = np.array([[0.5, 0.0, 0.02], [0.52, 0.0, 0.02], [0.3, 0.3, 0.0], [0.0, 0.0, 0.0]], np.float32)
    return SceneState(pts, np.zeros((4, 3), np.float32), np.tile(np.float32([0, 0, 1]), (4, 1)),
                      np.ones(4, bool), source_points=pts)  # fmt: skip


def test_round_trip_through_a_file(tmp_path):
    raw = _task(
        target={"transform": {"translation": [0.1, 0, 0], "rotation_rpy": [0, 0, 0.5], "about": [1, 2, 3]}},
        success={"kind": "joint_within", "joint": "drawer_slide", "target": 0.0, "threshold": 0.01},
    )
    task = task_from_dict(raw)
    path = save_task(task, tmp_path / "t.json")
    again = load_task(path)
    assert again == task.__class__(**{**task.__dict__, "base_dir": str(tmp_path)})
    assert json.loads(path.read_text())["target"]["transform"]["about"] == [1.0, 2.0, 3.0]


@pytest.mark.parametrize(
    "override, field",
    [
        ({"target": {"positions": [[0.6, math.nan, 0.05]]}}, r"target.positions\[0\]\[1\]: must be finite"),
        ({"select": {}}, "select: expected exactly one of"),
        ({"select": {"box": {"min": [1, 0, 0], "max": [0, 1, 1]}}}, "select.box: min"),
        ({"gripper": {"openness": 2}}, "gripper.openness"),
        ({"success": {"kind": "nearby"}}, "success.kind"),
        ({"scene": {"family": "push_box", "seed": -1}}, "scene.seed"),
        ({"colour": "red"}, "task: unknown keys"),
    ],
)
def test_bad_fields_are_named(override, field):
    with pytest.raises(ValueError, match=field):
        task_from_dict(_task(**override))


def test_nan_in_a_file_and_missing_file_are_named(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text('{"scene": {"family": "x"}, "select": {"object": "box"}, "target": {"positions": [[NaN, 0, 0]]}}')
    with pytest.raises(ValueError, match=r"target.positions\[0\]\[0\]"):
        load_task(path)
    with pytest.raises(ValueError, match="--task: no such file"):
        load_task(tmp_path / "absent.json")


def test_unknown_object_and_empty_selection_are_named():
    ids = np.array([1, 1, 2, 0])
    with pytest.raises(ValueError, match=r"select.object: unknown object 'boxx'; known: \['background', 'box'"):
        resolve_task(task_from_dict(_task(select={"object": "boxx"})), _scene(), ids, NAMES)
    with pytest.raises(ValueError, match="select.object: selects no scene points"):
        resolve_task(task_from_dict(_task()), _scene(), np.array([2, 2, 2, 0]), NAMES)
    empty = _task(select={"box": {"min": [5, 5, 5], "max": [6, 6, 6]}})
    with pytest.raises(ValueError, match="select.box: selects no scene points"):
        resolve_task(task_from_dict(empty), _scene(), ids, NAMES)


def test_centroid_target_moves_the_selection_rigidly_and_per_point_targets_are_kept():
    ids = np.array([1, 1, 2, 0])
    idx, targets = resolve_task(task_from_dict(_task()), _scene(), ids, NAMES)
    assert idx.tolist() == [0, 1]
    np.testing.assert_allclose(targets, [[0.59, 0.1, 0.05], [0.61, 0.1, 0.05]], atol=1e-6)
    per_point = _task(target={"positions": [[0, 0, 1], [0, 0, 2]]})
    np.testing.assert_allclose(resolve_task(task_from_dict(per_point), _scene(), ids, NAMES)[1], [[0, 0, 1], [0, 0, 2]])
    with pytest.raises(ValueError, match="target.positions: 3 positions for 2"):
        resolve_task(task_from_dict(_task(target={"positions": [[0, 0, 1]] * 3})), _scene(), ids, NAMES)


def test_transform_target_rotates_about_the_given_point():
    # a fold: 180 degrees about the line x = 0.51 (parallel to y) at table height 0.02
    t = _task(select={"box": {"min": [0.49, -0.1, 0], "max": [0.53, 0.1, 0.1]}},
              target={"transform": {"rotation_rpy": [0, math.pi, 0], "about": [0.51, 0.0, 0.02]}})  # fmt: skip
    idx, targets = resolve_task(task_from_dict(t), _scene(), np.zeros(4, int), NAMES)
    assert idx.tolist() == [0, 1]
    np.testing.assert_allclose(targets, [[0.52, 0.0, 0.02], [0.50, 0.0, 0.02]], atol=1e-6)
    np.testing.assert_allclose(rpy_matrix((0.1, 0.2, 0.3)) @ rpy_matrix((0.1, 0.2, 0.3)).T, np.eye(3), atol=1e-12)


def test_mask_selection_back_projects_through_depth(tmp_path):
    import cv2

    K = CameraIntrinsics(100.0, 100.0, 15.5, 15.5, 32, 32)
    T = np.eye(4)  # camera at the origin looking along +z: pixel (u, v) at depth d is ((u-15.5)d/100, ...)
    depth = np.full((32, 32), 1.0, np.float32)
    view = RGBDView("cam0", np.zeros((32, 32, 3), np.uint8), depth, K, T)
    mask = np.zeros((32, 32), np.uint8)
    mask[15:17, 15:17] = 255  # the pixels around the principal point
    cv2.imwrite(str(tmp_path / "mask.png"), mask)
    pts = np.array([[0.0, 0.0, 1.0], [0.2, 0.0, 1.0], [0.0, 0.0, 0.5]], np.float32)
    scene = SceneState(pts, np.zeros((3, 3), np.float32), np.tile(np.float32([0, 0, 1]), (3, 1)), np.ones(3, bool))
    raw = _task(select={"mask": {"camera": "cam0", "png": "mask.png"}})
    (tmp_path / "t.json").write_text(json.dumps(raw))
    task = load_task(tmp_path / "t.json")
    idx, _ = resolve_task(task, scene, np.zeros(3, int), NAMES, views=[view])
    assert idx.tolist() == [0]
    with pytest.raises(ValueError, match="select.mask.camera: unknown camera 'cam0'"):
        resolve_task(task, scene, np.zeros(3, int), NAMES, views=[])
