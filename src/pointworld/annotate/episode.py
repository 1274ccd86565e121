"""The pointworld episode layout (a DROID-style raw robot episode), its reader/writer and time alignment.

An episode folder::

    episode.json            format, version, embodiment, nominal fps, cameras (see below), metadata
    robot.npz               timestamps (N_r,) float64 s; joint_positions (N_r, 7) float64 rad;
                            gripper_position (N_r,) float64 in [0, 1], DROID's convention: 0 = open, 1 = closed
    cameras/<name>.npz      timestamps (N_c,) float64 s; left, right (N_c, H, W, 3) uint8 RGB (rectified pair)
    truth/                  synthetic episodes only (see pointworld.sim.episode); never read by the pipeline

`episode.json["cameras"][name]` holds: kind ("external" or "wrist"); intrinsics {fx, fy, cx, cy, width,
height} of the rectified left image (the right image shares them); baseline (m, the right camera sits at
+baseline along the left camera's x axis); for external cameras `T_base_cam` (4x4, the dataset's extrinsics:
camera -> robot base frame, which may be off by a few cm and degrees); for the wrist camera `T_ee_cam` (4x4,
camera -> gripper mount body `robotiq_85_adapter_link`, the A.5.2 gripper-to-wrist transform).

Time alignment (A.5): every stream is matched to a reference stream (the first external camera) by binary
search for the nearest timestamp; a match farther than `max_offset` seconds raises ValueError naming the
stream. Then every second aligned frame is kept (downsampling by 2).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pointworld.atomic import atomic_open, atomic_write_text
from pointworld.errors import CorruptFileError, reading
from pointworld.types import CameraIntrinsics, check_rigid_transform

FORMAT = "pointworld-episode"
VERSION = 1
CAMERA_KINDS = ("external", "wrist")


@dataclass
class EpisodeCamera:
    """One stereo camera. left/right: (N, H, W, 3) uint8; timestamps: (N,) float64 s, increasing;
    T_base_cam: dataset extrinsics (external cameras); T_ee_cam: wrist mount (wrist camera)."""

    name: str
    kind: str
    intrinsics: CameraIntrinsics
    baseline: float
    timestamps: np.ndarray
    left: np.ndarray
    right: np.ndarray
    T_base_cam: np.ndarray | None = None
    T_ee_cam: np.ndarray | None = None

    def __post_init__(self) -> None:
        where = f"cameras[{self.name}]"
        if self.kind not in CAMERA_KINDS:
            raise ValueError(f"{where}.kind: expected one of {CAMERA_KINDS}, got {self.kind!r}")
        if not (np.isfinite(self.baseline) and self.baseline > 0):
            raise ValueError(f"{where}.baseline: expected a positive stereo baseline in metres, got {self.baseline}")
        _check_timestamps(f"{where}.timestamps", self.timestamps)
        h, w = self.intrinsics.height, self.intrinsics.width
        for side in ("left", "right"):
            img = getattr(self, side)
            if img is None:
                raise ValueError(f"{where}.{side}: stream missing; an episode needs both stereo images")
            if img.dtype != np.uint8 or img.ndim != 4 or img.shape[1:] != (h, w, 3):
                raise ValueError(f"{where}.{side}: expected (N, {h}, {w}, 3) uint8, got {img.shape} {img.dtype}")
            if img.shape[0] != len(self.timestamps):
                raise ValueError(f"{where}.{side}: {img.shape[0]} frames but {len(self.timestamps)} timestamps")
        if self.kind == "external":
            if self.T_base_cam is None:
                raise ValueError(f"{where}.T_base_cam: an external camera needs the dataset extrinsics")
            check_rigid_transform(f"{where}.T_base_cam", np.asarray(self.T_base_cam, dtype=np.float64))
        if self.kind == "wrist" and self.T_ee_cam is not None:
            check_rigid_transform(f"{where}.T_ee_cam", np.asarray(self.T_ee_cam, dtype=np.float64))


@dataclass
class Episode:
    """A raw episode: robot states and stereo cameras, each stream with its own timestamps."""

    name: str
    embodiment: str
    fps: float
    robot_timestamps: np.ndarray
    joint_positions: np.ndarray
    gripper_position: np.ndarray
    cameras: dict[str, EpisodeCamera]
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        _check_timestamps("robot.timestamps", self.robot_timestamps)
        n = len(self.robot_timestamps)
        q = np.asarray(self.joint_positions)
        if q.ndim != 2 or q.shape != (n, 7):
            raise ValueError(f"robot.joint_positions: expected ({n}, 7), got {q.shape}")
        bad = ~np.isfinite(q)
        if bad.any():
            frames = np.nonzero(bad.any(1))[0]
            raise ValueError(f"robot.joint_positions: NaN/inf at {len(frames)} frames (first {frames[:5].tolist()}); "
                             "drop or repair those frames")
        g = np.asarray(self.gripper_position)
        if g.shape != (n,) or not np.isfinite(g).all():
            raise ValueError(f"robot.gripper_position: expected ({n},) finite values, got {g.shape}")
        if (g < -1e-6).any() or (g > 1 + 1e-6).any():
            raise ValueError("robot.gripper_position: expected values in [0, 1] (0 = open, 1 = closed)")
        if not self.cameras:
            raise ValueError("cameras: an episode needs at least one external camera")
        if not self.external_cameras:
            raise ValueError(f"cameras: no external camera among {list(self.cameras)}")

    @property
    def external_cameras(self) -> list[str]:
        return [n for n, c in self.cameras.items() if c.kind == "external"]

    @property
    def wrist_camera(self) -> str | None:
        return next((n for n, c in self.cameras.items() if c.kind == "wrist"), None)


def _check_timestamps(name: str, ts: np.ndarray) -> None:
    ts = np.asarray(ts)
    if ts.ndim != 1 or len(ts) < 2:
        raise ValueError(f"{name}: expected at least 2 timestamps in a 1-D array, got shape {ts.shape}")
    if not np.isfinite(ts).all():
        raise ValueError(f"{name}: non-finite timestamps")
    if (np.diff(ts) <= 0).any():
        raise ValueError(f"{name}: timestamps must increase strictly")


# ----------------------------------------------------------------------------------------------
# read / write


def _intrinsics_json(k: CameraIntrinsics) -> dict:
    return dict(fx=k.fx, fy=k.fy, cx=k.cx, cy=k.cy, width=k.width, height=k.height)


def write_episode(episode: Episode, out: str | Path) -> Path:
    """Write `episode` into folder `out` (atomic per file). Returns the folder."""
    out = Path(out)
    (out / "cameras").mkdir(parents=True, exist_ok=True)
    cams = {}
    for name, c in episode.cameras.items():
        entry = dict(kind=c.kind, intrinsics=_intrinsics_json(c.intrinsics), baseline=float(c.baseline))
        if c.T_base_cam is not None:
            entry["T_base_cam"] = np.asarray(c.T_base_cam, dtype=np.float64).tolist()
        if c.T_ee_cam is not None:
            entry["T_ee_cam"] = np.asarray(c.T_ee_cam, dtype=np.float64).tolist()
        cams[name] = entry
        _save_npz(out / "cameras" / f"{name}.npz", timestamps=c.timestamps.astype(np.float64), left=c.left,
                  right=c.right)
    _save_npz(out / "robot.npz", timestamps=episode.robot_timestamps.astype(np.float64),
              joint_positions=episode.joint_positions.astype(np.float64),
              gripper_position=episode.gripper_position.astype(np.float64))
    meta = dict(format=FORMAT, version=VERSION, name=episode.name, embodiment=episode.embodiment,
                fps=float(episode.fps), cameras=cams, metadata=episode.metadata)
    atomic_write_text(out / "episode.json", json.dumps(meta, indent=1, sort_keys=True) + "\n")
    return out


def _save_npz(path: Path, **arrays: np.ndarray) -> None:
    with atomic_open(path, "wb") as f:
        np.savez_compressed(f, **arrays)


def _load_npz(path: Path, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise ValueError(f"{path}: stream file missing")
    with reading(path, "episode stream file"), np.load(path, allow_pickle=False) as z:
        missing = [k for k in keys if k not in z.files]
        if missing:
            raise CorruptFileError(path, f"missing stream(s) {missing}; present: {z.files}")
        return {k: z[k] for k in keys}


def read_episode(folder: str | Path) -> Episode:
    """Read and validate an episode folder (see the module docstring)."""
    folder = Path(folder)
    meta_path = folder / "episode.json"
    if not meta_path.is_file():
        raise ValueError(f"--episode: {folder} has no episode.json (not a pointworld episode; for DROID raw "
                         "folders use pointworld.annotate.droid.read_droid_episode)")
    with reading(meta_path, "episode.json"):  # damaged files: CorruptFileError naming them (issue 15)
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    if not isinstance(meta, dict) or meta.get("format") != FORMAT or meta.get("version") != VERSION:
        got = (meta.get("format"), meta.get("version")) if isinstance(meta, dict) else type(meta).__name__
        raise CorruptFileError(meta_path, f"expected format {FORMAT!r} version {VERSION}, got {got!r}")
    robot = _load_npz(folder / "robot.npz", ("timestamps", "joint_positions", "gripper_position"))
    cams = {}
    with reading(meta_path, "episode.json camera entry"):
        for name, c in meta["cameras"].items():
            z = _load_npz(folder / "cameras" / f"{name}.npz", ("timestamps", "left", "right"))
            cams[name] = EpisodeCamera(
                name=name, kind=c["kind"], intrinsics=CameraIntrinsics(**c["intrinsics"]),
                baseline=float(c["baseline"]), timestamps=z["timestamps"], left=z["left"], right=z["right"],
                T_base_cam=np.array(c["T_base_cam"]) if "T_base_cam" in c else None,
                T_ee_cam=np.array(c["T_ee_cam"]) if "T_ee_cam" in c else None,
            )
        name, embodiment, fps = meta["name"], meta["embodiment"], float(meta["fps"])
    return Episode(name, embodiment, fps, robot["timestamps"], robot["joint_positions"], robot["gripper_position"],
                   cams, meta.get("metadata", {}))


# ----------------------------------------------------------------------------------------------
# alignment


def nearest_indices(reference: np.ndarray, stream: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each reference time, the index of the nearest stream time (binary search) and |offset| in s.

    reference: (M,) and stream: (N,) increasing float timestamps -> (M,) int64, (M,) float64.
    """
    stream = np.asarray(stream, dtype=np.float64)
    ref = np.asarray(reference, dtype=np.float64)
    right = np.clip(np.searchsorted(stream, ref), 1, len(stream) - 1)
    left = right - 1
    pick = np.where(np.abs(stream[left] - ref) <= np.abs(stream[right] - ref), left, right)
    return pick.astype(np.int64), np.abs(stream[pick] - ref)


@dataclass
class AlignedEpisode:
    """All streams resampled onto the reference frames (after downsampling). F frames.

    times: (F,) s; joints: (F, 7); gripper_closed: (F,) DROID gripper position; frames[name]: (F,) indices
    into that camera's own streams; source_frames: (F,) indices into the reference camera.
    """

    episode: Episode
    reference: str
    times: np.ndarray
    joints: np.ndarray
    gripper_closed: np.ndarray
    frames: dict[str, np.ndarray]

    @property
    def num_frames(self) -> int:
        return int(len(self.times))

    def image(self, camera: str, side: str, f: int) -> np.ndarray:
        """(H, W, 3) uint8 image of aligned frame f."""
        return getattr(self.episode.cameras[camera], side)[self.frames[camera][f]]


def align_episode(episode: Episode, downsample: int = 2, max_offset: float | None = None) -> AlignedEpisode:
    """Align every stream to the first external camera (nearest timestamp) and keep every `downsample`-th frame.

    max_offset: largest allowed |time offset| of a match (default: half the nominal frame period); a stream
    whose match is farther (clocks out of sync, a gap in the recording) raises ValueError naming it.
    """
    if downsample < 1:
        raise ValueError(f"downsample: must be >= 1, got {downsample}")
    limit = 0.5 / episode.fps if max_offset is None else float(max_offset)
    ref_name = episode.external_cameras[0]
    ref = episode.cameras[ref_name].timestamps[::downsample]
    frames = {}
    for name, cam in episode.cameras.items():
        idx, off = nearest_indices(ref, cam.timestamps)
        _check_offsets(f"cameras[{name}].timestamps", off, limit)
        frames[name] = idx
    idx, off = nearest_indices(ref, episode.robot_timestamps)
    _check_offsets("robot.timestamps", off, limit)
    return AlignedEpisode(episode, ref_name, ref.copy(), episode.joint_positions[idx].copy(),
                          episode.gripper_position[idx].copy(), frames)


def _check_offsets(name: str, offsets: np.ndarray, limit: float) -> None:
    worst = float(offsets.max())
    if worst > limit:
        k = int(offsets.argmax())
        raise ValueError(f"{name}: timestamps do not match the reference stream (frame {k} is {worst * 1e3:.1f} ms "
                         f"from its nearest match, limit {limit * 1e3:.1f} ms); the streams are not synchronised")
