"""The released PointWorld WebDataset layout (NVlabs/PointWorld `data` branch, DROID domain): read and write.

One record per clip, members `<key>.<field>`; per camera `<cam>` (e.g. `camera_20521388`), T frames, N points:

| field                              | stored           | decoded as (what the release's loader sees)         |
|------------------------------------|------------------|-----------------------------------------------------|
| <cam>_scene_flows.npy              | float16 (T,N,3)  | float32 world positions, metres (robot base frame)  |
| <cam>_scene_colors.npy             | uint8 (T,N,3)    | RGB 0..255                                          |
| <cam>_scene_normals.npy            | int8 (T,N,3)     | float32 = int8 / 127                                |
| <cam>_scene_visibility.npy         | bool (T,N)       |                                                     |
| <cam>_scene_depth_valid_mask.npy   | bool (T,N)       |                                                     |
| <cam>_initial_rgb.jpg              | JPEG             | (H,W,3) uint8 RGB (OpenCV decode, BGR -> RGB)       |
| <cam>_initial_depth.npy            | uint16 (H,W) mm  | float32 metres = mm / 1000                          |
| <cam>_intrinsic.npy                | float32 (3,3)    | pinhole K, pixels                                   |
| <cam>_extrinsic.npy                | float32 (4,4)    | WORLD -> CAMERA (OpenCV axes): the inverse of ours  |
| joint_positions.npy                | float32 (T,7)    | Franka joints, radians                              |
| gripper_positions.npy              | float32 (T,)     | Robotiq finger_joint angle, radians (0 open, 0.8 closed) |
| gripper_open.npy                   | bool (T,)        |                                                     |
| gripper_pose.npy                   | float32 (T,7)    | gripper base pose [x y z qx qy qz qw]; unused by the model |

OfficialClip keeps the stored arrays (so a read -> write is exact); `decoded()` gives the loader's view.
Members this module does not know are kept as bytes and written back; pickled members (`.pyd`, `.pkl`,
the BEHAVIOR domain's mesh trajectories) are refused rather than unpickled. Our clip ids allow only
[A-Za-z0-9_-], so a release key's other characters become '-' (the key itself is kept in the metadata).
`to_raw_clip` / `from_raw_clip` map to and from our RawClip (data/shards.py): T_world_cam = inverse of the
extrinsic; our colours, normals and depth-valid flags are the t = 0 ones (the release's per-frame copies of
them are constant in DROID clips and only t = 0 reaches the model); openness = 1 - finger_joint / 0.8.
Export quantises (float16 flows, int8 normals, JPEG, whole millimetres); the stored official fields of an
imported clip that our RawClip cannot hold (the JPEG bytes, the robot arrays, per-frame depth-valid flags
where they change over the frames) ride in its metadata, so import -> export writes the same records again.
"""

from __future__ import annotations

import io
import os
import re
import tarfile
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pointworld.atomic import atomic_open
from pointworld.data.npy import load_npy
from pointworld.errors import CorruptFileError, reading
from pointworld.types import CameraFlows, CameraIntrinsics, RawClip, RGBDView, RobotTrajectory

CAMERA_FIELDS = ("scene_flows", "scene_colors", "scene_normals", "scene_visibility", "scene_depth_valid_mask",
                 "initial_rgb", "initial_depth", "intrinsic", "extrinsic")  # fmt: skip
CAMERA_DTYPES = {"scene_flows": np.float16, "scene_colors": np.uint8, "scene_normals": np.int8,
                 "scene_visibility": np.bool_, "scene_depth_valid_mask": np.bool_, "initial_depth": np.uint16,
                 "intrinsic": np.float32, "extrinsic": np.float32}  # fmt: skip
CLIP_DTYPES = {"joint_positions": np.float32, "gripper_positions": np.float32, "gripper_open": np.bool_,
               "gripper_pose": np.float32}  # fmt: skip
NORMAL_SCALE = 127.0
FINGER_CLOSED = 0.8  # rad: Robotiq 2F-85 finger_joint when closed
EMBODIMENT = "droid_panda_2f85"
WRIST_BODY = "robotiq_85_adapter_link"
JPEG_QUALITY = 95
METADATA_KEY = "official"


@dataclass
class OfficialCamera:
    """One camera of a record, as stored (dtypes as in the module table)."""

    name: str
    scene_flows: np.ndarray
    scene_colors: np.ndarray
    scene_normals: np.ndarray
    scene_visibility: np.ndarray
    scene_depth_valid_mask: np.ndarray
    initial_rgb: bytes
    initial_depth: np.ndarray
    intrinsic: np.ndarray
    extrinsic: np.ndarray

    def __post_init__(self) -> None:
        T, n = self.scene_flows.shape[:2]
        shapes = {"scene_flows": (T, n, 3), "scene_colors": (T, n, 3), "scene_normals": (T, n, 3),
                  "scene_visibility": (T, n), "scene_depth_valid_mask": (T, n), "intrinsic": (3, 3),
                  "extrinsic": (4, 4)}  # fmt: skip
        for name, shape in shapes.items():
            value = getattr(self, name)
            if value.shape != shape or value.dtype != CAMERA_DTYPES[name]:
                raise ValueError(f"{self.name}_{name}: expected {np.dtype(CAMERA_DTYPES[name])} {shape}, "
                                 f"got {value.dtype} {value.shape}")  # fmt: skip
        if self.initial_depth.ndim != 2 or self.initial_depth.dtype != np.uint16:
            raise ValueError(f"{self.name}_initial_depth: expected uint16 (H, W) millimetres, got "
                             f"{self.initial_depth.dtype} {self.initial_depth.shape}")  # fmt: skip

    def rgb(self) -> np.ndarray:
        """(H, W, 3) uint8 RGB, decoded as the release decodes it."""
        import cv2

        img = cv2.imdecode(np.frombuffer(self.initial_rgb, dtype=np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError(f"{self.name}_initial_rgb.jpg: not a decodable JPEG")
        return np.ascontiguousarray(img[..., ::-1])

    def depth(self) -> np.ndarray:
        """(H, W) float32 metres."""
        return self.initial_depth.astype(np.float32) / 1000.0

    def flows(self) -> np.ndarray:
        return self.scene_flows.astype(np.float32)

    def normals(self) -> np.ndarray:
        return self.scene_normals.astype(np.float32) / NORMAL_SCALE


@dataclass
class OfficialClip:
    """One record: its key, cameras in stored (sorted) order, the robot arrays, unknown members as bytes."""

    key: str
    cameras: list[OfficialCamera]
    joint_positions: np.ndarray
    gripper_positions: np.ndarray
    gripper_open: np.ndarray
    gripper_pose: np.ndarray
    extra: dict[str, bytes] = field(default_factory=dict)

    def camera(self, name: str) -> OfficialCamera:
        for cam in self.cameras:
            if cam.name == name:
                return cam
        raise ValueError(f"camera: {self.key} has no camera {name!r} (has {[c.name for c in self.cameras]})")


# ------------------------------------------------------------------------------------------------ reading


def _load_npy(data: bytes, where: str) -> np.ndarray:
    try:
        return load_npy(data)
    except ValueError as exc:
        raise ValueError(f"{where}: not a plain .npy array ({exc})") from None


def _records(path: Path) -> Iterator[tuple[str, dict[str, bytes]]]:
    """(key, {field: bytes}) per record, in file order (members of a record are contiguous)."""
    key, fields = None, {}
    with tarfile.open(path) as tar:
        for member in _checked_members(path, tar):
            if not member.isfile():
                continue
            base = member.name.rsplit("/", 1)[-1]
            if "." not in base:
                raise ValueError(f"{path}: member {member.name!r} has no '<key>.<field>' name")
            k, f = base.split(".", 1)
            if k != key:
                if key is not None:
                    yield key, fields
                key, fields = k, {}
            if f in fields:
                raise ValueError(f"{path}: record {k!r} has member {f!r} twice")
            fields[f] = tar.extractfile(member).read()
    if key is not None:
        yield key, fields


def _checked_members(path: Path, tar: tarfile.TarFile) -> Iterator[tarfile.TarInfo]:
    """The members of an open tar, raising CorruptFileError for a torn one: tarfile reads a member cut short,
    and a tar cut at a member boundary, as whole (issue 15)."""
    size = path.stat().st_size
    for member in tar:
        if member.offset_data + member.size > size:
            raise CorruptFileError(path, f"truncated tar (member {member.name!r} runs past the end)")
        yield member
    with open(path, "rb") as fh:  # a whole tar ends with two zero blocks after its last member
        fh.seek(tar.offset)
        marker = fh.read(2 * tarfile.BLOCKSIZE)
    if len(marker) < 2 * tarfile.BLOCKSIZE or marker.count(0) != len(marker):
        raise CorruptFileError(path, f"truncated tar (no end-of-archive marker at byte {tar.offset})")


def decode_record(key: str, fields: dict[str, bytes], where: str = "") -> OfficialClip:
    """An OfficialClip from a record's member bytes (raises ValueError naming the member)."""
    where = where or key
    pickled = sorted(f for f in fields if f.endswith((".pyd", ".pkl")))
    if pickled:
        raise ValueError(f"{where}: pickled members {pickled} (BEHAVIOR-domain records) are not read: unpickling "
                         "runs code; only the DROID layout (.npy and .jpg members) is supported")  # fmt: skip
    cams = sorted({f[: -len("_initial_rgb.jpg")] for f in fields if f.endswith("_initial_rgb.jpg")})
    if not cams:
        raise ValueError(f"{where}: no '<camera>_initial_rgb.jpg' member; not an official DROID record")
    used, cameras = set(), []
    for cam in cams:
        arrays: dict = {}
        for name in CAMERA_FIELDS:
            member = f"{cam}_{name}." + ("jpg" if name == "initial_rgb" else "npy")
            if member not in fields:
                raise ValueError(f"{where}: missing member {member}")
            used.add(member)
            arrays[name] = fields[member] if name == "initial_rgb" else _load_npy(fields[member], f"{where}.{member}")
        cameras.append(OfficialCamera(name=cam, **arrays))
    robot = {}
    for name, dtype in CLIP_DTYPES.items():
        member = f"{name}.npy"
        if member not in fields:
            raise ValueError(f"{where}: missing member {member}")
        used.add(member)
        robot[name] = _load_npy(fields[member], f"{where}.{member}")
        if robot[name].dtype != dtype:
            raise ValueError(f"{where}.{member}: expected {np.dtype(dtype)}, got {robot[name].dtype}")
    extra = {f: v for f, v in fields.items() if f not in used}
    return OfficialClip(key=key, cameras=cameras, extra=extra, **robot)


def read_official_shard(path: str | os.PathLike) -> Iterator[OfficialClip]:
    """Every record of one official .tar shard, in file order."""
    path = Path(path)
    with reading(path, "official WebDataset shard"):  # torn or foreign bytes: CorruptFileError naming it (issue 15)
        for key, fields in _records(path):
            yield decode_record(key, fields, f"{path.name}:{key}")


def official_shard_files(root: str | os.PathLike) -> list[Path]:
    """The .tar shards of an official WDS folder (searched recursively: train/ and test/ splits), sorted."""
    root = Path(root)
    if root.is_file():
        return [root]
    files = sorted(root.rglob("*.tar"))
    if not files:
        raise FileNotFoundError(f"data: no .tar shards under {root}")
    return files


def is_official_layout(root: str | os.PathLike) -> bool:
    """True when the first record of the first shard under root is in the official layout (not ours)."""
    try:
        first = official_shard_files(root)[0]
        _, fields = next(_records(first))
    except (OSError, ValueError, StopIteration, tarfile.TarError):
        return False
    return any(f.endswith("_initial_rgb.jpg") for f in fields) and "joint_positions.npy" in fields


# ------------------------------------------------------------------------------------------------ writing


def _npy(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(array), allow_pickle=False)
    return buf.getvalue()


def encode_record(clip: OfficialClip) -> dict[str, bytes]:
    fields: dict[str, bytes] = {}
    for cam in clip.cameras:
        for name in CAMERA_FIELDS:
            if name == "initial_rgb":
                fields[f"{cam.name}_initial_rgb.jpg"] = cam.initial_rgb
            else:
                fields[f"{cam.name}_{name}.npy"] = _npy(getattr(cam, name))
    for name in CLIP_DTYPES:
        fields[f"{name}.npy"] = _npy(getattr(clip, name))
    fields.update(clip.extra)
    return fields


def write_official_shard(path: str | os.PathLike, clips: Iterable[OfficialClip]) -> int:
    """Write clips to one .tar (atomically; members sorted per record, fixed mtime). Returns the clip count."""
    count = 0
    with atomic_open(path, "wb") as f, tarfile.open(fileobj=f, mode="w", format=tarfile.USTAR_FORMAT) as tar:
        for clip in clips:
            for name, data in sorted(encode_record(clip).items()):
                info = tarfile.TarInfo(f"{clip.key}.{name}")
                info.size, info.mtime, info.mode = len(data), 0, 0o444
                tar.addfile(info, io.BytesIO(data))
            count += 1
    return count


# ------------------------------------------------------------------------------------------------ ours <-> official


def clip_id_of(key: str) -> str:
    """Our clip id of a release key: characters outside [A-Za-z0-9_-] (the release uses '+', ':') become '-'."""
    return re.sub(r"[^A-Za-z0-9_-]", "-", key)


def to_raw_clip(clip: OfficialClip) -> RawClip:
    """Our RawClip of an official record (domain 'real'; the stored robot arrays ride in metadata)."""
    cameras = []
    for cam in clip.cameras:
        rgb, depth = cam.rgb(), cam.depth()
        h, w = depth.shape
        view = RGBDView(name=cam.name, rgb=rgb, depth=depth,
                        intrinsics=CameraIntrinsics.from_matrix(cam.intrinsic.astype(np.float64), w, h),
                        T_world_cam=np.linalg.inv(cam.extrinsic.astype(np.float64)))  # fmt: skip
        cameras.append(CameraFlows(view=view, flows=cam.flows(), colors=cam.scene_colors[0].copy(),
                                   normals=cam.normals()[0].copy(), visibility=cam.scene_visibility.copy(),
                                   depth_valid=cam.scene_depth_valid_mask[0].copy()))  # fmt: skip
    openness = np.clip(1.0 - clip.gripper_positions.astype(np.float64) / FINGER_CLOSED, 0.0, 1.0)
    robot = RobotTrajectory(EMBODIMENT, clip.joint_positions.astype(np.float64), openness.astype(np.float32)[:, None])
    stored = {"key": clip.key, "gripper_positions": clip.gripper_positions.tolist(),
              "gripper_open": clip.gripper_open.tolist(),
              "gripper_pose": clip.gripper_pose.tolist(), "joint_positions": clip.joint_positions.tolist(),
              "extrinsics": {c.name: c.extrinsic.tolist() for c in clip.cameras},
              "jpeg": {c.name: c.initial_rgb.hex() for c in clip.cameras},
              "per_frame": {c.name: _per_frame_fields(c) for c in clip.cameras}}  # fmt: skip
    return RawClip(clip_id=clip_id_of(clip.key), domain="real", cameras=tuple(cameras), robot=robot,
                   metadata={"source": "pointworld-release-wds", METADATA_KEY: stored})  # fmt: skip


PER_FRAME_FIELDS = ("scene_colors", "scene_normals", "scene_depth_valid_mask")


def _per_frame_fields(cam: OfficialCamera) -> dict[str, str]:
    """The per-frame fields our RawClip keeps only at t = 0, as .npy hex, where they change over the frames."""
    return {name: _npy(getattr(cam, name)).hex() for name in PER_FRAME_FIELDS
            if not (getattr(cam, name) == getattr(cam, name)[:1]).all()}  # fmt: skip


def _jpeg(rgb: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise ValueError("initial_rgb: JPEG encoding failed")
    return buf.tobytes()


def _gripper_pose(traj: RobotTrajectory) -> np.ndarray:
    """(T, 7) [x y z qx qy qz qw] of the gripper mount body, by our forward kinematics."""
    from scipy.spatial.transform import Rotation

    from pointworld.robots.embodiments import get_embodiment

    emb = get_embodiment(traj.embodiment)
    import mujoco

    body = mujoco.mj_name2id(emb.model, mujoco.mjtObj.mjOBJ_BODY, WRIST_BODY)
    poses = emb.link_poses(emb.full_qpos(traj.qpos, traj.gripper))[:, body]  # (T, 4, 4)
    quat = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # x y z w
    return np.concatenate([poses[:, :3, 3], quat], axis=1).astype(np.float32)


def from_raw_clip(clip: RawClip) -> OfficialClip:
    """An official record of our RawClip (Franka + 2F-85 embodiment; stored official fields reused if present)."""
    if clip.robot.embodiment != EMBODIMENT:
        raise ValueError(
            f"robot.embodiment: the official layout holds {EMBODIMENT!r} clips, got {clip.robot.embodiment!r}"
        )
    stored = clip.metadata.get(METADATA_KEY, {})
    T = clip.num_frames
    cameras = []
    for cam in clip.cameras:
        v = cam.view
        n = cam.flows.shape[1]
        depth_mm = np.rint(np.asarray(v.depth, np.float64) * 1000.0)
        if depth_mm.max(initial=0) > np.iinfo(np.uint16).max:
            raise ValueError(f"camera[{cam.name}].depth: depths above 65.535 m cannot be stored in uint16 mm")
        ext = stored.get("extrinsics", {}).get(cam.name)
        ext = np.asarray(ext, np.float32) if ext is not None else np.linalg.inv(v.T_world_cam).astype(np.float32)
        jpeg = stored.get("jpeg", {}).get(cam.name)
        per_frame = {k: _load_npy(bytes.fromhex(v), f"metadata.{cam.name}.{k}")
                     for k, v in stored.get("per_frame", {}).get(cam.name, {}).items()}  # fmt: skip
        cameras.append(OfficialCamera(
            name=cam.name,
            scene_flows=cam.flows.astype(np.float16),
            scene_colors=per_frame.get("scene_colors", np.broadcast_to(cam.colors.astype(np.uint8), (T, n, 3)).copy()),
            scene_normals=per_frame.get("scene_normals", np.rint(
                np.clip(np.broadcast_to(cam.normals, (T, n, 3)), -1, 1) * NORMAL_SCALE).astype(np.int8)),
            scene_visibility=cam.visibility.astype(bool),
            scene_depth_valid_mask=per_frame.get(
                "scene_depth_valid_mask", np.broadcast_to(cam.depth_valid.astype(bool), (T, n)).copy()),
            initial_rgb=bytes.fromhex(jpeg) if jpeg is not None else _jpeg(v.rgb),
            initial_depth=depth_mm.astype(np.uint16),
            intrinsic=v.intrinsics.K.astype(np.float32),
            extrinsic=ext,
        ))  # fmt: skip
    q = clip.robot.qpos
    openness = clip.robot.gripper[:, 0].astype(np.float64)

    def field_or(name: str, default: np.ndarray, dtype) -> np.ndarray:
        return np.asarray(stored[name], dtype) if name in stored else default.astype(dtype)

    return OfficialClip(
        key=stored.get("key", clip.clip_id), cameras=sorted(cameras, key=lambda c: c.name),
        joint_positions=field_or("joint_positions", q[:, :7], np.float32),
        gripper_positions=field_or("gripper_positions", (1.0 - openness) * FINGER_CLOSED, np.float32),
        gripper_open=field_or("gripper_open", openness > 0.5, np.bool_),
        gripper_pose=(np.asarray(stored["gripper_pose"], np.float32) if "gripper_pose" in stored
                      else _gripper_pose(clip.robot)),
    )  # fmt: skip


def export_official(src: str | os.PathLike, out: str | os.PathLike, max_clips_per_shard: int = 32) -> dict:
    """Write every clip of our shard folder `src` into `out` in the official layout (`official-NNNNNN.tar`).

    Returns {'clips', 'shards'}. Clips must use the DROID robot (droid_panda_2f85); others raise ValueError.
    """
    from pointworld.data.shards import read_shards

    if max_clips_per_shard < 1:
        raise ValueError(f"max_clips_per_shard: must be >= 1, got {max_clips_per_shard}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    batch: list[OfficialClip] = []
    clips = shards = 0

    def flush() -> None:
        nonlocal shards
        write_official_shard(out / f"official-{shards:06d}.tar", batch)
        shards += 1
        batch.clear()

    for clip in read_shards(src):
        batch.append(from_raw_clip(clip))
        clips += 1
        if len(batch) == max_clips_per_shard:
            flush()
    if batch:
        flush()
    if clips == 0:
        raise ValueError(f"data: {src} holds no clips")
    return {"clips": clips, "shards": shards, "out": str(out)}


class OfficialShardIndex:
    """Random access to the records of an official WDS folder as our RawClips (ShardIndex's interface).

    Member offsets of every .tar under the folder are scanned once; a read seeks to one record's members.
    """

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)
        self.files = official_shard_files(self.root)
        self._records: list[tuple[int, str, dict[str, tuple[int, int]]]] = []
        for i, path in enumerate(self.files):
            with reading(path, "official WebDataset shard"), tarfile.open(path) as tar:
                spans: dict[str, dict[str, tuple[int, int]]] = {}
                for m in _checked_members(path, tar):
                    if m.isfile():
                        key, name = m.name.rsplit("/", 1)[-1].split(".", 1)
                        spans.setdefault(key, {})[name] = (m.offset_data, m.size)
            self._records += [(i, key, fields) for key, fields in spans.items()]
        self.clip_ids = [clip_id_of(key) for _, key, _ in self._records]
        self.clip_domains = ["real"] * len(self._records)

    def __len__(self) -> int:
        return len(self._records)

    def locate(self, index: int) -> tuple[str, str]:
        """Global index -> (shard file, release key)."""
        if not 0 <= index < len(self._records):
            raise IndexError(f"clip index {index} out of range [0, {len(self._records)})")
        file, key, _ = self._records[index]
        return str(self.files[file]), key

    def read_official(self, index: int) -> OfficialClip:
        path, key = self.locate(index)
        fields = {}
        with open(path, "rb") as f:
            for name, (offset, size) in self._records[index][2].items():
                f.seek(offset)
                fields[name] = f.read(size)
        return decode_record(key, fields, f"{Path(path).name}:{key}")

    def read(self, index: int) -> RawClip:
        return to_raw_clip(self.read_official(index))

    def __getitem__(self, index: int) -> RawClip:
        return self.read(index)
