"""Reader for DROID's raw episode release -> pointworld Episode.

Layout of one raw episode, from DROID's documentation (docs/the-droid-dataset.md) and code
(droid/postprocessing/parse.py, droid/robot_env.py, droid/camera_utils/recording_readers/mp4_reader.py,
droid/misc/transformations.py)::

    <episode>/metadata_*.json                   building, collector, ..., camera serials
    <episode>/trajectory.h5                     low-dimensional data, one row per control step (15 Hz)
    <episode>/recordings/MP4/<serial>.mp4       left image only
    <episode>/recordings/MP4/<serial>-stereo.mp4  left | right side by side (what this reader uses)
    <episode>/recordings/SVO/<serial>.svo       raw ZED recording (needs the ZED SDK; not read here)

trajectory.h5 keys used (confirmed in DROID's code):
    observation/robot_state/joint_positions       (T, 7) rad
    observation/robot_state/gripper_position      (T,) 0 = open .. 1 = closed
    observation/timestamp/robot_state/robot_timestamp_seconds, robot_timestamp_nanos   (T,)
    observation/timestamp/cameras/<serial>_estimated_capture                           (T,) ms
    observation/camera_type/<serial>              0 = hand (wrist) camera, else external ("varied")
    observation/camera_extrinsics/<serial>_left   (T, 6) camera pose in the robot base frame:
                                                  x, y, z, then Euler angles 'xyz' (scipy convention)
Not confirmed (read when present, otherwise the fallbacks below):
    observation/camera_intrinsics/<serial>_left   (T, 3, 3) — written by DROID's RobotEnv observation,
        but whether the released files keep it is not documented; without it the reader raises unless
        `intrinsics` are passed. They are taken to be at the ZED's HD720 capture size and scaled to the video.
    The stereo baseline is not in trajectory.h5 (it lives in the SVO calibration): ZED 2 = 0.12 m for
        external cameras, ZED Mini = 0.063 m for the wrist camera unless `baselines` says otherwise.
    MP4 frame i is taken to show control step i (DROID records them in lockstep); an `<file>_timestamps.json`
        beside the MP4 (what DROID's MP4Reader looks for) overrides the step timestamps when present.
    The MP4 halves are assumed rectified (the ZED SDK exports rectified views).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from pointworld.annotate.episode import Episode, EpisodeCamera
from pointworld.types import CameraIntrinsics

CAPTURE_SIZE = (1280, 720)
"""ZED HD720, the resolution DROID's intrinsics refer to (width, height)."""
READ_WIDTH = 640
"""Default width DROID's videos are resized to when read (AnnotateConfig.droid_width): half the capture size. On the
held-out simulated episodes 640 x 360 brought every camera's refined extrinsics within 5 mm / 0.5 deg, where
320 x 180 left 2 of 30 outside."""
ZED2_BASELINE = 0.12
ZED_MINI_BASELINE = 0.063
DROID_FPS = 15.0


def droid_pose_to_matrix(pose: np.ndarray) -> np.ndarray:
    """DROID [x, y, z, rx, ry, rz] ('xyz' Euler, radians) -> (4, 4) T_base_cam."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", pose[3:6]).as_matrix()
    T[:3, 3] = pose[:3]
    return T


def _h5py():
    try:
        import h5py
    except ImportError:
        raise ValueError("reading DROID trajectory.h5 needs h5py: pip install 'pointworld[droid]' (h5py==3.16.0)") \
            from None
    return h5py


def read_stereo_mp4(path: Path, width: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Side-by-side stereo MP4 -> left, right (N, H, W, 3) uint8 RGB, optionally resized to `width`."""
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise ValueError(f"{path}: cannot open the stereo video")
    left, right = [], []
    try:
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            half = frame.shape[1] // 2
            for side, img in ((left, frame[:, :half]), (right, frame[:, half : 2 * half])):
                if width is not None and img.shape[1] != width:
                    h = int(round(img.shape[0] * width / img.shape[1]))
                    img = cv2.resize(img, (width, h), interpolation=cv2.INTER_AREA)
                side.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
    finally:
        cap.release()
    if not left:
        raise ValueError(f"{path}: the stereo video has no frames")
    return np.stack(left), np.stack(right)


def read_droid_episode(folder: str | Path, width: int | None = READ_WIDTH,
                       intrinsics: dict[str, np.ndarray] | None = None,
                       baselines: dict[str, float] | None = None) -> Episode:
    """Read a DROID raw episode folder (see the module docstring); images resized to `width` (None = as is).

    intrinsics: optional {serial: (3, 3) K at CAPTURE_SIZE} when trajectory.h5 has none; baselines: optional
    {serial: metres}.
    """
    folder = Path(folder)
    h5path = folder / "trajectory.h5"
    if not h5path.is_file():
        raise ValueError(f"--episode: {folder} has no trajectory.h5 (not a DROID raw episode)")
    h5py = _h5py()
    meta = {}
    for m in sorted(folder.glob("metadata_*.json")):
        meta = json.loads(m.read_text())
        break
    with h5py.File(h5path, "r") as h5:
        obs = h5["observation"]
        for key in ("robot_state", "timestamp", "camera_type", "camera_extrinsics"):
            if key not in obs:
                raise ValueError(f"{h5path}: missing observation/{key}")
        q = np.asarray(obs["robot_state"]["joint_positions"], dtype=np.float64)
        g = np.asarray(obs["robot_state"]["gripper_position"], dtype=np.float64).reshape(-1)
        ts = obs["timestamp"]["robot_state"]
        t_robot = np.asarray(ts["robot_timestamp_seconds"], np.float64) + 1e-9 * np.asarray(ts["robot_timestamp_nanos"],
                                                                                              np.float64)
        serials = sorted(obs["camera_type"].keys())
        types = {s: int(np.asarray(obs["camera_type"][s]).reshape(-1)[0]) for s in serials}
        extr = {s: np.asarray(obs["camera_extrinsics"][f"{s}_left"])[0] for s in serials
                if f"{s}_left" in obs["camera_extrinsics"]}
        intr_h5 = {}
        if "camera_intrinsics" in obs:
            for s in serials:
                if f"{s}_left" in obs["camera_intrinsics"]:
                    intr_h5[s] = np.asarray(obs["camera_intrinsics"][f"{s}_left"])[0]
        cam_ts = {}
        for s in serials:
            key = f"{s}_estimated_capture"
            if key in obs["timestamp"]["cameras"]:
                cam_ts[s] = np.asarray(obs["timestamp"]["cameras"][key], np.float64) / 1000.0
    t0 = t_robot[0]
    cams = {}
    ext_i = 0
    for s in serials:
        mp4 = folder / "recordings" / "MP4" / f"{s}-stereo.mp4"
        if not mp4.is_file():
            raise ValueError(f"{folder}: stereo stream missing for camera {s} (expected {mp4.relative_to(folder)})")
        left, right = read_stereo_mp4(mp4, width)
        stamp_file = mp4.with_name(mp4.stem + "_timestamps.json")
        if stamp_file.is_file():
            stamps = np.asarray(json.loads(stamp_file.read_text()), np.float64) / 1000.0
        elif s in cam_ts:
            stamps = cam_ts[s]
        else:
            raise ValueError(f"{h5path}: no timestamps for camera {s} (observation/timestamp/cameras/"
                             f"{s}_estimated_capture)")
        n = min(len(stamps), len(left))
        K = (intrinsics or {}).get(s, intr_h5.get(s))
        if K is None:
            raise ValueError(f"camera {s}: no intrinsics in trajectory.h5 (observation/camera_intrinsics/{s}_left); "
                             "pass intrinsics={serial: K} from the SVO calibration")
        intr = CameraIntrinsics.from_matrix(K, *CAPTURE_SIZE).scaled(left.shape[2], left.shape[1])
        wrist = types[s] == 0
        name = "wrist" if wrist else f"ext{ext_i + 1}"
        ext_i += 0 if wrist else 1
        base = (baselines or {}).get(s, ZED_MINI_BASELINE if wrist else ZED2_BASELINE)
        if not wrist and s not in extr:
            raise ValueError(f"{h5path}: no extrinsics for external camera {s}")
        cams[name] = EpisodeCamera(name, "wrist" if wrist else "external", intr, float(base), stamps[:n] - t0,
                                   left[:n], right[:n], T_base_cam=None if wrist else droid_pose_to_matrix(extr[s]))
    return Episode(folder.name, "droid_panda_2f85", DROID_FPS, t_robot - t0, q, np.clip(g, 0.0, 1.0), cams,
                   dict(source="droid raw", serials={n: s for n, s in zip(cams, serials)}, **{
                       k: meta[k] for k in ("uuid", "building", "scene_id", "robot_serial") if k in meta}))
