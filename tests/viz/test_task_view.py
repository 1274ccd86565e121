"""`pointworld view task`: a task specified through the GUI's API is saved as expected and, planned with the
oracle dynamics, succeeds in simulation; the browser shows selection, targets and the executed result."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pointworld.viz.browser import screenshot
from pointworld.viz.server import url_of
from pointworld.viz.task_view import EXECUTED_COLOR, SELECTED_COLOR, TARGET_COLOR, TaskViewer
from tests.viz.conftest import count_near, load_png


@pytest.fixture(scope="module")
def push_box_env():
    from pointworld.plan.families import make_env

    env = make_env("push_box", 0, 0)
    yield env
    env.close()


def test_gui_task_saves_and_the_oracle_plan_succeeds(server, push_box_env, browser, tmp_path):
    from pointworld.plan.config import mppi_profile
    from pointworld.plan.task import load_task, task_to_dict

    env = push_box_env
    viewer = TaskViewer(server, tmp_path / "task.json", env=env, cfg=mppi_profile("bench"))
    scene, ids = env.start_scene
    box_id = env.object_names.index("box")
    box = scene.points[ids == box_id].astype(np.float64)
    # A click straight down onto the box selects it; its segment is the simulator's box, so it saves by name.
    assert viewer.click_ray(box.mean(0) + [0, 0, 0.5], [0, 0, -1]) is not None
    assert viewer.select_spec == {"object": "box"}
    np.testing.assert_array_equal(viewer.selection, np.flatnonzero(ids == box_id))
    np.testing.assert_array_equal(viewer.scene_cloud.colors[viewer.selection[0]], SELECTED_COLOR)
    # Dragging the gizmo 8 cm along +y (what the family's default push asks for, roughly) moves the targets.
    shift = np.array([0.02, 0.08, 0.0])
    viewer.move_target(viewer.centroid + shift)
    np.testing.assert_allclose(viewer.target_cloud.points, box + shift, atol=2e-5)
    path = viewer.save()
    centroid = box.mean(0).round(5).tolist()
    expected = {
        "name": "push_box_0_0",
        "scene": {"family": "push_box", "seed": 0, "index": 0},
        "select": {"object": "box"},
        "target": {"transform": {"translation": [0.02, 0.08, 0.0], "rotation_rpy": [0.0, 0.0, 0.0],
                                 "about": centroid}},
        "gripper": {"openness": 0.0, "pregrasp": None},
        "success": {"kind": "points_within", "threshold_m": 0.03, "fraction": 0.8},
    }  # fmt: skip
    assert json.loads(path.read_text()) == expected
    assert task_to_dict(load_task(path)) == expected  # the file `pointworld plan run --task` reads

    outcome = viewer.plan()
    assert outcome.success and outcome.measured["fraction_within"] >= 0.8
    assert "success" in viewer.status.content
    # Every drawn candidate and the nominal start at the gripper; the executed points ended near the targets.
    tcp = env.tcp_pose()[:3, 3]
    assert outcome.candidates.shape == (16, 31, 3)
    np.testing.assert_allclose(outcome.candidates[:, 0], np.broadcast_to(tcp, (16, 3)), atol=1e-6)
    np.testing.assert_allclose(outcome.nominal[0], tcp, atol=1e-6)
    assert np.median(np.linalg.norm(outcome.executed - outcome.targets, axis=1)) < 0.03
    assert np.median(np.linalg.norm(outcome.task_start - outcome.targets, axis=1)) > 0.07
    for name in ("/plan/candidates", "/plan/nominal", "/plan/plan", "/plan/predicted", "/plan/executed",
                 "/plan/executed_tcp"):
        assert server.scene.get_handle_by_name(name) is not None, name

    png = screenshot(url_of(server), tmp_path / "task.png", size=(900, 650),
                     check=lambda p: count_near(load_png(p), SELECTED_COLOR, tol=30) > 50)  # fmt: skip
    pixels = load_png(png)
    assert count_near(pixels, SELECTED_COLOR, tol=30) > 50  # the selected box
    assert count_near(pixels, TARGET_COLOR, tol=30) > 20 and count_near(pixels, EXECUTED_COLOR, tol=30) > 20


def test_rect_and_box_selection_save_as_boxes(server, push_box_env, tmp_path):
    env = push_box_env
    viewer = TaskViewer(server, tmp_path / "task.json", env=env)
    scene, ids = env.start_scene
    box = scene.points[ids == env.object_names.index("box")].astype(np.float64)
    # A camera 1 m above the box looking straight down; a screen rectangle around the image centre.
    viewer.select_rect((0.0, 1.0, 0.0, 0.0), box.mean(0) + [0, 0, 1.0], np.pi / 3, 1.0, (0.4, 0.4), (0.6, 0.6))
    spec = viewer.select_spec["box"]
    lo, hi = np.asarray(spec["min"]), np.asarray(spec["max"])
    # The segmentation counts points within 8 mm of the table plane (z = 0) as table: the box's lowest
    # side points are not object points, so the box spec must cover the box above that margin only.
    above = box[box[:, 2] > 0.008 + 1e-3]
    assert np.all(lo[:2] <= box.min(0)[:2] + 1e-3) and np.all(hi >= box.max(0) - 1e-3)
    assert lo[2] <= above[:, 2].min() + 1e-3
    assert spec["min"][2] > 0.0  # the table under the box is not part of the selection
    viewer.select_box([-1, -1, -1], [1, 1, 0.005])
    assert viewer.task_dict()["select"] == {"box": {"min": [-1.0, -1.0, -1.0], "max": [1.0, 1.0, 0.005]}}
    assert viewer.click_ray([0.5, 0.5, 1.0], [0, 0, 1]) is None  # a ray into the sky selects nothing
    # Opening the family's own task file shows its selection and puts the gizmo where its target is.
    viewer.apply_task(env.task_dict)
    assert viewer.select_spec == env.task_dict["select"]
    t = viewer.task_dict()["target"]["transform"]
    np.testing.assert_allclose(t["translation"], env.task_dict["target"]["transform"]["translation"], atol=1e-5)
    np.testing.assert_allclose(t["about"], box.mean(0), atol=1e-5)
    np.testing.assert_allclose(t["rotation_rpy"], [0, 0, 0], atol=1e-9)
    # A rotated target about another pivot survives the round trip through the gizmo (as the same motion).
    turned = {**env.task_dict, "target": {"transform": {"translation": [0.01, -0.02, 0.0],
                                                        "rotation_rpy": [0.1, -0.2, 0.5], "about": [0.0, 0.0, 0.0]}}}
    viewer.apply_task(turned)
    from pointworld.plan.task import target_positions, task_from_dict

    want = target_positions(task_from_dict(turned).target, box)
    np.testing.assert_allclose(viewer.targets(), want, atol=1e-4)
    np.testing.assert_allclose(viewer.task_dict()["target"]["transform"]["rotation_rpy"], [0.1, -0.2, 0.5], atol=1e-4)


def test_cli_task_view_on_a_captured_clip(sim_shards, tmp_path, capsys):
    from pointworld.cli import main

    png = tmp_path / "captured.png"
    assert main(["view", "task", "--data", str(sim_shards), "--port", "0", "--export", str(tmp_path / "t.html")]) == 0
    assert (tmp_path / "t.html").stat().st_size > 100_000
    assert main(["view", "task", "--plan", "--port", "0"]) == 2
    assert "--plan" in capsys.readouterr().err
    assert main(["view", "task", "--dynamics", "magic", "--screenshot", str(png)]) == 2
    assert not png.exists()
    bad = tmp_path / "bad_task.json"
    bad.write_text('{"name": "x", "scene": {"family": "push_box"}, "select": {"objekt": "box"}}')
    assert main(["view", "task", "--task", str(bad), "--port", "0"]) == 2
    assert "select" in capsys.readouterr().err
