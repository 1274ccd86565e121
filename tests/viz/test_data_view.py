"""`pointworld view data`: the scene state on the server, and what a real headless browser shows."""

from __future__ import annotations

import numpy as np

from pointworld.data.dataset import ShardIndex
from pointworld.viz.browser import screenshot
from pointworld.viz.clip_scene import clip_view
from pointworld.viz.data_view import OCCLUDED_COLOR, ROBOT_COLOR, DataViewer
from pointworld.viz.server import url_of
from tests.viz.conftest import count_near, load_png

MAX_POINTS = 3000


def test_slider_moves_points_to_the_steps_ground_truth(server, sim_shards):
    viewer = DataViewer(server, ShardIndex(sim_shards), max_points=MAX_POINTS)
    expected = clip_view(ShardIndex(sim_shards).read(0), MAX_POINTS)
    assert expected.num_points == MAX_POINTS < expected.total_points
    for step in (0, 4, expected.num_frames - 1):
        viewer.set_step(step)
        assert viewer.timeline.slider.value == step
        seen = expected.visibility[step]
        np.testing.assert_array_equal(viewer.visible_cloud.points, expected.flows[step, seen])
        np.testing.assert_array_equal(viewer.occluded_cloud.points, expected.flows[step, ~seen])
        np.testing.assert_array_equal(viewer.visible_cloud.colors, expected.colors[seen])
        np.testing.assert_array_equal(viewer.robot_cloud.points, expected.robot[step])
    # Flow lines run from t = 0 to the step for points that move more than the mover threshold.
    movers = viewer._movers
    assert len(movers) > 0 and (expected.displacement()[:, movers].max(0) > viewer.move_threshold).all()
    np.testing.assert_array_equal(viewer.flow_lines.points[:, 0], expected.flows[0, movers])
    np.testing.assert_array_equal(viewer.flow_lines.points[:, 1], expected.flows[-1, movers])
    np.testing.assert_array_equal(viewer.occluded_cloud.colors, OCCLUDED_COLOR)
    viewer.set_step(0)
    assert viewer.flow_lines is None  # nothing has moved yet at t = 0
    assert len(viewer.frusta) == 3 and viewer.frusta[0].image is not None


def test_clip_menu_switches_clip_and_metadata(server, sim_shards):
    index = ShardIndex(sim_shards)
    viewer = DataViewer(server, index, max_points=MAX_POINTS)
    assert index.clip_ids[0] in viewer.info.content and "rigid" in viewer.info.content
    viewer.set_step(3)
    viewer.clip_menu.value = index.clip_ids[1]  # what a click in the dropdown does
    assert viewer.view.clip_id == index.clip_ids[1] and viewer.timeline.slider.value == 0
    assert "deformable" in viewer.info.content
    expected = clip_view(index.read(1), MAX_POINTS)
    np.testing.assert_array_equal(viewer.visible_cloud.points, expected.flows[0, expected.visibility[0]])


def test_play_advances_the_step_and_pause_stops_it(server, sim_shards):
    import time

    viewer = DataViewer(server, ShardIndex(sim_shards), max_points=500)
    viewer.timeline.play.value = True
    deadline = time.monotonic() + 5
    while viewer.timeline.step < 2 and time.monotonic() < deadline:
        time.sleep(0.05)
    viewer.timeline.play.value = False
    reached = viewer.timeline.step
    assert reached >= 2
    expected = clip_view(ShardIndex(sim_shards).read(0), 500)
    time.sleep(0.4)  # paused: no more steps
    step = viewer.timeline.step
    assert step in (reached, reached + 1)  # at most the tick already under way
    np.testing.assert_array_equal(viewer.visible_cloud.points, expected.flows[step, expected.visibility[step]])
    viewer.close()


def test_browser_renders_scene_and_robot(server, sim_shards, browser, tmp_path):
    viewer = DataViewer(server, ShardIndex(sim_shards), max_points=MAX_POINTS, point_size=0.008)
    viewer.set_step(5)
    connected = []
    server.on_client_connect(lambda client: connected.append(client.client_id))
    png = screenshot(url_of(server), tmp_path / "data.png", size=(800, 600),
                     check=lambda p: count_near(load_png(p), ROBOT_COLOR, tol=35) > 30)  # fmt: skip
    pixels = load_png(png)
    assert connected, "the browser never opened the websocket"
    assert pixels.std() > 20  # not a blank page
    assert count_near(pixels, ROBOT_COLOR, tol=35) > 30  # the gripper's points are drawn
    # the table's RGB colours (sand) fill a good part of the canvas
    table = viewer.view.colors[np.argsort(viewer.view.flows[0, :, 2])[: MAX_POINTS // 2]].mean(0)
    assert count_near(pixels, tuple(int(v) for v in table), tol=30) > 2000


def test_exported_page_opens_offline_in_a_browser(server, sim_shards, browser, tmp_path):
    from pointworld.viz.export import export_view, read_recording

    viewer = DataViewer(server, ShardIndex(sim_shards), max_points=MAX_POINTS, point_size=0.008)
    viewer.set_step(5)
    page = export_view(server, tmp_path / "view.html")  # the scene as it is now, no timeline
    server.stop()  # nothing is served any more: the page must bring everything with it
    text = page.read_text()
    assert "https://" not in text and "http://127.0.0.1" not in text  # nothing fetched from anywhere
    recording = read_recording(page)
    names = {m.get("name") for _, m in recording["messages"]}
    assert {"/scene/visible", "/robot", "/cameras/head"} <= names and recording["duration"] == 0.0
    png = screenshot(page.as_uri(), tmp_path / "page.png", size=(800, 600),
                     check=lambda p: count_near(load_png(p), ROBOT_COLOR, tol=35) > 30)  # fmt: skip
    assert count_near(load_png(png), ROBOT_COLOR, tol=35) > 30
