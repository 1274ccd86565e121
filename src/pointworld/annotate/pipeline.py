"""The A.5 annotation pipeline: a DROID-style episode -> `domain = "real"` clips in the project's shards.

Per episode: align streams to the first external camera and downsample by 2 (annotate.episode); metric
stereo depth per frame and external camera (annotate.depth); extrinsics from the dataset values refined on
robot-depth reprojection (annotate.extrinsics); A.5.4 windows (annotate.clips); per kept window, LK tracks
under workspace and non-robot masks (annotate.tracking), lifted to the base frame, DBSCAN outlier removal
and normals (annotate.postprocess). A stored clip holds the first `clip_frames` frames of its window (the
model's T = H + 1), the external cameras' points with their visibility and depth-valid flags, the refined
extrinsics (world = robot base frame), the t = 0 RGB and stereo depth, and the robot's joints and gripper
openness (robot flows are rebuilt from them by FK, as A.5 says).

Output layout: SHARDS/episodes/<episode>/ is one shard folder per episode (its own manifest, plus work/
with the cached depth and extrinsics, and done.json once finished). An interrupted run resumes: finished
episodes are skipped, cached depth/extrinsics are reused, and ShardWriter skips stored clips. Work is split
by `rank/world_size` over the sorted episode list (episode i goes to rank i mod world_size); each episode's
bytes depend only on the episode and the config, so any split gives the same episode folders, and
`merge_shards` joins them (hard links + one manifest, in episode order) into SHARDS/ itself, which
`pointworld train --data SHARDS` reads.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pointworld.annotate.clips import ClipFilterConfig, ClipWindow, filter_windows
from pointworld.annotate.depth import StereoConfig, stereo_depth, stereo_depth_right
from pointworld.annotate.droid import READ_WIDTH, read_droid_episode
from pointworld.annotate.episode import AlignedEpisode, Episode, align_episode, read_episode
from pointworld.annotate.extrinsics import RefineConfig, refine_extrinsics, robot_points_base, robot_surface
from pointworld.annotate.postprocess import PostConfig, dbscan_outliers, lift_tracks, normals_over_time
from pointworld.annotate.tracking import TrackConfig, Tracks, track_lk
from pointworld.atomic import atomic_open, atomic_write_text
from pointworld.config import config_from_dict
from pointworld.data.shards import MANIFEST_NAME, ShardWriter, _build_manifest, load_manifest
from pointworld.errors import reading
from pointworld.robots.assets import GRIPPER_ROOT_BODY
from pointworld.robots.embodiments import get_embodiment
from pointworld.robots.masks import robot_mask
from pointworld.types import CameraFlows, RawClip, RGBDView, RobotTrajectory

SHARD_PREFIX = "real"
CLIPS_PER_SHARD = 16
EPISODES_DIR = "episodes"


@dataclass(frozen=True)
class AnnotateConfig:
    """Settings of the whole pipeline."""

    downsample: int = 2
    """Keep every n-th aligned frame (A.5)."""
    droid_width: int | None = READ_WIDTH
    """Width (pixels) DROID raw stereo videos are resized to when read (None: DROID's 1280 x 720); the
    intrinsics are scaled with them. 640 (droid.READ_WIDTH, why there); 320 costs about a quarter of the time.
    Pointworld-layout episodes are read at their recorded size."""
    clip_frames: int = 11
    """Frames stored per clip (the model's H + 1); the first frames of each kept window."""
    workspace_low: tuple[float, float, float] = (0.0, -0.8, -0.1)
    """Base-frame workspace box, low corner (m): tracked points start inside it."""
    workspace_high: tuple[float, float, float] = (1.3, 0.8, 0.8)
    """Base-frame workspace box, high corner (m)."""
    robot_mask_dilation: int = 3
    """Pixels the rendered robot mask grows by (stereo edges fatten the robot)."""
    refine: bool = True
    """Refine the extrinsics (False: use the dataset's)."""
    min_points: int = 100
    """A clip keeping fewer tracked points (all cameras) is not written."""
    max_clips: int | None = None
    """Annotate at most this many kept windows per episode (evenly spread); None = all."""
    stereo: StereoConfig = field(default_factory=StereoConfig)
    refinement: RefineConfig = field(default_factory=lambda: RefineConfig(min_pixels=1000))
    clips: ClipFilterConfig = field(default_factory=ClipFilterConfig)
    tracking: TrackConfig = field(default_factory=TrackConfig)
    post: PostConfig = field(default_factory=PostConfig)


def config_json(cfg: AnnotateConfig) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


BEFORE_ADDED = {"droid_width": 320}
"""Top-level settings whose default is not what versions without them did: the value a run recorded before
the setting existed ran with (DROID videos were read at 320 pixels)."""


def resumes(started: dict, cfg: AnnotateConfig) -> bool:
    """Whether a run recorded with config `started` (its config_json) is a run of `cfg`. Settings added since it
    started count at their defaults (config_from_dict), or at their BEFORE_ADDED value, so a newer version
    resumes it unless they are changed; a setting this version does not know makes it another run."""
    started = {**BEFORE_ADDED, **started}
    try:
        return config_json(config_from_dict(AnnotateConfig, started)) == config_json(cfg)
    except (TypeError, ValueError):
        return False


# ----------------------------------------------------------------------------------------------
# per-episode preparation: depth, extrinsics, masks


@dataclass
class PreparedEpisode:
    """An aligned episode with everything clips need. V external cameras, F aligned frames.

    depth / valid: (V, F, H, W); T_base_cam: (V, 4, 4) used extrinsics; qpos: (F, 13); ee: (F, 4, 4)
    gripper mount poses; refinement: what refinement reported; timings: seconds per stage.
    """

    aligned: AlignedEpisode
    cameras: list[str]
    depth: np.ndarray
    valid: np.ndarray
    T_base_cam: np.ndarray
    qpos: np.ndarray
    ee: np.ndarray
    refinement: dict
    mask_dilation: int = 3
    timings: dict = field(default_factory=dict)
    _masks: dict = field(default_factory=dict, repr=False)

    def robot_masks(self, v: int, frames: np.ndarray) -> np.ndarray:
        """(len(frames), H, W) bool dilated robot masks of camera v (ray cast once per frame, cached)."""
        emb = get_embodiment(self.aligned.episode.embodiment)
        intr = self.aligned.episode.cameras[self.cameras[v]].intrinsics
        kernel = np.ones((2 * self.mask_dilation + 1,) * 2, np.uint8)
        out = []
        for f in frames:
            key = (v, int(f))
            if key not in self._masks:
                m = robot_mask(emb, self.qpos[f], intr, self.T_base_cam[v])
                self._masks[key] = cv2.dilate(m.astype(np.uint8), kernel) > 0 if self.mask_dilation else m
            out.append(self._masks[key])
        return np.stack(out)


def load_episode(path: str | Path, droid_width: int | None = READ_WIDTH) -> Episode:
    """A pointworld episode folder (episode.json) or a DROID raw episode folder (trajectory.h5, its videos
    resized to `droid_width`; None = as recorded)."""
    path = Path(path)
    if (path / "episode.json").is_file():
        return read_episode(path)
    if (path / "trajectory.h5").is_file():
        return read_droid_episode(path, width=droid_width)
    raise ValueError(f"--episode: {path} holds neither episode.json (pointworld layout) nor trajectory.h5 (DROID raw)")


def episode_depth(al: AlignedEpisode, cameras: list[str], cfg: AnnotateConfig, progress=None,
                  reference: str = "left"):
    """Stereo depth and validity (V, F, H, W) of every aligned frame of the external cameras, per pixel of
    the left image (reference "left") or of the right one ("right": the both-views refinement's)."""
    if reference not in ("left", "right"):
        raise ValueError(f"reference: expected 'left' or 'right', got {reference!r}")
    fn = stereo_depth if reference == "left" else stereo_depth_right
    ep = al.episode
    c0 = ep.cameras[cameras[0]].intrinsics
    depth = np.zeros((len(cameras), al.num_frames, c0.height, c0.width), np.float32)
    valid = np.zeros(depth.shape, bool)
    for v, name in enumerate(cameras):
        cam = ep.cameras[name]
        for f in range(al.num_frames):
            depth[v, f], valid[v, f] = fn(al.image(name, "left", f), al.image(name, "right", f),
                                          cam.intrinsics, cam.baseline, cfg.stereo)
            if progress is not None:
                progress()
    return depth, valid


def _cached_depth(path: Path | None, al: AlignedEpisode, cams: list[str], cfg: AnnotateConfig, progress: bool,
                  reference: str) -> tuple[np.ndarray, np.ndarray]:
    """episode_depth, read from / written to the cache file `path` (None: no cache)."""
    from tqdm import tqdm

    if path is not None and path.is_file():
        with reading(path, "depth cache", hint=f"delete {path.name} to recompute it"), \
                np.load(path, allow_pickle=False) as z:  # damaged: CorruptFileError (issue 15)
            return z["depth"], z["valid"]
    desc = "stereo depth" if reference == "left" else "stereo depth (right)"
    bar = tqdm(total=al.num_frames * len(cams), desc=desc, unit="frame", disable=not progress, dynamic_ncols=True)
    depth, valid = episode_depth(al, cams, cfg, lambda: bar.update(1), reference)
    bar.close()
    if path is not None:
        with atomic_open(path, "wb") as f:
            np.savez_compressed(f, depth=depth, valid=valid)
    return depth, valid


def prepare_episode(ep: Episode, cfg: AnnotateConfig, work: Path | None = None,
                    progress: bool = False) -> PreparedEpisode:
    """Align, compute depth (cached in work/depth.npz) and extrinsics (cached in work/extrinsics.json)."""
    timings: dict[str, float] = {}
    tic = time.perf_counter()
    al = align_episode(ep, cfg.downsample)
    cams = ep.external_cameras
    emb = get_embodiment(ep.embodiment)
    depth, valid = _cached_depth(None if work is None else work / "depth.npz", al, cams, cfg, progress, "left")
    timings["depth"] = time.perf_counter() - tic
    tic = time.perf_counter()
    qpos = emb.full_qpos(al.joints, (1.0 - al.gripper_closed)[:, None])
    T_data = np.stack([ep.cameras[c].T_base_cam for c in cams])
    ext_path = None if work is None else work / "extrinsics.json"
    if ext_path is not None and ext_path.is_file():
        with reading(ext_path, "extrinsics cache", hint=f"delete {ext_path.name} to recompute it"):
            info = json.loads(ext_path.read_text(encoding="utf-8"))
    elif cfg.refine:
        sample = robot_surface(emb, cfg.refinement.robot_points, cfg.refinement.seed)
        pts = robot_points_base(emb, sample, qpos)
        depth_right = baselines = None
        if cfg.refinement.both_views:
            # refinement only: clips use the left-referenced depth (cached as work/depth_right.npz)
            depth_right = _cached_depth(None if work is None else work / "depth_right.npz", al, cams, cfg,
                                        progress, "right")[0]
            baselines = [ep.cameras[c].baseline for c in cams]
        res = refine_extrinsics(T_data, [ep.cameras[c].intrinsics for c in cams], depth, pts, cfg.refinement,
                                depth_right=depth_right, baselines=baselines)
        info = dict(source="refined", T_base_cam=res.T_base_cam.tolist(), T_dataset=T_data.tolist(),
                    frames=res.frames.tolist(), l1_before=res.l1_before, l1_after=res.l1_after,
                    pixels_per_camera=res.pixels_per_camera)
    else:
        info = dict(source="dataset", T_base_cam=T_data.tolist(), T_dataset=T_data.tolist())
    if ext_path is not None and not ext_path.is_file():
        atomic_write_text(ext_path, json.dumps(info, indent=1) + "\n")
    T_used = np.array(info["T_base_cam"])
    timings["extrinsics"] = time.perf_counter() - tic
    tic = time.perf_counter()
    mount = emb.tree.body_index(GRIPPER_ROOT_BODY)
    ee = emb.link_poses(qpos)[:, mount]
    return PreparedEpisode(al, cams, depth, valid, T_used, qpos, ee, info, cfg.robot_mask_dilation, timings)


# ----------------------------------------------------------------------------------------------
# one clip


@dataclass
class CameraTrace:
    """What a clip's camera went through, for metrics: tracks, lifted positions (T, N, 3) and visibility
    before outlier removal, the outlier flags (N,), and the aligned frame indices (T,)."""

    tracks: Tracks
    positions: np.ndarray
    visible: np.ndarray
    outlier: np.ndarray
    frames: np.ndarray


def _workspace_mask(depth: np.ndarray, valid: np.ndarray, intr, T_base_cam: np.ndarray, cfg: AnnotateConfig):
    """(H, W) bool: valid depth whose back-projection lies inside the workspace box."""
    from pointworld.geometry.cameras import unproject_depth

    P = unproject_depth(depth, intr, T_base_cam)
    inside = np.all((P >= np.array(cfg.workspace_low)) & (P <= np.array(cfg.workspace_high)), axis=-1)
    return inside & valid


def annotate_clip(prep: PreparedEpisode, window: ClipWindow, cfg: AnnotateConfig,
                  depth: np.ndarray | None = None, valid: np.ndarray | None = None,
                  T_base_cam: np.ndarray | None = None) -> tuple[RawClip, list[CameraTrace]]:
    """Track, lift and post-process one kept window. depth/valid (V, F, H, W) and T_base_cam (V, 4, 4)
    override the prepared ones (metrics use this to swap in ground truth stage by stage)."""
    depth = prep.depth if depth is None else depth
    valid = prep.valid if valid is None else valid
    T_used = prep.T_base_cam if T_base_cam is None else T_base_cam
    ep = prep.aligned.episode
    frames = np.arange(window.start, window.start + cfg.clip_frames)
    traces, lifted, vis_all = [], [], []
    for v, name in enumerate(prep.cameras):
        intr = ep.cameras[name].intrinsics
        rgb = np.stack([prep.aligned.image(name, "left", f) for f in frames])
        gray = np.stack([cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in rgb])
        allowed = ~prep.robot_masks(v, frames)
        allowed[0] &= _workspace_mask(depth[v, frames[0]], valid[v, frames[0]], intr, T_used[v], cfg)
        tracks = track_lk(gray, allowed, cfg.tracking)
        pos, vis = lift_tracks(tracks.uv, tracks.visible, depth[v, frames], valid[v, frames], intr, T_used[v])
        traces.append(CameraTrace(tracks, pos, vis, np.zeros(len(tracks.query), bool), frames))
        lifted.append(pos)
        vis_all.append(vis)
    outlier = dbscan_outliers(np.concatenate(lifted, 1), np.concatenate(vis_all, 1), cfg.post)
    cams, start = [], 0
    for v, (name, tr) in enumerate(zip(prep.cameras, traces)):
        n = len(tr.tracks.query)
        tr.outlier = outlier[start : start + n]
        start += n
        keep = ~tr.outlier
        intr = ep.cameras[name].intrinsics
        pos, vis = tr.positions[:, keep], tr.visible[:, keep]
        normals = normals_over_time(pos, vis, T_used[v][:3, 3], cfg.post)[0]
        q = tr.tracks.query[keep]
        rgb0 = prep.aligned.image(name, "left", frames[0])
        view = RGBDView(name, rgb0.copy(), depth[v, frames[0]].copy(), intr, T_used[v].copy(),
                        depth_valid=valid[v, frames[0]].copy())
        cams.append(CameraFlows(view, pos.astype(np.float32), rgb0[q[:, 0], q[:, 1]].copy(), normals, vis,
                                valid[v, frames[0]][q[:, 0], q[:, 1]].copy()))
    robot = RobotTrajectory(ep.embodiment, prep.aligned.joints[frames].astype(np.float64),
                            (1.0 - prep.aligned.gripper_closed[frames, None]).astype(np.float32))
    meta = dict(
        category=str(ep.metadata.get("category", "droid")), source_episode=ep.name, start_frame=int(window.start),
        window_reason=window.reason, ee_translation=window.translation, ee_rotation=window.rotation,
        frame_dt=float(cfg.downsample / ep.fps), extrinsics=prep.refinement.get("source", "dataset"),
        reference_camera=prep.aligned.reference, points_before_dbscan=int(len(outlier)),
        points_kept=int((~outlier).sum()),
    )
    return RawClip(clip_id_for(ep.name, window.start), "real", tuple(cams), robot, meta), traces


def clip_id_for(episode_name: str, start: int) -> str:
    return f"real-{re.sub(r'[^A-Za-z0-9_-]', '_', episode_name)}-{int(start):05d}"


def select_windows(prep: PreparedEpisode, cfg: AnnotateConfig) -> list[ClipWindow]:
    """Kept A.5.4 windows that leave room for `clip_frames` frames, at most max_clips (evenly spread)."""
    if cfg.clip_frames > cfg.clips.window:
        raise ValueError(f"clip_frames: {cfg.clip_frames} exceeds the filter window {cfg.clips.window}")
    kept = filter_windows(prep.ee, prep.aligned.gripper_closed, cfg.clips)
    if cfg.max_clips is not None and len(kept) > cfg.max_clips:
        idx = np.linspace(0, len(kept) - 1, cfg.max_clips).round().astype(int)
        kept = [kept[i] for i in idx]
    return kept


# ----------------------------------------------------------------------------------------------
# episodes -> shards


def annotate_episode(path: str | Path, out: str | Path, cfg: AnnotateConfig | None = None,
                     progress: bool = True) -> dict[str, Any]:
    """Annotate one episode into its own shard folder `out` (resumable). Returns its summary."""
    from tqdm import tqdm

    cfg = cfg or AnnotateConfig()
    out = Path(out)
    done = out / "done.json"
    if done.is_file():
        with reading(done, "episode summary", hint="delete it to annotate the episode again"):
            return json.loads(done.read_text(encoding="utf-8"))
    tic = time.perf_counter()
    ep = load_episode(path, cfg.droid_width)
    # clip ids come from the (unique) folder name, not the name inside: two copies must not collide
    ep.metadata = dict(ep.metadata, episode_name=ep.name)
    ep.name = episode_folder_name(path)
    read_s = time.perf_counter() - tic
    work = out / "work"
    work.mkdir(parents=True, exist_ok=True)
    cfg_path = work / "config.json"
    if cfg_path.is_file():
        with reading(cfg_path, "annotation config", hint="delete it to annotate the episode again"):
            started = json.loads(cfg_path.read_text(encoding="utf-8"))
    if cfg_path.is_file() and not resumes(started, cfg):
        raise ValueError(f"{out}: was started with another configuration ({cfg_path}); use a new --out")
    atomic_write_text(cfg_path, json.dumps(config_json(cfg), indent=1, sort_keys=True) + "\n")
    prep = prepare_episode(ep, cfg, work, progress)
    windows = select_windows(prep, cfg)
    writer = ShardWriter(out, prefix=SHARD_PREFIX, max_clips_per_shard=CLIPS_PER_SHARD, resume=True)
    bar = tqdm(total=len(windows), desc=f"annotate {ep.name}", unit="clip", disable=not progress, dynamic_ncols=True)
    kept_points = total_points = too_few = 0
    tic_clips = time.perf_counter()
    with writer:
        for w in windows:
            cid = clip_id_for(ep.name, w.start)
            if cid not in writer:
                clip, _ = annotate_clip(prep, w, cfg)
                kept_points += clip.metadata["points_kept"]
                total_points += clip.metadata["points_before_dbscan"]
                if clip.metadata["points_kept"] >= cfg.min_points:
                    writer.write(clip)
                else:
                    too_few += 1
            bar.update(1)
    bar.close()
    summary = dict(episode=ep.name, aligned_frames=prep.aligned.num_frames, windows_kept=len(windows),
                   clips=writer.num_clips, skipped_too_few_points=too_few, extrinsics=prep.refinement.get("source"),
                   l1_before=prep.refinement.get("l1_before"), l1_after=prep.refinement.get("l1_after"),
                   points_kept_fraction=kept_points / total_points if total_points else None,
                   seconds=dict(read=read_s, **prep.timings, clips=time.perf_counter() - tic_clips),
                   seconds_this_run=time.perf_counter() - tic)
    atomic_write_text(done, json.dumps(summary, indent=1) + "\n")
    return summary


def episode_folder_name(path: str | Path) -> str:
    return re.sub(r"[^A-Za-z0-9_-]", "_", Path(path).resolve().name)


def shard_for_rank(items: list, rank: int, world_size: int) -> list:
    """The items of `rank` in a `world_size` split: item i goes to rank i mod world_size."""
    if world_size < 1 or not 0 <= rank < world_size:
        raise ValueError(f"--rank/--world-size: need 0 <= rank < world_size, got rank={rank}, world_size={world_size}")
    return [x for i, x in enumerate(items) if i % world_size == rank]


def annotate(episodes: list[str | Path], out: str | Path, cfg: AnnotateConfig | None = None, rank: int = 0,
             world_size: int = 1, progress: bool = True, merge: bool = True) -> dict[str, Any]:
    """Annotate this rank's share of `episodes` into out/episodes/<name>/; with world_size 1 (or merge) also
    join every finished episode folder into out/ (see merge_shards)."""
    cfg = cfg or AnnotateConfig()
    if not episodes:
        raise ValueError("--episode: give at least one episode folder")
    names = [episode_folder_name(p) for p in episodes]
    if len(set(names)) != len(names):
        raise ValueError(f"--episode: episode folder names must be unique, got {sorted(names)}")
    order = sorted(range(len(episodes)), key=lambda i: names[i])
    mine = shard_for_rank(order, rank, world_size)
    out = Path(out)
    summaries = [annotate_episode(episodes[i], out / EPISODES_DIR / names[i], cfg, progress) for i in mine]
    result = dict(rank=rank, world_size=world_size, episodes=summaries)
    if merge and world_size == 1:
        result["merged"] = merge_shards(out)
    return result


def merge_shards(out: str | Path) -> dict[str, Any]:
    """Join the finished episode folders under out/episodes/ into one shard folder `out` (hard links, or
    copies across file systems), ordered by episode name; the manifest is rebuilt from theirs."""
    out = Path(out)
    root = out / EPISODES_DIR
    if not root.is_dir():
        raise ValueError(f"--out: {out} has no {EPISODES_DIR}/ folder; run `pointworld annotate` first")
    folders = sorted(p for p in root.iterdir() if (p / "done.json").is_file())
    pending = sorted(p.name for p in root.iterdir() if p.is_dir() and not (p / "done.json").is_file())
    shards, n = [], 0
    for folder in folders:
        for entry in load_manifest(folder)["shards"]:
            name = f"{SHARD_PREFIX}-{n:06d}.tar"
            target = out / name
            tmp = out / f".{name}.tmp"
            if tmp.exists():
                tmp.unlink()
            try:
                os.link(folder / entry["file"], tmp)
            except OSError:
                import shutil

                shutil.copyfile(folder / entry["file"], tmp)
            os.replace(tmp, target)
            shards.append(dict(entry, file=name))
            n += 1
    for stale in out.glob(f"{SHARD_PREFIX}-*.tar"):
        if int(stale.stem.split("-")[-1]) >= n:
            stale.unlink()
    manifest = _build_manifest(SHARD_PREFIX, CLIPS_PER_SHARD, shards,
                               dict(episodes=[p.name for p in folders], pending_episodes=pending))
    atomic_write_text(out / MANIFEST_NAME, json.dumps(manifest, indent=1) + "\n")
    return dict(episodes=len(folders), pending=pending, shards=n, clips=manifest["num_clips"])
