"""Annotation metrics (A.5.3) and checks against the exact truth of synthetic episodes.

A.5.3 metrics (need no ground truth):
- robot-depth reprojection L1: the robot mesh is rendered (ray cast, pointworld.robots.masks) into each
  external camera with the candidate extrinsics and the recorded joints; pixels with rendered robot whose
  observed depth lies in [0.3, 2.0] m count; |observed - rendered| is averaged over all of them (point-weighted
  over frames and cameras).
- two-view F1 @ 5 / 20 mm: each external camera's valid depth is back-projected with its extrinsics, robot
  pixels removed, cropped to the workspace; for the two clouds of a frame a point of A is a true positive
  when its nearest neighbour in B is within the threshold (precision), and vice versa (recall); counts are
  accumulated over frames and F1 = 2PR / (P + R).

Against synthetic truth (truth/ of `pointworld sim episode`): stereo depth error, extrinsic error (mm, deg),
and 3D track error per stage: each clip is tracked and lifted with (a) true depth and true extrinsics
(what 2D tracking alone costs), (b) stereo depth and true extrinsics, (c) stereo depth and the dataset
extrinsics, (d) the pipeline (stereo depth, refined extrinsics) before and after DBSCAN. A tracked point's
truth starts at the surface its first-frame pixel shows (true depth, true extrinsics, segmentation) and
follows that body's recorded pose (or the flex's vertices): sim.flows' exact factorised flows.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from pointworld.annotate.extrinsics import TRUSTED_DEPTH, pose_error
from pointworld.annotate.pipeline import AnnotateConfig, PreparedEpisode, annotate_clip, prepare_episode, select_windows
from pointworld.geometry.cameras import unproject_depth
from pointworld.robots.embodiments import Embodiment, get_embodiment
from pointworld.robots.masks import robot_ray_depth
from pointworld.sim.flows import OBJ_FLEX, OBJ_GEOM, PointAssignment, assign_flex_points, rebuild_trajectories
from pointworld.types import CameraIntrinsics

F1_THRESHOLDS = (0.005, 0.02)


# ----------------------------------------------------------------------------------------------
# A.5.3


def reprojection_l1_sums(rendered: np.ndarray, observed: np.ndarray,
                         trusted: tuple[float, float] = TRUSTED_DEPTH) -> tuple[float, int]:
    """(sum |observed - rendered|, count) over pixels with rendered robot depth whose observed depth is
    trusted. rendered / observed: (..., H, W) metres, 0 = none."""
    m = (rendered > 0) & (observed >= trusted[0]) & (observed <= trusted[1])
    return float(np.abs(observed[m] - rendered[m]).sum()), int(m.sum())


def robot_reprojection_l1(emb: Embodiment, qpos: np.ndarray, intrinsics: list[CameraIntrinsics],
                          T_base_cam: np.ndarray, depth: np.ndarray) -> float:
    """Point-weighted robot-depth L1 (m) over cameras and frames. qpos (F, nq); depth (V, F, H, W)."""
    total, count = 0.0, 0
    for v, intr in enumerate(intrinsics):
        for f in range(qpos.shape[0]):
            s, n = reprojection_l1_sums(robot_ray_depth(emb, qpos[f], intr, T_base_cam[v]), depth[v, f])
            total, count = total + s, count + n
    return total / count if count else float("nan")


def f1_counts(a: np.ndarray, b: np.ndarray, threshold: float) -> tuple[int, int, int, int]:
    """Symmetric nearest-neighbour matching of clouds a (N, 3) and b (M, 3): (tp_a, N, tp_b, M)."""
    if len(a) == 0 or len(b) == 0:
        return 0, len(a), 0, len(b)
    da, _ = cKDTree(b).query(a, k=1)
    db, _ = cKDTree(a).query(b, k=1)
    return int((da <= threshold).sum()), len(a), int((db <= threshold).sum()), len(b)


def f1_from_counts(tp_a: int, n_a: int, tp_b: int, n_b: int) -> dict[str, float]:
    p = tp_a / n_a if n_a else 0.0
    r = tp_b / n_b if n_b else 0.0
    return dict(precision=p, recall=r, f1=2 * p * r / (p + r) if p + r > 0 else 0.0)


def view_cloud(depth: np.ndarray, valid: np.ndarray, robot: np.ndarray, intr: CameraIntrinsics, T_base_cam: np.ndarray,
               low: np.ndarray, high: np.ndarray, stride: int = 2) -> np.ndarray:
    """(N, 3) base-frame points of valid, non-robot pixels (every stride-th) inside the workspace box."""
    P = unproject_depth(depth, intr, T_base_cam)[::stride, ::stride]
    keep = (valid & ~robot)[::stride, ::stride]
    keep &= np.all((P >= low) & (P <= high), axis=-1)
    return P[keep]


def two_view_f1(emb: Embodiment, qpos: np.ndarray, intrinsics: list[CameraIntrinsics], T_base_cam: np.ndarray,
                depth: np.ndarray, valid: np.ndarray, low, high, thresholds=F1_THRESHOLDS) -> dict[str, dict]:
    """Two-view precision / recall / F1 per threshold, counts accumulated over frames (cameras 0 and 1)."""
    low, high = np.asarray(low), np.asarray(high)
    sums = {t: np.zeros(4, np.int64) for t in thresholds}
    for f in range(qpos.shape[0]):
        clouds = []
        for v in range(2):
            robot = robot_ray_depth(emb, qpos[f], intrinsics[v], T_base_cam[v]) > 0
            clouds.append(view_cloud(depth[v, f], valid[v, f], robot, intrinsics[v], T_base_cam[v], low, high))
        for t in thresholds:
            sums[t] += f1_counts(clouds[0], clouds[1], t)
    return {f"{round(t * 1000)}mm": f1_from_counts(*map(int, s)) for t, s in sums.items()}


# ----------------------------------------------------------------------------------------------
# synthetic truth


@dataclass
class Truth:
    """Ground truth of a synthetic episode (see pointworld.sim.episode)."""

    meta: dict
    body_pos: np.ndarray
    body_mat: np.ndarray
    flex_vert: np.ndarray
    geom_bodyid: np.ndarray
    flex_tris: np.ndarray
    flex_tri_owner: np.ndarray
    views: dict[str, dict[str, np.ndarray]]

    def T_base_cam(self, camera: str) -> np.ndarray:
        return np.array(self.meta["T_base_cam"][camera])


def load_truth(episode: str | Path) -> Truth:
    folder = Path(episode) / "truth"
    if not (folder / "truth.json").is_file():
        raise ValueError(f"--episode: {episode} has no truth/ (only synthetic episodes from `pointworld sim "
                         "episode` carry ground truth)")
    meta = json.loads((folder / "truth.json").read_text())
    with np.load(folder / "states.npz") as s, np.load(folder / "model.npz") as m:
        states = {k: s[k] for k in ("body_pos", "body_mat", "flex_vert")}
        model = {k: m[k] for k in ("geom_bodyid", "flex_tris", "flex_tri_owner")}
    views = {}
    for cam in meta["T_base_cam"]:
        path = folder / f"{cam}.npz"
        if path.is_file():
            with np.load(path) as z:
                views[cam] = {k: z[k] for k in ("depth", "obj_type", "obj_id")}
    return Truth(meta, **states, **model, views=views)


def exact_trajectories(truth: Truth, camera: str, intr: CameraIntrinsics, raw_frames: np.ndarray,
                       query: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact trajectories of the surfaces that first-frame pixels show.

    raw_frames: (T,) recorded frame indices; query: (N, 2) (row, col). Returns positions (T, N, 3), has_truth
    (N,) (the pixel shows a non-robot surface) and body (N,) (body id, -1 for flex points).
    """
    v = truth.views[camera]
    k0 = int(raw_frames[0])
    r, c = query[:, 0], query[:, 1]
    z = v["depth"][k0, r, c].astype(np.float64)
    otype, oid = v["obj_type"][k0, r, c].astype(np.int64), v["obj_id"][k0, r, c].astype(np.int64)
    T = truth.T_base_cam(camera)
    cam = np.stack([(c - intr.cx) / intr.fx * z, (r - intr.cy) / intr.fy * z, z], -1)
    X0 = cam @ T[:3, :3].T + T[:3, 3]
    is_geom = (otype == OBJ_GEOM) & (oid >= 0)
    is_flex = (otype == OBJ_FLEX) & (oid >= 0)
    body = np.full(len(query), -1, np.int64)
    body[is_geom] = truth.geom_bodyid[oid[is_geom]]
    robot = np.isin(body, truth.meta["robot_bodies"])
    has = (z > 0) & (is_geom | is_flex) & ~robot
    n = len(query)
    local = np.zeros((n, 3))
    sel = has & is_geom
    b = body[sel]
    local[sel] = np.einsum("nji,nj->ni", truth.body_mat[k0, b], X0[sel] - truth.body_pos[k0, b])
    verts, weights, offset = np.full((n, 3), -1, np.int64), np.zeros((n, 3)), np.zeros(n)
    verts[:] = 0
    weights[:, 0] = 1.0
    for f in np.unique(oid[has & is_flex]):
        s = has & is_flex & (oid == f)
        ids, w, off = assign_flex_points(X0[s], truth.flex_tris[truth.flex_tri_owner == f], truth.flex_vert[k0])
        verts[s], weights[s], offset[s] = ids, w, off
    body_for = np.where(has & is_geom, body, np.where(has & is_flex, -1, 0))  # no-truth rows follow the world
    assign = PointAssignment(body_for, local, verts, weights, offset)
    fr = np.asarray(raw_frames)
    traj = rebuild_trajectories(assign, truth.body_pos[fr], truth.body_mat[fr], truth.flex_vert[fr])
    return traj, has, body_for


def track_errors(est: np.ndarray, visible: np.ndarray, true: np.ndarray, has: np.ndarray) -> np.ndarray:
    """Errors (m) of every visible (frame, point) pair with truth: est / true (T, N, 3), visible (T, N)."""
    m = visible & has[None]
    return np.linalg.norm(est - true, axis=-1)[m]


# ----------------------------------------------------------------------------------------------
# one synthetic episode, all metrics


def _stage_summary(errors: list[np.ndarray]) -> dict[str, float]:
    e = np.concatenate(errors) if errors else np.zeros(0)
    if not len(e):
        return dict(pairs=0)
    return dict(pairs=int(len(e)), median_mm=float(np.median(e) * 1000), mean_mm=float(e.mean() * 1000),
                p90_mm=float(np.percentile(e, 90) * 1000))


def evaluate_episode(path: str | Path, cfg: AnnotateConfig | None = None, num_clips: int = 4,
                     num_frames: int = 8, work: Path | None = None) -> dict[str, Any]:
    """All metrics of one synthetic episode (see the module docstring); num_frames spread over the episode
    for the depth/L1/F1 metrics, num_clips kept windows for the track errors."""
    from pointworld.annotate.pipeline import load_episode

    cfg = cfg or AnnotateConfig()
    ep = load_episode(path, cfg.droid_width)
    truth = load_truth(path)
    if work is not None:
        Path(work).mkdir(parents=True, exist_ok=True)
    prep = prepare_episode(ep, cfg, None if work is None else Path(work))
    al = prep.aligned
    cams = prep.cameras
    emb = get_embodiment(ep.embodiment)
    intr = [ep.cameras[c].intrinsics for c in cams]
    T_true = np.stack([truth.T_base_cam(c) for c in cams])
    T_data = np.array(prep.refinement["T_dataset"])
    T_ref = prep.T_base_cam
    # true depth on the aligned frames
    tdepth = np.stack([truth.views[c]["depth"][al.frames[c]] for c in cams]).astype(np.float32)
    tvalid = (tdepth > 0) & (tdepth <= 4.0)
    out: dict[str, Any] = dict(episode=ep.name, category=ep.metadata.get("category"))
    out["extrinsics"] = {
        name: {c: dict(zip(("mm", "deg"), pose_error(T[v], T_true[v]))) for v, c in enumerate(cams)}
        for name, T in (("dataset", T_data), ("refined", T_ref))
    }
    both = prep.valid & tvalid
    err = np.abs(prep.depth - tdepth)[both]
    out["depth"] = dict(median_abs_mm=float(np.median(err) * 1000), mean_abs_mm=float(err.mean() * 1000),
                        p90_abs_mm=float(np.percentile(err, 90) * 1000),
                        valid_fraction_of_true=float(both.sum() / max(tvalid.sum(), 1)))
    frames = np.unique(np.linspace(0, al.num_frames - 1, num_frames).round().astype(int))
    q = prep.qpos[frames]
    low, high = cfg.workspace_low, cfg.workspace_high
    out["reprojection_l1_mm"] = {
        name: 1000 * robot_reprojection_l1(emb, q, intr, T, prep.depth[:, frames])
        for name, T in (("dataset", T_data), ("refined", T_ref), ("true", T_true))
    }
    out["f1"] = {
        name: two_view_f1(emb, q, intr, T, prep.depth[:, frames], prep.valid[:, frames], low, high)
        for name, T in (("dataset", T_data), ("refined", T_ref), ("true", T_true))
    }
    out["f1"]["true_depth_true_extrinsics"] = two_view_f1(emb, q, intr, T_true, tdepth[:, frames],
                                                          tvalid[:, frames], low, high)
    windows = select_windows(prep, dataclasses.replace(cfg, max_clips=num_clips))
    stages = {"a_true_depth_true_extrinsics": (tdepth, tvalid, T_true),
              "b_stereo_depth_true_extrinsics": (prep.depth, prep.valid, T_true),
              "c_stereo_depth_dataset_extrinsics": (prep.depth, prep.valid, T_data),
              "d_pipeline_before_dbscan": None, "e_pipeline_kept": None}
    errs: dict[str, list] = {k: [] for k in stages}
    rigid_errs: dict[str, list] = {k: [] for k in stages}
    rigid_bodies = [o["body"] for o in truth.meta["objects"] if o["kind"] == "rigid"]
    kept = total = 0
    for w in windows:
        for name, override in stages.items():
            if override is None:
                if name == "e_pipeline_kept":
                    continue
                _, traces = annotate_clip(prep, w, cfg)
            else:
                _, traces = annotate_clip(prep, w, cfg, *override)
            for v, tr in enumerate(traces):
                raw = al.frames[cams[v]][tr.frames]
                true, has, body = exact_trajectories(truth, cams[v], intr[v], raw, tr.tracks.query)
                rigid = np.isin(body, rigid_bodies) & has
                errs[name].append(track_errors(tr.positions, tr.visible, true, has))
                rigid_errs[name].append(track_errors(tr.positions, tr.visible, true, rigid))
                if name == "d_pipeline_before_dbscan":
                    keep = ~tr.outlier
                    errs["e_pipeline_kept"].append(track_errors(tr.positions[:, keep], tr.visible[:, keep],
                                                                true[:, keep], has[keep]))
                    rigid_errs["e_pipeline_kept"].append(track_errors(tr.positions[:, keep], tr.visible[:, keep],
                                                                      true[:, keep], rigid[keep]))
                    kept += int(keep.sum())
                    total += len(keep)
    out["track_error"] = {k: _stage_summary(v) for k, v in errs.items()}
    out["track_error_rigid_objects"] = {k: _stage_summary(v) for k, v in rigid_errs.items()}
    out["points_kept_fraction"] = kept / total if total else None
    out["clips_evaluated"] = len(windows)
    out["refinement"] = {k: prep.refinement[k] for k in ("l1_before", "l1_after", "pixels_per_camera")
                         if k in prep.refinement}
    return out


def annotation_quality(prep: PreparedEpisode) -> dict:
    """A.5.3 metrics without truth for a prepared (real) episode: L1 and F1, dataset vs refined extrinsics."""
    emb = get_embodiment(prep.aligned.episode.embodiment)
    ep = prep.aligned.episode
    intr = [ep.cameras[c].intrinsics for c in prep.cameras]
    frames = np.unique(np.linspace(0, prep.aligned.num_frames - 1, 8).round().astype(int))
    T_data = np.array(prep.refinement["T_dataset"])
    cfg = AnnotateConfig()
    res = {}
    for name, T in (("dataset", T_data), ("refined", prep.T_base_cam)):
        res[name] = dict(
            reprojection_l1_mm=1000 * robot_reprojection_l1(emb, prep.qpos[frames], intr, T, prep.depth[:, frames]),
            f1=two_view_f1(emb, prep.qpos[frames], intr, T, prep.depth[:, frames], prep.valid[:, frames],
                           cfg.workspace_low, cfg.workspace_high))
    return res
