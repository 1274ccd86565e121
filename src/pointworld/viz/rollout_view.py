"""`pointworld view rollout`: a world model's predicted flows against the ground truth, step by step.

The predicted cloud (one model at a time: the checkpoint or a baseline, from a dropdown) is coloured by
the chosen quantity: predicted displacement, per-point error against the ground truth, or predicted σ,
each with a colour-bar legend whose range stays fixed over the steps; or by the points' RGB. The ground
truth is drawn as small green points, optionally with error lines from each mover's prediction to its
truth. The metrics panel holds the clip's A.8 numbers for every model.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import viser

from pointworld.viz.clip_scene import stride_indices
from pointworld.viz.colormap import colormap, legend_image, robust_range
from pointworld.viz.data_view import ROBOT_COLOR, look_at_scene
from pointworld.viz.rollout_scene import Rollout, metrics_markdown
from pointworld.viz.timeline import Timeline

GT_COLOR = (30, 200, 60)
COLOR_MODES = ("displacement", "error", "sigma", "rgb")
_MAPS = {"displacement": "viridis", "error": "turbo", "sigma": "magma"}
MAX_ERROR_LINES = 1500


class RolloutViewer:
    """The rollout view on a running server. `load(i)` shows clip i; `set_step(t)` moves to step t in 1..H.

    load_clip(i) -> Rollout computes a clip's predictions (the view caches them by clip). Scene handles:
    pred_cloud, gt_cloud, robot_cloud, error_lines; GUI: model_menu, color_menu, legend, metrics.
    """

    def __init__(self, server: viser.ViserServer, clip_ids: list[str], load_clip: Callable[[int], Rollout],
                 point_size: float = 0.005) -> None:  # fmt: skip
        if not clip_ids:
            raise ValueError("data: no clips to show")
        self.server, self.clip_ids, self._load = server, list(clip_ids), load_clip
        self.point_size = point_size
        self.rollout: Rollout | None = None
        self._cache: dict[int, Rollout] = {}
        self.pred_cloud = self.gt_cloud = self.robot_cloud = self.error_lines = None
        gui = server.gui
        self.clip_menu = gui.add_dropdown("clip", self.clip_ids, initial_value=self.clip_ids[0])
        self.model_menu = gui.add_dropdown("model", ["model"], initial_value="model")
        self.color_menu = gui.add_dropdown("colour", COLOR_MODES, initial_value="error")
        self.timeline = Timeline(server, 1, 2, lambda _: self.redraw())
        with gui.add_folder("layers"):
            self.show_gt = gui.add_checkbox("ground truth", True, hint="green: true positions at this step")
            self.show_lines = gui.add_checkbox("error lines", False, hint="prediction -> truth, movers only")
            self.show_robot = gui.add_checkbox("robot points", True)
        self.legend = gui.add_image(np.full((64, 300, 3), 255, np.uint8), label="legend")
        self.metrics = gui.add_markdown("")
        self.clip_menu.on_update(lambda _: self.load(self.clip_ids.index(self.clip_menu.value)))
        for handle in (self.model_menu, self.color_menu, self.show_gt, self.show_lines, self.show_robot):
            handle.on_update(lambda _: self.redraw())
        self.load(0)

    # -- clips

    def load(self, i: int) -> None:
        """Compute (once) and show clip i at step 1."""
        if i not in self._cache:
            self._cache[i] = self._load(i)
        self.rollout = rollout = self._cache[i]
        if self.clip_menu.value != self.clip_ids[i]:
            self.clip_menu.value = self.clip_ids[i]
            return
        names = list(rollout.predictions)
        self.model_menu.options = names
        if self.model_menu.value not in names:
            self.model_menu.value = names[0]
        lo, hi = rollout.x0.min(0), rollout.x0.max(0)
        look_at_scene(self.server, (lo + hi) / 2, float((hi - lo).max()))
        self.timeline.set_range(1, rollout.horizon)
        self.redraw()

    def set_step(self, step: int) -> None:
        self.timeline.set_step(step)

    # -- drawing

    def values(self, mode: str, name: str) -> tuple[np.ndarray, str, bool] | None:
        """(H, N) values of colour mode `mode` for model `name` (mm), legend label and log scale; None when
        the model has no such quantity (σ of a baseline)."""
        r, pred = self.rollout, self.rollout.predictions[name]
        if mode == "error":
            return 1000 * pred.error, "error vs ground truth (mm)", False
        if mode == "displacement":
            return 1000 * np.linalg.norm(pred.positions - r.x0[None], axis=-1), "predicted displacement (mm)", False
        if mode == "sigma":
            return (None if pred.sigma is None else (1000 * pred.sigma, "predicted σ (mm)", True))
        raise ValueError(f"colour: expected one of {COLOR_MODES}, got {mode!r}")

    def colors_at(self, step: int) -> np.ndarray:
        """(N, 3) uint8 colours of the predicted cloud at `step` in the current mode (updates the legend)."""
        r, name, mode = self.rollout, self.model_menu.value, self.color_menu.value
        got = None if mode == "rgb" else self.values(mode, name)
        if got is None:
            note = "RGB colours" if mode == "rgb" else f"{name} predicts no σ: RGB colours"
            self.legend.label = note
            return r.colors
        values, label, log = got
        # One range over all steps (robust to outliers), so a colour means the same value at every step.
        scope = values[:, r.moved] if r.moved.any() and mode != "sigma" else values
        if log:
            vmin, vmax = robust_range(scope, 1.0, 99.0)
            vmin = max(vmin, 1e-3)
            vmax = max(vmax, 2 * vmin)
        else:  # from 0, at least 1 mm wide
            vmin, vmax = 0.0, max(robust_range(scope, 0.0, 99.0)[1], 1.0)
        self.legend.image = legend_image(vmin, vmax, "", _MAPS[mode], log)
        self.legend.label = f"{name}: {label}"
        return colormap(values[step - 1], vmin, vmax, _MAPS[mode], log)

    def redraw(self) -> None:
        r = self.rollout
        if r is None or self.model_menu.value not in r.predictions:
            return
        step = self.timeline.step
        pred = r.predictions[self.model_menu.value]
        scene = self.server.scene
        with self.server.atomic():
            self.pred_cloud = scene.add_point_cloud(
                "/prediction", pred.positions[step - 1], self.colors_at(step), point_size=self.point_size,
                point_shape="circle", point_shading="flat", precision="float32")  # fmt: skip
            self.gt_cloud = scene.add_point_cloud(
                "/ground_truth", r.gt[step - 1], GT_COLOR, point_size=0.5 * self.point_size,
                point_shading="flat", precision="float32", visible=self.show_gt.value)  # fmt: skip
            self.robot_cloud = scene.add_point_cloud(
                "/robot", r.robot[step], ROBOT_COLOR, point_size=self.point_size, point_shading="flat",
                precision="float32", visible=self.show_robot.value)  # fmt: skip
            if self.error_lines is not None:
                self.error_lines.remove()
                self.error_lines = None
            movers = np.flatnonzero(r.moved)
            if self.show_lines.value and len(movers):
                movers = movers[stride_indices(len(movers), MAX_ERROR_LINES)]
                segments = np.stack([pred.positions[step - 1, movers], r.gt[step - 1, movers]], axis=1)
                self.error_lines = scene.add_line_segments("/error_lines", segments, (250, 120, 0),
                                                           thickness=0.0015)  # fmt: skip
            self.metrics.content = metrics_markdown(r, step)

    def close(self) -> None:
        self.timeline.close()

