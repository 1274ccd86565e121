"""`pointworld view task`: specify a task by pointing and dragging (A.9.2), save it, plan it, see the result.

1. Select the task points: click an object (its points come from a geometric segmentation: table plane
   removed, connected components), or shift-drag a rectangle, or type a box. A click on a segment that is
   mostly one simulated object saves as {"select": {"object": name}}; anything else as the axis-aligned
   box around the chosen points, {"select": {"box": ...}}.
2. Set the target: drag the transform gizmo that sits on the selection's centroid (translate and rotate);
   the targets (green) follow. Saved as {"target": {"transform": {translation, rotation_rpy, about}}}.
3. Save the task file `pointworld plan run --task` reads; run the planner: the last MPPI iteration's sampled
   gripper paths (grey), the nominal (blue), the executed plan (orange), the predicted task points (cyan) and,
   in simulation, where the gripper and the task points really went (orange points and line), with the
   simulator's verdict.

Every GUI action calls a method of TaskViewer (click_ray, select_rect, select_box, move_target, save, plan),
so scripts and tests drive the same code as the browser.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import numpy as np
import viser

from pointworld.plan.task import Task, rpy_matrix, save_task, select_indices, task_from_dict, task_to_dict
from pointworld.types import SceneState
from pointworld.viz.clip_scene import camera_pose, quat_wxyz
from pointworld.viz.data_view import look_at_scene
from pointworld.viz.segment import Segmentation, pick_on_ray, points_in_rect, segment_objects

SELECTED_COLOR = (255, 215, 0)
TARGET_COLOR = (40, 200, 80)
PREDICTED_COLOR = (0, 190, 255)
EXECUTED_COLOR = (255, 110, 0)
CANDIDATE_COLOR = (160, 160, 160)
NOMINAL_COLOR = (40, 90, 255)
PLAN_COLOR = (255, 140, 0)
BOX_PAD = 0.005
"""Margin (metres) added around chosen points when a selection is saved as a box."""
OBJECT_MAJORITY = 0.8
"""A clicked segment saves as {"object": name} when at least this share of its points belong to that object."""
MAX_DRAWN_CANDIDATES = 64


def rpy_from_matrix(R: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) with R = Rz(yaw) Ry(pitch) Rx(roll), the task file's convention."""
    from scipy.spatial.transform import Rotation

    r, p, y = Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_euler("xyz")
    return float(r), float(p), float(y)


def _polylines(paths: np.ndarray) -> np.ndarray:
    """(S, L+1, 3) paths -> (S * L, 2, 3) line segments."""
    return np.stack([paths[:, :-1], paths[:, 1:]], axis=2).reshape(-1, 2, 3)


class TaskViewer:
    """The task GUI for a scene: `env` is a pointworld.plan.env.ArmEnv from families.make_env (simulation), or
    None for a captured scene (then `scene` and `views` are given and planning is off).

    out: where `save` writes the task file; base: the task dict whose name, scene, gripper and success the
    saved task keeps (default: the env's family task); dynamics / cfg / world_model: what `plan` uses.
    """

    def __init__(self, server: viser.ViserServer, out: str | Path, env=None, scene: SceneState | None = None,
                 views=(), base: dict[str, Any] | None = None, dynamics: str = "oracle", cfg=None,
                 world_model=None) -> None:  # fmt: skip
        if env is None and scene is None:
            raise ValueError("scene: give a simulated env or a captured scene")
        self.server, self.env, self.out = server, env, Path(out)
        self.dynamics, self.cfg, self.world_model = dynamics, cfg, world_model
        if env is not None:
            scene, self.object_ids = env.start_scene
            views = env.start_capture.views
            self.object_names = env.object_names
            self._start_state = env.save_state()
            base = base if base is not None else env.task_dict
        else:
            self.object_ids, self.object_names = np.zeros(scene.num_points, dtype=np.int64), ["background"]
        if base is None:
            raise ValueError("base: a captured scene needs a base task (name, scene, gripper, success)")
        self.base = dict(base)
        self.scene = scene
        self.points = scene.points.astype(np.float64)  # (N, 3) world frame
        self.colors = (np.clip(scene.colors, 0, 1) * 255).round().astype(np.uint8)
        self.segmentation: Segmentation = segment_objects(self.points)
        self.selection = np.zeros(0, dtype=np.int64)
        self.select_spec: dict[str, Any] | None = None
        self.centroid = np.zeros(3)
        self.outcome = None
        self._lock = threading.Lock()
        self._build_gui()
        self._build_scene(views)

    # -- construction ------------------------------------------------------------------------------

    def _build_gui(self) -> None:
        gui = self.server.gui
        gui.add_markdown("**Task**: click an object, or shift-drag a box; drag the gizmo to the target; "
                         "save; plan.")  # fmt: skip
        self.show_segments = gui.add_checkbox("show segments", False, hint="colour each found object")
        with gui.add_folder("box selection"):
            lo, hi = self.points.min(0), self.points.max(0)
            self.box_min = gui.add_vector3("min", tuple(float(v) for v in lo), step=0.005)
            self.box_max = gui.add_vector3("max", tuple(float(v) for v in hi), step=0.005)
            self.box_button = gui.add_button("select box")
        self.info = gui.add_markdown("nothing selected")
        self.save_button = gui.add_button("save task", hint=f"writes {self.out}")
        from pointworld.plan.runner import DYNAMICS

        self.dynamics_menu = gui.add_dropdown("dynamics", DYNAMICS, initial_value=self.dynamics)
        self.plan_button = gui.add_button("plan + execute", disabled=self.env is None,
                                          hint="MPPI in simulation (captured scenes: save the task only)")  # fmt: skip
        self.status = gui.add_markdown("")
        self.show_segments.on_update(lambda _: self._draw_scene())
        self.box_button.on_click(lambda _: self.select_box(self.box_min.value, self.box_max.value))
        self.save_button.on_click(lambda _: self._report(self.save))
        self.plan_button.on_click(lambda _: threading.Thread(target=self._report, args=(self.plan,),
                                                             daemon=True).start())  # fmt: skip
        self.server.scene.on_click()(lambda e: self.click_ray(e.ray_origin, e.ray_direction))
        self.server.scene.on_rect_select(modifier="shift")(self._on_rect)

    def _build_scene(self, views) -> None:
        scene = self.server.scene
        extent = float((self.points.max(0) - self.points.min(0)).max())
        for v in views:
            cam = camera_pose(v.name, v.intrinsics, v.T_world_cam, v.rgb)
            scene.add_camera_frustum(f"/cameras/{v.name}", fov=cam.fov, aspect=cam.aspect, scale=0.05,
                                     image=cam.image, wxyz=cam.wxyz, position=cam.position, thickness=0.002)
        if self.env is not None:
            tcp = self.env.tcp_pose()
            scene.add_frame("/gripper", wxyz=quat_wxyz(tcp[:3, :3]), position=tcp[:3, 3], axes_length=0.05,
                            axes_radius=0.003)  # fmt: skip
        self.gizmo = scene.add_transform_controls("/target_gizmo", scale=0.08, visible=False)
        self.gizmo.on_update(lambda _: self._target_moved())
        objects = self.points[self.segmentation.labels >= 0]
        if len(objects):  # frame the things on the table, not the whole table
            lo, hi = objects.min(0), objects.max(0)
            look_at_scene(self.server, (lo + hi) / 2, max(0.5, 1.5 * float((hi - lo).max())), (-0.7, -0.35, 1.2))
        else:
            look_at_scene(self.server, (self.points.min(0) + self.points.max(0)) / 2, extent, (-1.0, -0.3, 0.9))
        self._draw_scene()

    # -- selection ---------------------------------------------------------------------------------

    def click_ray(self, origin, direction) -> int | None:
        """Select the segment the click ray hits first; returns its label (None: the ray hit no object)."""
        labels = self.segmentation.labels
        hit = pick_on_ray(self.points, origin, direction, max_distance=0.008, candidates=np.flatnonzero(labels >= 0))
        if hit is None:
            self.status.content = "no object under the click (the table is not selectable)"
            return None
        label = int(labels[hit])
        members = self.segmentation.members(label)
        ids = self.object_ids[members]
        top = int(np.bincount(ids).argmax())
        if top != 0 and (ids == top).mean() >= OBJECT_MAJORITY:
            self._select({"object": self.object_names[top]})
        else:
            self._select(self._box_spec(members))
        return label

    def select_rect(self, wxyz, position, fov: float, aspect: float, rect_min, rect_max) -> None:
        """Select the object points (not the table) inside a screen rectangle of a camera (viser's client camera)."""
        inside = points_in_rect(self.points, wxyz, position, fov, aspect, rect_min, rect_max)
        chosen = np.flatnonzero(inside & (self.segmentation.labels >= 0))
        if len(chosen) == 0:
            self.status.content = "the rectangle holds no object points"
            return
        self._select(self._box_spec(chosen))

    def _on_rect(self, event) -> None:
        cam = event.client.camera
        self.select_rect(cam.wxyz, cam.position, cam.fov, cam.aspect, event.screen_min, event.screen_max)

    def select_box(self, lo, hi) -> None:
        """Select the points inside the world-frame box [lo, hi]."""
        self._select({"box": {"min": [float(v) for v in lo], "max": [float(v) for v in hi]}})

    def _box_spec(self, indices: np.ndarray) -> dict[str, Any]:
        pts = self.points[indices]
        lo, hi = (pts.min(0) - BOX_PAD).round(4), (pts.max(0) + BOX_PAD).round(4)
        return {"box": {"min": lo.tolist(), "max": hi.tolist()}}

    def _select(self, spec: dict[str, Any]) -> None:
        """Make `spec` (a task file's select block) the selection: resolve it exactly as the planner will."""
        task = task_from_dict({**self._task_skeleton(), "select": spec})
        idx = select_indices(task, self.scene, self.object_ids, self.object_names)
        self.selection, self.select_spec = idx, spec
        self.centroid = self.points[idx].mean(axis=0)
        if "box" in spec:
            self.box_min.value, self.box_max.value = tuple(spec["box"]["min"]), tuple(spec["box"]["max"])
        self.gizmo.position = tuple(self.centroid)
        self.gizmo.wxyz = (1.0, 0.0, 0.0, 0.0)
        self.gizmo.visible = True
        self._draw_scene()
        self._target_moved()

    def apply_task(self, data: dict[str, Any]) -> None:
        """Show a task file's selection and target (a transform, or one position for the centroid)."""
        task = task_from_dict(data)
        self._select(task_to_dict(task)["select"])
        t = task.target
        if t.kind == "positions":
            if len(t.positions) != 1:
                raise ValueError("target.positions: the gizmo shows one target position (the centroid's), "
                                 f"the task has {len(t.positions)}")  # fmt: skip
            self.move_target(t.positions[0])
            return
        pivot = self.centroid if t.about == "centroid" else np.asarray(t.about)
        R = rpy_matrix(t.rotation_rpy)
        # The gizmo sits on the centroid: rotating about `pivot` then translating moves the centroid here.
        position = R @ (self.centroid - pivot) + pivot + np.asarray(t.translation)
        self.move_target(position, quat_wxyz(R))

    # -- target ------------------------------------------------------------------------------------

    def move_target(self, position, wxyz=(1.0, 0.0, 0.0, 0.0)) -> None:
        """Put the gizmo at `position` with orientation `wxyz` (what dragging it does) and update the targets."""
        self.gizmo.position = tuple(float(v) for v in position)
        self.gizmo.wxyz = tuple(float(v) for v in wxyz)
        self._target_moved()

    def target_spec(self) -> dict[str, Any]:
        """The task file's target block for the gizmo's pose: a rigid motion of the selection about its centroid."""
        import viser.transforms as vtf

        R = vtf.SO3(np.asarray(self.gizmo.wxyz, dtype=np.float64)).as_matrix()
        translation = np.asarray(self.gizmo.position, dtype=np.float64) - self.centroid
        return {"transform": {"translation": translation.round(5).tolist(),
                              "rotation_rpy": [round(v, 5) for v in rpy_from_matrix(R)],
                              "about": self.centroid.round(5).tolist()}}  # fmt: skip

    def targets(self) -> np.ndarray:
        """(M, 3) target positions of the selected points for the current gizmo pose."""
        t = self.target_spec()["transform"]
        R = rpy_matrix(tuple(t["rotation_rpy"]))
        pivot = np.asarray(t["about"])
        return (self.points[self.selection] - pivot) @ R.T + pivot + np.asarray(t["translation"])

    def _target_moved(self) -> None:
        if self.select_spec is None:
            return
        self.target_cloud = self.server.scene.add_point_cloud(
            "/targets", self.targets(), TARGET_COLOR, point_size=0.006, point_shading="flat", precision="float32")
        t = self.target_spec()["transform"]
        what = next(iter(self.select_spec))
        self.info.content = (f"**selection**: {len(self.selection)} points ({what}: "
                             f"{self.select_spec[what] if what == 'object' else 'box'})  \n"
                             f"**target**: move {np.round(np.array(t['translation']) * 100, 1).tolist()} cm, "
                             f"rotate {np.round(np.degrees(t['rotation_rpy']), 1).tolist()} deg")  # fmt: skip

    # -- task --------------------------------------------------------------------------------------

    def _task_skeleton(self) -> dict[str, Any]:
        keep = ("name", "scene", "gripper", "success")
        out = {k: self.base[k] for k in keep if k in self.base}
        out.setdefault("name", "gui_task")
        out["target"] = {"transform": {"translation": [0, 0, 0]}}
        out["select"] = {"box": {"min": [0, 0, 0], "max": [0, 0, 0]}}
        return out

    def task_dict(self) -> dict[str, Any]:
        """The task as the task file holds it. Success: the base task's if it tests points, else points within
        3 cm for 80 % of them (a user-set target is a point target)."""
        if self.select_spec is None:
            raise ValueError("select: choose task points first (click an object or select a box)")
        data = {**self._task_skeleton(), "select": self.select_spec, "target": self.target_spec()}
        if data.get("success", {}).get("kind") != "points_within":
            data["success"] = {"kind": "points_within", "threshold_m": 0.03, "fraction": 0.8}
        return task_to_dict(task_from_dict(data))

    def task(self) -> Task:
        return task_from_dict(self.task_dict())

    def save(self, path: str | Path | None = None) -> Path:
        """Write the task file (atomically); returns its path."""
        path = save_task(self.task(), path or self.out)
        self.status.content = f"saved {path}"
        return path

    # -- planning ----------------------------------------------------------------------------------

    def plan(self):
        """Plan and execute the current task in the simulator from the scene's start state; draw the result."""
        from pointworld.viz.task_plan import plan_and_execute

        if self.env is None:
            raise ValueError("plan: a captured scene has no simulator; save the task, plan it with `pointworld plan`")
        task = self.task()
        with self._lock:
            self.status.content = f"planning with {self.dynamics_menu.value} dynamics ..."
            self.env.restore_state(self._start_state)
            outcome = plan_and_execute(self.env, task, self.dynamics_menu.value, self.cfg, self.world_model)
            self.env.restore_state(self._start_state)  # the scene stays the start scene for the next plan
        self.outcome = outcome
        self._draw_outcome(outcome)
        verdict = "**success**" if outcome.success else "**not reached**"
        m = outcome.measured
        details = ", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}" for k, v in m.items())
        self.status.content = (f"{verdict} ({self.dynamics_menu.value}): {details}; "
                               f"planning {outcome.report['planning_s']:.1f} s")  # fmt: skip
        return outcome

    def _report(self, action) -> None:
        """Run a GUI action; show a bad-input error in the status line instead of losing it in a thread."""
        try:
            action()
        except ValueError as exc:
            self.status.content = f"error: {exc}"

    # -- drawing -----------------------------------------------------------------------------------

    def scene_colors(self) -> np.ndarray:
        """(N, 3) uint8 colours: RGB (or segment colours), selected points in yellow."""
        colors = self.colors.copy()
        if self.show_segments.value:
            from matplotlib import colormaps

            labels = self.segmentation.labels
            palette = (np.asarray(colormaps["tab20"].colors) * 255).astype(np.uint8)
            colors[labels >= 0] = palette[labels[labels >= 0] % len(palette)]
            colors[labels < 0] = (colors[labels < 0] * 0.5).astype(np.uint8)
        colors[self.selection] = SELECTED_COLOR
        return colors

    def _draw_scene(self) -> None:
        self.scene_cloud = self.server.scene.add_point_cloud(
            "/scene", self.points, self.scene_colors(), point_size=0.006, point_shape="circle",
            point_shading="flat", precision="float32")  # fmt: skip

    def _draw_outcome(self, o) -> None:
        scene = self.server.scene
        with self.server.atomic():
            shown = o.candidates[np.linspace(0, len(o.candidates) - 1, min(len(o.candidates), MAX_DRAWN_CANDIDATES))
                                 .round().astype(int)]  # fmt: skip
            scene.add_line_segments("/plan/candidates", _polylines(shown), CANDIDATE_COLOR, thickness=0.001)
            scene.add_line_segments("/plan/nominal", _polylines(o.nominal[None]), NOMINAL_COLOR, thickness=0.003)
            scene.add_line_segments("/plan/plan", _polylines(o.plan[None]), PLAN_COLOR, thickness=0.003)
            scene.add_point_cloud("/plan/predicted", o.predicted, PREDICTED_COLOR, point_size=0.006,
                                  point_shading="flat", precision="float32")  # fmt: skip
            scene.add_point_cloud("/plan/executed", o.executed, EXECUTED_COLOR, point_size=0.006,
                                  point_shading="flat", precision="float32")  # fmt: skip
            if len(o.executed_tcp) > 1:  # where the simulated gripper really went
                scene.add_line_segments("/plan/executed_tcp", _polylines(o.executed_tcp[None]), EXECUTED_COLOR,
                                        thickness=0.002)  # fmt: skip
