"""`pointworld view data DIR`: browse the clips of a shard folder in the browser.

For the chosen clip: the fused scene cloud in its RGB colours at the slider's step (points visible in
their camera at that step in colour, occluded ones in flat magenta, smaller), camera frusta with their
t = 0 images, the robot's surface points (crimson), ground-truth flow lines from t = 0 to the step for the
points that move, and the clip's metadata. The timeline plays the T frames at 0.1 s per step.
"""

from __future__ import annotations

import numpy as np
import viser

from pointworld.config import EvalConfig
from pointworld.data.dataset import ShardIndex
from pointworld.viz.clip_scene import MAX_VIEW_POINTS, ClipView, clip_view, metadata_markdown, stride_indices
from pointworld.viz.colormap import colormap
from pointworld.viz.timeline import Timeline

OCCLUDED_COLOR = (230, 40, 230)
"""Ground-truth points hidden from their camera at the current step."""
ROBOT_COLOR = (220, 20, 60)
MAX_FLOW_LINES = 1500
FLOW_COLORMAP = "viridis"


def look_at_scene(server: viser.ViserServer, centre: np.ndarray, extent: float,
                  direction: tuple[float, float, float] = (-1.0, -0.8, 0.9)) -> None:  # fmt: skip
    """Point the initial camera of new browser tabs at `centre` from `direction`, framing `extent` metres."""
    d = np.asarray(direction, dtype=np.float64)
    d /= np.linalg.norm(d)
    distance = max(extent, 0.2) * 1.05
    server.initial_camera.look_at = tuple(float(v) for v in centre)
    server.initial_camera.position = tuple(float(v) for v in centre + distance * d)
    server.initial_camera.up = (0.0, 0.0, 1.0)


class DataViewer:
    """The data view on a running server. `show_clip(i)` loads clip i; `set_step(t)` moves the timeline.

    Scene nodes (viser handles, for tests and scripts): visible_cloud, occluded_cloud, robot_cloud,
    flow_lines (None while nothing moves), frusta.
    """

    def __init__(self, server: viser.ViserServer, index: ShardIndex, max_points: int = MAX_VIEW_POINTS,
                 point_size: float = 0.004) -> None:  # fmt: skip
        if len(index) == 0:
            raise ValueError(f"data: {index.root} holds no clips")
        self.server, self.index = server, index
        self.max_points, self.point_size = max_points, point_size
        self.move_threshold = EvalConfig().move_threshold
        self.view: ClipView | None = None
        self.visible_cloud = self.occluded_cloud = self.robot_cloud = None
        self.flow_lines = None
        self.frusta: list = []
        self._movers = np.zeros(0, dtype=np.int64)
        self._flow_vmax = 1e-3
        gui = server.gui
        self.clip_menu = gui.add_dropdown("clip", list(index.clip_ids), initial_value=index.clip_ids[0])
        self.timeline = Timeline(server, 0, 1, self._draw_step)
        with gui.add_folder("layers"):
            self.show_occluded = gui.add_checkbox("occluded points", True, hint="magenta: hidden from their camera")
            self.show_flows = gui.add_checkbox("flow lines", True, hint="t = 0 -> step, for points that move")
            self.show_cameras = gui.add_checkbox("cameras", True)
            self.show_robot = gui.add_checkbox("robot points", True)
        self.info = gui.add_markdown("")
        self.clip_menu.on_update(lambda _: self.show_clip(self.index.clip_ids.index(self.clip_menu.value)))
        self.show_occluded.on_update(lambda _: self._set_visible(self.occluded_cloud, self.show_occluded.value))
        self.show_flows.on_update(lambda _: self._set_visible(self.flow_lines, self.show_flows.value))
        self.show_robot.on_update(lambda _: self._set_visible(self.robot_cloud, self.show_robot.value))
        self.show_cameras.on_update(lambda _: [self._set_visible(f, self.show_cameras.value) for f in self.frusta])
        self.show_clip(0)

    @staticmethod
    def _set_visible(handle, visible: bool) -> None:
        if handle is not None:
            handle.visible = visible

    # -- clips

    def show_clip(self, i: int) -> None:
        """Load clip i (manifest order) and draw it at step 0."""
        raw = self.index.read(i)
        view = clip_view(raw, self.max_points)
        self.view = view
        if self.clip_menu.value != raw.clip_id:
            self.clip_menu.value = raw.clip_id  # re-enters show_clip once with the same clip; harmless
            return
        scene = self.server.scene
        for f in self.frusta:
            f.remove()
        self.frusta = []
        scale = max(0.02, 0.035 * view.extent())  # small: the frusta must not hide the scene
        for cam in view.cameras:
            self.frusta.append(scene.add_camera_frustum(
                f"/cameras/{cam.name}", fov=cam.fov, aspect=cam.aspect, scale=scale, image=cam.image,
                wxyz=cam.wxyz, position=cam.position, visible=self.show_cameras.value, thickness=0.003))  # fmt: skip
        largest = view.displacement().max(0)  # (N,) over the clip; computed once, not per step
        moving = largest > self.move_threshold
        self._movers = np.flatnonzero(moving)[stride_indices(int(moving.sum()), MAX_FLOW_LINES)]
        self._flow_vmax = max(float(largest[self._movers].max()) if len(self._movers) else 0.0, 1e-3)
        self.info.content = metadata_markdown(view)
        look_at_scene(self.server, view.centre(), view.extent())
        self.timeline.set_range(0, view.num_frames - 1)
        self._draw_step(0)

    # -- steps

    def set_step(self, step: int) -> None:
        self.timeline.set_step(step)

    def _draw_step(self, t: int) -> None:
        view = self.view
        if view is None:
            return
        t = int(min(max(t, 0), view.num_frames - 1))
        scene = self.server.scene
        seen = view.visibility[t]
        with self.server.atomic():
            self.visible_cloud = scene.add_point_cloud(
                "/scene/visible", view.flows[t, seen], view.colors[seen], point_size=self.point_size,
                point_shape="circle", point_shading="flat", precision="float32")  # fmt: skip
            self.occluded_cloud = scene.add_point_cloud(
                "/scene/occluded", view.flows[t, ~seen], OCCLUDED_COLOR, point_size=0.6 * self.point_size,
                point_shape="circle", point_shading="flat", precision="float32",
                visible=self.show_occluded.value)  # fmt: skip
            if view.robot is not None:
                self.robot_cloud = scene.add_point_cloud(
                    "/robot", view.robot[t], ROBOT_COLOR, point_size=self.point_size, point_shading="flat",
                    precision="float32", visible=self.show_robot.value)  # fmt: skip
            self._draw_flows(t)

    def _draw_flows(self, t: int) -> None:
        view, movers = self.view, self._movers
        if self.flow_lines is not None:
            self.flow_lines.remove()
            self.flow_lines = None
        if t == 0 or len(movers) == 0:
            return
        segments = np.stack([view.flows[0, movers], view.flows[t, movers]], axis=1)  # (M, 2, 3)
        disp = np.linalg.norm(segments[:, 1] - segments[:, 0], axis=-1)
        colors = colormap(disp, 0.0, self._flow_vmax, FLOW_COLORMAP)
        self.flow_lines = self.server.scene.add_line_segments(
            "/flows", segments, np.repeat(colors[:, None], 2, axis=1), thickness=0.0015,
            visible=self.show_flows.value)  # fmt: skip

    def close(self) -> None:
        self.timeline.close()
