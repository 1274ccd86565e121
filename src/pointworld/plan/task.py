"""Tasks as data: a JSON file names the scene, the task points, their targets, the gripper start and the
success test (A.9.2: "move a subset of points to target locations").

    {"name": "push_box",
     "scene":   {"family": "push_box", "seed": 0, "index": 3},
     "select":  {"object": "box"}                                 the points of one object
                | {"box": {"min": [x, y, z], "max": [x, y, z]}}   the points inside a world-frame box
                | {"mask": {"camera": "cam0", "png": "mask.png"}}  a 2D mask on one view, back-projected
     "target":  {"positions": [[x, y, z]]}           1 position: the selection's centroid goes there
                | {"positions": [[x, y, z], ...]}    M positions: one per selected point, in scene order
                | {"transform": {"translation": [dx, dy, dz], "rotation_rpy": [r, p, y],
                                 "about": "centroid" | [x, y, z]}}  a rigid motion of the selection
     "gripper": {"openness": 1.0, "pregrasp": null | "object-name"},
     "success": {"kind": "points_within", "threshold_m": 0.03, "fraction": 0.8}
                | {"kind": "joint_within", "joint": "drawer_slide", "target": 0.0, "threshold": 0.01}}

The mask path is relative to the task file. rotation_rpy is roll, pitch, yaw (radians) about the world x,
y, z axes applied in that order (R = Rz(y) Ry(p) Rx(r)), about the selection's centroid or a given point.
Every error names the field, e.g. `select.object: unknown object 'boxx'; known: [...]`.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pointworld.atomic import atomic_write_text
from pointworld.types import RGBDView, SceneState

MASK_MATCH_RADIUS = 0.012
"""A scene point belongs to a back-projected mask when a masked pixel's 3D point lies this close (metres;
a little more than the capture's 1 cm voxel)."""
SUCCESS_KINDS = ("points_within", "joint_within")


@dataclass(frozen=True)
class SceneRef:
    """Which simulated scene: a task family, its seed and the index of the initial configuration."""

    family: str
    seed: int = 0
    index: int = 0


@dataclass(frozen=True)
class Selection:
    """How task points are chosen: kind 'object' (object name), 'box' (box_min, box_max) or 'mask'
    (camera, png path resolved against the task file's folder)."""

    kind: str
    object: str | None = None
    box_min: tuple[float, float, float] | None = None
    box_max: tuple[float, float, float] | None = None
    camera: str | None = None
    png: str | None = None


@dataclass(frozen=True)
class Target:
    """Where task points should go: kind 'positions' (positions, (P, 3)) or 'transform' (translation,
    rotation_rpy, about = 'centroid' or a point)."""

    kind: str
    positions: tuple[tuple[float, float, float], ...] = ()
    translation: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotation_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    about: str | tuple[float, float, float] = "centroid"


@dataclass(frozen=True)
class GripperStart:
    """The gripper at the start: openness in [0, 1] (1 = open), held during the plan; pregrasp: the object
    the episode starts grasping (deformable and tool tasks, A.9.2), or None."""

    openness: float = 1.0
    pregrasp: str | None = None


@dataclass(frozen=True)
class Success:
    """The simulator's success test: 'points_within' (threshold_m, fraction of task points) or
    'joint_within' (joint name, target value, threshold)."""

    kind: str
    threshold_m: float = 0.03
    fraction: float = 0.8
    joint: str | None = None
    target: float = 0.0
    threshold: float = 0.01


@dataclass(frozen=True)
class Task:
    """A planning task (see the module docstring for the JSON form). base_dir: folder mask paths are
    relative to (the task file's folder; not stored in the JSON)."""

    name: str
    scene: SceneRef
    select: Selection
    target: Target
    gripper: GripperStart = field(default_factory=GripperStart)
    success: Success = field(default_factory=lambda: Success("points_within"))
    base_dir: str = "."


# ------------------------------------------------------------------------------------------------
# JSON


def _require(d: Any, key: str, where: str) -> Any:
    if not isinstance(d, dict):
        raise ValueError(f"{where}: expected a JSON object, got {type(d).__name__}")
    if key not in d:
        raise ValueError(f"{where}.{key}: missing")
    return d[key]


def _vector(value: Any, where: str, length: int = 3) -> tuple[float, ...]:
    if not isinstance(value, (list, tuple)) or len(value) != length:
        raise ValueError(f"{where}: expected a list of {length} numbers, got {value!r}")
    out = []
    for i, v in enumerate(value):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"{where}[{i}]: expected a number, got {v!r}")
        if not math.isfinite(v):
            raise ValueError(f"{where}[{i}]: must be finite, got {v!r} (NaN or inf)")
        out.append(float(v))
    return tuple(out)


def _one_of(d: dict, keys: tuple[str, ...], where: str) -> str:
    found = [k for k in keys if k in d] if isinstance(d, dict) else []
    if len(found) != 1:
        got = sorted(d) if isinstance(d, dict) else d
        raise ValueError(f"{where}: expected exactly one of {list(keys)}, got {got!r}")
    return found[0]


def _parse_select(d: Any) -> Selection:
    kind = _one_of(d, ("object", "box", "mask"), "select")
    if kind == "object":
        name = d["object"]
        if not isinstance(name, str) or not name:
            raise ValueError(f"select.object: expected an object name, got {name!r}")
        return Selection("object", object=name)
    if kind == "box":
        lo = _vector(_require(d["box"], "min", "select.box"), "select.box.min")
        hi = _vector(_require(d["box"], "max", "select.box"), "select.box.max")
        if any(a > b for a, b in zip(lo, hi)):
            raise ValueError(f"select.box: min {list(lo)} must not exceed max {list(hi)} on any axis")
        return Selection("box", box_min=lo, box_max=hi)
    camera = _require(d["mask"], "camera", "select.mask")
    png = _require(d["mask"], "png", "select.mask")
    if not isinstance(camera, str) or not isinstance(png, str):
        raise ValueError("select.mask: camera and png must be strings")
    return Selection("mask", camera=camera, png=png)


def _parse_target(d: Any) -> Target:
    kind = _one_of(d, ("positions", "transform"), "target")
    if kind == "positions":
        rows = d["positions"]
        if not isinstance(rows, list) or not rows:
            raise ValueError("target.positions: expected a non-empty list of [x, y, z]")
        return Target("positions", positions=tuple(_vector(r, f"target.positions[{i}]") for i, r in enumerate(rows)))
    t = d["transform"]
    if not isinstance(t, dict):
        raise ValueError("target.transform: expected a JSON object")
    unknown = set(t) - {"translation", "rotation_rpy", "about"}
    if unknown:
        raise ValueError(f"target.transform: unknown keys {sorted(unknown)}")
    about = t.get("about", "centroid")
    if about != "centroid":
        about = _vector(about, "target.transform.about")
    return Target(
        "transform",
        translation=_vector(t.get("translation", [0, 0, 0]), "target.transform.translation"),
        rotation_rpy=_vector(t.get("rotation_rpy", [0, 0, 0]), "target.transform.rotation_rpy"),
        about=about,
    )


def _parse_gripper(d: Any) -> GripperStart:
    if d is None:
        return GripperStart()
    if not isinstance(d, dict):
        raise ValueError("gripper: expected a JSON object")
    openness = d.get("openness", 1.0)
    if isinstance(openness, bool) or not isinstance(openness, (int, float)) or not 0.0 <= openness <= 1.0:
        raise ValueError(f"gripper.openness: expected a number in [0, 1] (1 = open), got {openness!r}")
    pregrasp = d.get("pregrasp")
    if pregrasp is not None and (not isinstance(pregrasp, str) or not pregrasp):
        raise ValueError(f"gripper.pregrasp: expected null or an object name, got {pregrasp!r}")
    return GripperStart(float(openness), pregrasp)


def _positive(d: dict, key: str, where: str, default: float) -> float:
    v = d.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        raise ValueError(f"{where}.{key}: expected a positive number, got {v!r}")
    return float(v)


def _parse_success(d: Any) -> Success:
    if d is None:
        return Success("points_within")
    kind = _require(d, "kind", "success")
    if kind not in SUCCESS_KINDS:
        raise ValueError(f"success.kind: expected one of {list(SUCCESS_KINDS)}, got {kind!r}")
    if kind == "points_within":
        fraction = _positive(d, "fraction", "success", 0.8)
        if fraction > 1:
            raise ValueError(f"success.fraction: must lie in (0, 1], got {fraction}")
        return Success(kind, threshold_m=_positive(d, "threshold_m", "success", 0.03), fraction=fraction)
    joint = _require(d, "joint", "success")
    if not isinstance(joint, str) or not joint:
        raise ValueError(f"success.joint: expected a joint name, got {joint!r}")
    target = _vector([_require(d, "target", "success")], "success.target", 1)[0]
    return Success(kind, joint=joint, target=target, threshold=_positive(d, "threshold", "success", 0.01))


def task_from_dict(data: Any, base_dir: str | os.PathLike = ".") -> Task:
    """Validate a task's JSON object (see the module docstring); errors name the field."""
    if not isinstance(data, dict):
        raise ValueError(f"task: expected a JSON object, got {type(data).__name__}")
    unknown = set(data) - {"name", "scene", "select", "target", "gripper", "success"}
    if unknown:
        raise ValueError(f"task: unknown keys {sorted(unknown)}")
    name = data.get("name", "task")
    if not isinstance(name, str) or not name:
        raise ValueError(f"name: expected a non-empty string, got {name!r}")
    scene = _require(data, "scene", "task")
    family = _require(scene, "family", "scene")
    if not isinstance(family, str) or not family:
        raise ValueError(f"scene.family: expected a family name, got {family!r}")
    ints = {}
    for key in ("seed", "index"):
        v = scene.get(key, 0)
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise ValueError(f"scene.{key}: expected a non-negative integer, got {v!r}")
        ints[key] = v
    return Task(
        name=name,
        scene=SceneRef(family, ints["seed"], ints["index"]),
        select=_parse_select(_require(data, "select", "task")),
        target=_parse_target(_require(data, "target", "task")),
        gripper=_parse_gripper(data.get("gripper")),
        success=_parse_success(data.get("success")),
        base_dir=str(base_dir),
    )


def task_to_dict(task: Task) -> dict[str, Any]:
    """The JSON object of a task (inverse of task_from_dict)."""
    s = task.select
    select: dict[str, Any]
    if s.kind == "object":
        select = {"object": s.object}
    elif s.kind == "box":
        select = {"box": {"min": list(s.box_min), "max": list(s.box_max)}}
    else:
        select = {"mask": {"camera": s.camera, "png": s.png}}
    t = task.target
    if t.kind == "positions":
        target: dict[str, Any] = {"positions": [list(p) for p in t.positions]}
    else:
        about = t.about if t.about == "centroid" else list(t.about)
        target = {"transform": {"translation": list(t.translation), "rotation_rpy": list(t.rotation_rpy),
                                "about": about}}  # fmt: skip
    c = task.success
    if c.kind == "points_within":
        success: dict[str, Any] = {"kind": c.kind, "threshold_m": c.threshold_m, "fraction": c.fraction}
    else:
        success = {"kind": c.kind, "joint": c.joint, "target": c.target, "threshold": c.threshold}
    return {
        "name": task.name,
        "scene": {"family": task.scene.family, "seed": task.scene.seed, "index": task.scene.index},
        "select": select,
        "target": target,
        "gripper": {"openness": task.gripper.openness, "pregrasp": task.gripper.pregrasp},
        "success": success,
    }


def load_task(path: str | os.PathLike) -> Task:
    """Read and validate a task file; mask paths resolve against its folder."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"--task: no such file {path}")
    from pointworld.errors import reading

    with reading(path, "task file"):  # torn, binary or non-UTF-8: CorruptFileError (issue 15)
        data = json.loads(path.read_text(encoding="utf-8"))
    try:
        return task_from_dict(data, base_dir=path.parent)
    except ValueError as exc:  # a well-formed file with a bad field: name the file too
        raise ValueError(f"--task {path}: {exc}") from None


def save_task(task: Task, path: str | os.PathLike) -> Path:
    """Write a task file atomically."""
    path = Path(path)
    atomic_write_text(path, json.dumps(task_to_dict(task), indent=2) + "\n")
    return path


# ------------------------------------------------------------------------------------------------
# resolving a task on a captured scene


def rpy_matrix(rpy: tuple[float, float, float]) -> np.ndarray:
    """(3, 3) R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def _mask_indices(sel: Selection, scene: SceneState, views, base_dir: str) -> np.ndarray:
    from pointworld.geometry.cameras import unproject_depth

    by_name = {v.name: v for v in views or ()}
    if sel.camera not in by_name:
        raise ValueError(f"select.mask.camera: unknown camera {sel.camera!r}; the capture has {sorted(by_name)}")
    view: RGBDView = by_name[sel.camera]
    path = Path(base_dir) / sel.png
    if not path.is_file():
        raise ValueError(f"select.mask.png: no such file {path}")
    import cv2

    mask = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if mask is None:
        raise ValueError(f"select.mask.png: {path} is not a readable image")
    h, w = view.depth.shape
    if mask.shape != (h, w):
        raise ValueError(f"select.mask.png: mask is {mask.shape[1]}x{mask.shape[0]}, camera {sel.camera} is {w}x{h}")
    chosen = (mask > 0) & view.depth_valid
    if not chosen.any():
        raise ValueError(f"select.mask.png: no masked pixel of {path} has valid depth")
    lifted = unproject_depth(view.depth, view.intrinsics, view.T_world_cam)[chosen]  # (P, 3) world points
    from scipy.spatial import cKDTree

    points = scene.source_points if scene.source_points is not None else scene.points
    dist, _ = cKDTree(lifted).query(points.astype(np.float64))
    return np.flatnonzero(dist <= MASK_MATCH_RADIUS)


def select_indices(task: Task, scene: SceneState, object_ids: np.ndarray, object_names, views=None) -> np.ndarray:
    """(M,) int64 indices of the task points in `scene`; ValueError naming the field when none is selected."""
    sel = task.select
    points = scene.points
    if sel.kind == "object":
        names = list(object_names)
        if sel.object not in names:
            raise ValueError(f"select.object: unknown object {sel.object!r}; known: {names}")
        ids = np.asarray(object_ids)
        if ids.shape != (scene.num_points,):
            raise ValueError(f"object_ids: expected ({scene.num_points},), got {ids.shape}")
        idx = np.flatnonzero(ids == names.index(sel.object))
    elif sel.kind == "box":
        lo, hi = np.asarray(sel.box_min), np.asarray(sel.box_max)
        idx = np.flatnonzero(np.all((points >= lo) & (points <= hi), axis=-1))
    else:
        idx = _mask_indices(sel, scene, views, task.base_dir)
    if len(idx) == 0:
        raise ValueError(f"select.{sel.kind}: selects no scene points (is the object visible to the cameras?)")
    return idx.astype(np.int64)


def target_positions(target: Target, points: np.ndarray) -> np.ndarray:
    """Targets (M, 3) float64 of the selected points (M, 3) (see the module docstring)."""
    points = points.astype(np.float64)
    if target.kind == "positions":
        goal = np.asarray(target.positions, dtype=np.float64)
        if len(goal) == 1:
            return points + (goal[0] - points.mean(axis=0))
        if len(goal) != len(points):
            raise ValueError(
                f"target.positions: {len(goal)} positions for {len(points)} selected points; give 1 "
                "(where the selection's centroid goes) or one per selected point"
            )
        return goal
    pivot = points.mean(axis=0) if target.about == "centroid" else np.asarray(target.about)
    R = rpy_matrix(target.rotation_rpy)
    return (points - pivot) @ R.T + pivot + np.asarray(target.translation)


def resolve_task(
    task: Task, scene: SceneState, object_ids: np.ndarray, object_names, views=None
) -> tuple[np.ndarray, np.ndarray]:
    """(indices (M,) int64 of the task points, targets (M, 3) float64 in the scene's frame)."""
    idx = select_indices(task, scene, object_ids, object_names, views)
    return idx, target_positions(task.target, scene.points[idx])
