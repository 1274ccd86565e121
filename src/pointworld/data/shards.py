"""Clip shards: RawClips stored as WebDataset tar files, a manifest, a writer with resume, readers.

A shard folder holds `<prefix>-000000.tar`, `<prefix>-000001.tar`, ... and `manifest.json`.
Each tar is a WebDataset shard: one record per clip, every member named `<clip_id>.<field>`, the
members of a record contiguous and sorted by field name; records keep the order they were written.
Arrays are `.npy` (np.save, little-endian, C order, never pickled; loaded with allow_pickle=False).
Compact records (ShardWriter(compact=True)) store each `.npy` member as `<field>.npy.z`, a lossless
encoding (data.flow_codec) that decodes to the same bytes; readers accept plain and compact records.

Record schema (version 1). T frames, Nc points of camera `<cam>`, H x W its image, D robot
configuration size, G grippers. "bits" = np.packbits of the row-major boolean array (big bit order,
zero-padded to whole bytes), a 1-D uint8 array of ceil(n / 8) bytes.

| field                            | stored dtype    | shape      | units, notes                      |
|----------------------------------|-----------------|------------|-----------------------------------|
| cameras.json                     | JSON str list   | (V,)       | camera names in the clip's order  |
| domain.txt                       | UTF-8 text      |            | "sim" or "real"                   |
| metadata.json                    | JSON object     |            | RawClip.metadata, keys sorted     |
| robot_embodiment.txt             | UTF-8 text      |            | registered embodiment name        |
| robot_qpos.npy                   | float as given  | (T, D)     | embodiment's layout (m, rad)      |
| robot_gripper.npy                | float as given  | (T, G)     | openness in [0, 1], 1 = open      |
| <cam>_scene_flows.npy            | float32         | (T, Nc, 3) | world positions, metres           |
| <cam>_scene_colors.npy           | uint8           | (Nc, 3)    | RGB 0..255                        |
| <cam>_scene_normals.npy          | float16         | (Nc, 3)    | unit normals at t = 0 (*)         |
| <cam>_scene_visibility.npy       | bits of bool    | (T, Nc)    | visible in this camera per frame  |
| <cam>_scene_depth_valid_mask.npy | bits of bool    | (Nc,)      | the point's depth is trusted      |
| <cam>_initial_rgb.npy            | uint8           | (H, W, 3)  | RGB image at t = 0                |
| <cam>_initial_depth.npy          | uint16          | (H, W)     | z depth, millimetres, 0 = unknown |
|                                  |                 |            | (*), read back as float32 metres  |
| <cam>_initial_depth_valid.npy    | bits of bool    | (H, W)     | RGBDView.depth_valid              |
| <cam>_intrinsic.npy              | float64         | (3, 3)     | OpenCV camera matrix K, pixels    |
| <cam>_image_size.npy             | int64           | (2,)       | (width, height), pixels           |
| <cam>_extrinsic.npy              | float64         | (4, 4)     | T_world_cam (camera -> world)     |
| <cam>_initial_segmentation.npy   | uint16 or int32 | (H, W)     | optional ids; read back as int32  |

Precision of the lossy fields (*) (everything else round-trips bit-exactly; JSON turns tuples into lists):
- normals: float16 rounding, |error| <= 2^-12 ~ 2.4e-4 per component of a unit vector.
- depth: rounded to whole millimetres, |error| <= 0.5 mm; a positive depth below 0.5 mm is stored as
  1 mm so it stays valid; depths above 65.535 m cannot be stored (the writer raises ValueError: set
  such pixels to 0). A back-projected pixel moves by at most 0.5 mm x ||((u - cx)/fx, (v - cy)/fy, 1)||,
  e.g. <= 0.65 mm anywhere in a 16:9 image with a 70-degree horizontal field of view.
- flows are cast to float32 (the type's documented dtype); float32 input is stored exactly.

The manifest (`manifest.json`, rewritten atomically after every finished shard) lists each shard's
file name, clip count, clip ids (in record order), each clip's domain and category, the shard's sha256
and byte size, each record's CRC-32 (`clip_digests`, checked by every reader before decoding), plus
totals (clips, bytes, per-domain and per-`metadata["category"]` counts) and the caller's free-form
`stats`. Shard files are written under a temporary name, fsynced and renamed, so a reader never
sees a half-written shard. Identical clips written in the same order give byte-identical shards:
tar headers carry a fixed mtime, uid/gid 0 and empty user/group names.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import re
import tarfile
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np

from pointworld.atomic import atomic_open, atomic_write_text
from pointworld.data.flow_codec import compact_fields, expand_fields
from pointworld.data.npy import load_npy
from pointworld.errors import CorruptFileError
from pointworld.types import (
    CameraFlows,
    CameraIntrinsics,
    RawClip,
    RGBDView,
    RobotTrajectory,
    check_byte_range,
)

SCHEMA_VERSION = 1
FORMAT_NAME = "pointworld-shards"
MANIFEST_NAME = "manifest.json"
DEPTH_UNITS_PER_METRE = 1000.0
"""Stored depth units per metre: millimetres."""
MAX_DEPTH_M = 65535 / DEPTH_UNITS_PER_METRE
"""Largest storable depth, metres."""

_TAR_MTIME = 0  # fixed header time: identical input gives identical bytes
_NAME_RE = re.compile(r"^[A-Za-z0-9_-]+$")
_CAMERA_FIELDS = (
    "scene_flows.npy",
    "scene_colors.npy",
    "scene_normals.npy",
    "scene_visibility.npy",
    "scene_depth_valid_mask.npy",
    "initial_rgb.npy",
    "initial_depth.npy",
    "initial_depth_valid.npy",
    "intrinsic.npy",
    "image_size.npy",
    "extrinsic.npy",
)
_OPTIONAL_CAMERA_FIELDS = ("initial_segmentation.npy",)


def shard_file_name(prefix: str, index: int) -> str:
    """`<prefix>-000042.tar` for index 42."""
    return f"{prefix}-{index:06d}.tar"


RECORD_DIGEST = "crc32"
"""Per-record digest the manifest stores (`clip_digests`) and readers check as they stream. CRC-32
catches every burst error up to 32 bits and random damage with odds 1 - 2^-32 at ~4 GB/s, where sha256
(kept for whole shards, which `pointworld data verify` checks) runs at 0.6-1.7 GB/s here; not a defence
against deliberate tampering. benchmarks/shard_read.py: 0.09 % of data loading for compact records, 1.9 %
for plain ones (sha256 per record: 5.3 %)."""


def record_digest(fields: dict[str, bytes]) -> str:
    """'crc32:<8 hex>' of one record: every member's name, size and bytes, in sorted member order (so a
    swapped, renamed, resized or flipped member changes it)."""
    crc = 0
    for field in sorted(fields):
        data = fields[field]
        crc = zlib.crc32(f"{field}\0{len(data)}\0".encode(), crc)
        crc = zlib.crc32(data, crc)
    return f"{RECORD_DIGEST}:{crc:08x}"


def check_record_digest(path: Path, clip_id: str, fields: dict[str, bytes], expected: str | None) -> None:
    """Raise CorruptFileError when a record's bytes do not match the manifest's digest (None: unchecked)."""
    if expected is None:
        return
    got = record_digest(fields)
    if got != expected:
        raise CorruptFileError(
            path, f"clip {clip_id}: record checksum mismatch ({got}, manifest {expected}); the shard is "
            "damaged: run `pointworld data verify` on its folder, regenerate or restore it"
        )


# ----------------------------------------------------------------------------------------------
# field encoding


def _npy_bytes(array: np.ndarray) -> bytes:
    """np.save bytes of a C-ordered little-endian copy (so the bytes do not depend on the input's layout)."""
    array = np.ascontiguousarray(array)
    array = array.astype(array.dtype.newbyteorder("<"), copy=False)
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()


def _json_bytes(value: Any, name: str) -> bytes:
    try:
        text = json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: must be JSON-serialisable ({exc})") from None
    return text.encode("utf-8")


def _bits(mask: np.ndarray) -> bytes:
    return _npy_bytes(np.packbits(np.asarray(mask, dtype=bool).reshape(-1)))


def _depth_to_mm(depth: np.ndarray, name: str) -> np.ndarray:
    """(H, W) float metres -> (H, W) uint16 millimetres, 0 kept as unknown, tiny positives kept valid."""
    if depth.size and depth.max() > MAX_DEPTH_M:
        raise ValueError(
            f"{name}: depth {float(depth.max()):.3f} m exceeds the storable {MAX_DEPTH_M:.3f} m; "
            "set pixels without a usable depth to 0"
        )
    mm = np.rint(depth.astype(np.float64) * DEPTH_UNITS_PER_METRE)
    mm[(depth > 0) & (mm == 0)] = 1
    return mm.astype(np.uint16)


def _segmentation_array(seg: np.ndarray) -> np.ndarray:
    """Smallest exact integer type: uint16 when every id fits, else int32."""
    if seg.size == 0 or (seg.min() >= 0 and seg.max() <= np.iinfo(np.uint16).max):
        return seg.astype(np.uint16)
    if seg.min() < np.iinfo(np.int32).min or seg.max() > np.iinfo(np.int32).max:
        raise ValueError("segmentation: ids must fit in int32")
    return seg.astype(np.int32)


def _check_name(kind: str, name: str) -> None:
    if not _NAME_RE.match(name):
        raise ValueError(f"{kind}: {name!r} must be non-empty letters, digits, '_' or '-'")


def _encode_camera(cam: CameraFlows) -> dict[str, bytes]:
    name = cam.name
    _check_name("camera name", name)
    # The dataclasses are mutable, so re-check what the uint8 casts below would wrap silently.
    colors = check_byte_range(f"camera[{name}].colors", cam.colors)
    check_byte_range(f"camera[{name}].view.rgb", cam.view.rgb)
    normals16 = cam.normals.astype(np.float16)
    if not np.isfinite(normals16).all():
        raise ValueError(f"camera[{name}].normals: values overflow float16; normals must be unit vectors")
    view = cam.view
    intr = view.intrinsics
    fields = {
        "scene_flows.npy": _npy_bytes(cam.flows.astype(np.float32)),
        "scene_colors.npy": _npy_bytes(colors.astype(np.uint8)),
        "scene_normals.npy": _npy_bytes(normals16),
        "scene_visibility.npy": _bits(cam.visibility),
        "scene_depth_valid_mask.npy": _bits(cam.depth_valid),
        "initial_rgb.npy": _npy_bytes(view.rgb.astype(np.uint8)),
        "initial_depth.npy": _npy_bytes(_depth_to_mm(view.depth, f"camera[{name}].view.depth")),
        "initial_depth_valid.npy": _bits(view.depth_valid),
        "intrinsic.npy": _npy_bytes(intr.K),
        "image_size.npy": _npy_bytes(np.array([intr.width, intr.height], dtype=np.int64)),
        "extrinsic.npy": _npy_bytes(np.asarray(view.T_world_cam, dtype=np.float64)),
    }
    if view.segmentation is not None:
        fields["initial_segmentation.npy"] = _npy_bytes(_segmentation_array(view.segmentation))
    return {f"{name}_{key}": data for key, data in fields.items()}


def encode_clip(clip: RawClip) -> dict[str, bytes]:
    """One clip -> {field name: bytes}, the members of its record (field names as in the schema)."""
    _check_name("clip_id", clip.clip_id)
    fields = {
        "cameras.json": _json_bytes([c.name for c in clip.cameras], "cameras"),
        "domain.txt": clip.domain.encode("utf-8"),
        "metadata.json": _json_bytes(clip.metadata, f"clip {clip.clip_id}: metadata"),
        "robot_embodiment.txt": clip.robot.embodiment.encode("utf-8"),
        "robot_qpos.npy": _npy_bytes(clip.robot.qpos),
        "robot_gripper.npy": _npy_bytes(clip.robot.gripper),
    }
    for cam in clip.cameras:
        fields.update(_encode_camera(cam))
    return fields


# ----------------------------------------------------------------------------------------------
# field decoding


class _Record:
    """The fields of one stored record with decoding helpers that name the file, clip and field."""

    def __init__(self, where: str, fields: dict[str, bytes]) -> None:
        self.where = where
        self.fields = fields

    def raw(self, key: str) -> bytes:
        if key not in self.fields:
            raise ValueError(f"{self.where}: missing key {key!r}")
        return self.fields[key]

    def text(self, key: str) -> str:
        try:
            return self.raw(key).decode("utf-8")
        except UnicodeDecodeError:
            raise ValueError(f"{self.where}: {key} is not UTF-8 text") from None

    def json(self, key: str) -> Any:
        try:
            return json.loads(self.text(key))
        except json.JSONDecodeError as exc:
            raise ValueError(f"{self.where}: {key} is not valid JSON ({exc})") from None

    def array(self, key: str, shape: tuple[int | None, ...], kinds: str) -> np.ndarray:
        """Load `key` and check its shape (None = any size) and dtype kind (a string of numpy kinds)."""
        data = self.raw(key)
        try:
            value = load_npy(data)
        except Exception as exc:  # numpy raises many types on garbage bytes; the boundary names them all
            problem = f"{type(exc).__name__}: {exc}"
            raise ValueError(f"{self.where}: {key} is not a valid .npy array ({problem})") from None
        if value.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, value.shape)):
            want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
            raise ValueError(f"{self.where}: {key} has bad array shape {tuple(value.shape)}, expected {want}")
        if value.dtype.kind not in kinds:
            raise ValueError(f"{self.where}: {key} has dtype {value.dtype}, expected kind '{kinds}'")
        return value

    def bits(self, key: str, shape: tuple[int, ...]) -> np.ndarray:
        n = int(np.prod(shape))
        packed = self.array(key, ((n + 7) // 8,), "u")
        return np.unpackbits(packed.astype(np.uint8), count=n).astype(bool).reshape(shape)


def _decode_camera(rec: _Record, name: str) -> CameraFlows:
    p = f"{name}_"
    flows = rec.array(p + "scene_flows.npy", (None, None, 3), "f").astype(np.float32)
    T, Nc, _ = flows.shape
    w, h = (int(v) for v in rec.array(p + "image_size.npy", (2,), "iu"))
    K = rec.array(p + "intrinsic.npy", (3, 3), "f").astype(np.float64)
    intrinsics = CameraIntrinsics.from_matrix(K, w, h)
    seg = None
    if p + "initial_segmentation.npy" in rec.fields:
        seg = rec.array(p + "initial_segmentation.npy", (h, w), "iu").astype(np.int32)
    depth_mm = rec.array(p + "initial_depth.npy", (h, w), "u")
    view = RGBDView(
        name=name,
        rgb=rec.array(p + "initial_rgb.npy", (h, w, 3), "u").astype(np.uint8),
        depth=(depth_mm.astype(np.float32) / np.float32(DEPTH_UNITS_PER_METRE)),
        intrinsics=intrinsics,
        T_world_cam=rec.array(p + "extrinsic.npy", (4, 4), "f").astype(np.float64),
        depth_valid=rec.bits(p + "initial_depth_valid.npy", (h, w)),
        segmentation=seg,
    )
    return CameraFlows(
        view=view,
        flows=flows,
        colors=rec.array(p + "scene_colors.npy", (Nc, 3), "u").astype(np.uint8),
        normals=rec.array(p + "scene_normals.npy", (Nc, 3), "f").astype(np.float32),
        visibility=rec.bits(p + "scene_visibility.npy", (T, Nc)),
        depth_valid=rec.bits(p + "scene_depth_valid_mask.npy", (Nc,)),
    )


def decode_clip(clip_id: str, fields: dict[str, bytes], where: str = "") -> RawClip:
    """{field name: bytes} of one record -> RawClip. Errors: ValueError naming `where` and the field.

    Compact members (`<field>.npy.z`, data.flow_codec) are decoded to their exact plain bytes first."""
    rec = _Record(f"{where}: clip {clip_id}" if where else f"clip {clip_id}", fields)
    try:
        rec.fields = expand_fields(fields)
        names = rec.json("cameras.json")
        if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
            raise ValueError(f"{rec.where}: cameras.json must be a non-empty list of camera names")
        metadata = rec.json("metadata.json")
        if not isinstance(metadata, dict):
            raise ValueError(f"{rec.where}: metadata.json must hold a JSON object")
        robot = RobotTrajectory(
            embodiment=rec.text("robot_embodiment.txt"),
            qpos=rec.array("robot_qpos.npy", (None, None), "f"),
            gripper=rec.array("robot_gripper.npy", (None, None), "f"),
        )
        cameras = tuple(_decode_camera(rec, n) for n in names)
        return RawClip(
            clip_id=clip_id, domain=rec.text("domain.txt"), cameras=cameras, robot=robot, metadata=metadata
        )
    except ValueError as exc:
        msg = str(exc)
        # Errors from the type constructors do not know the file; add it once.
        raise ValueError(msg if msg.startswith(rec.where) else f"{rec.where}: {msg}") from None


# ----------------------------------------------------------------------------------------------
# tar reading


def _split_member(path: Path, name: str) -> tuple[str, str]:
    """'clip7.head_scene_flows.npy' -> ('clip7', 'head_scene_flows.npy')."""
    key, dot, field = name.partition(".")
    if not dot or not key or not field or "/" in name:
        raise ValueError(f"{path.name}: unexpected tar member {name!r} (expected '<clip_id>.<field>')")
    return key, field


def scan_shard(path: str | os.PathLike) -> dict[str, dict[str, tuple[int, int]]]:
    """Index a shard without reading its data: {clip_id: {field: (byte offset, size)}}, in record order.

    Raises ValueError naming the file for a truncated or malformed tar (including one cut exactly at a
    member boundary, detected by its missing end-of-archive marker) and for non-contiguous records.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"shard {path} does not exist")
    records: dict[str, dict[str, tuple[int, int]]] = {}
    size = path.stat().st_size
    try:
        with tarfile.open(path, mode="r:") as tar:
            last = None
            for member in tar:
                if not member.isfile():
                    raise ValueError(f"{path.name}: tar member {member.name!r} is not a regular file")
                if member.offset_data + member.size > size:
                    raise ValueError(f"{path.name}: truncated tar (member {member.name!r} runs past the end)")
                key, field = _split_member(path, member.name)
                if key != last and key in records:
                    raise ValueError(f"{path.name}: record {key!r} is not contiguous in the tar")
                fields = records.setdefault(key, {})
                if field in fields:
                    raise ValueError(f"{path.name}: record {key!r} has field {field!r} twice")
                fields[field] = (member.offset_data, member.size)
                last = key
            end = tar.offset
    except (tarfile.TarError, EOFError) as exc:
        raise CorruptFileError(path, f"truncated or corrupt tar ({exc})") from None
    except ValueError as exc:  # the checks above: say which file, in full
        raise _as_corrupt(path, exc) from None
    with open(path, "rb") as f:
        f.seek(end)
        marker = f.read(2 * tarfile.BLOCKSIZE)
    if len(marker) < 2 * tarfile.BLOCKSIZE or marker.count(0) != len(marker):
        raise CorruptFileError(
            path, f"truncated or corrupt tar (no valid member header or end-of-archive marker at byte {end})"
        )
    return records


def read_fields(
    f: IO[bytes], path: Path, clip_id: str, spans: dict[str, tuple[int, int]]
) -> dict[str, bytes]:
    """Read one record's members from an open shard `f` given its spans from `scan_shard`."""
    fields = {}
    for field, (offset, size) in spans.items():
        f.seek(offset)
        data = f.read(size)
        if len(data) != size:
            raise CorruptFileError(path, f"truncated tar (clip {clip_id}, field {field} is cut short)")
        fields[field] = data
    return fields


def _as_corrupt(path: Path, exc: ValueError) -> CorruptFileError:
    """A ValueError about a file's content as CorruptFileError naming the full path once."""
    if isinstance(exc, CorruptFileError):
        return exc
    msg = str(exc)
    return CorruptFileError(path, msg[len(path.name) + 2 :] if msg.startswith(f"{path.name}: ") else msg)


def decode_record(path: Path, clip_id: str, fields: dict[str, bytes], digest: str | None = None) -> RawClip:
    """Check a record read from shard `path` against its manifest digest (None: unchecked), then decode it.
    Damage raises CorruptFileError naming the file and clip."""
    check_record_digest(path, clip_id, fields, digest)
    try:
        return decode_clip(clip_id, fields, where=path.name)
    except ValueError as exc:
        raise _as_corrupt(path, exc) from None


def read_shard(path: str | os.PathLike, digests: list[str] | None = None) -> Iterator[RawClip]:
    """Yield the RawClips of one shard in record order. Corrupt data raises CorruptFileError naming the file.

    digests: the manifest's `clip_digests` of this shard (record order); each record is checked against
    its digest before it is decoded. None checks nothing (a shard without a manifest).
    """
    path = Path(path)
    records = scan_shard(path)
    if digests is not None and len(digests) != len(records):
        raise CorruptFileError(path, f"holds {len(records)} records, the manifest lists {len(digests)} digests")
    with open(path, "rb") as f:
        for i, (clip_id, spans) in enumerate(records.items()):
            expected = digests[i] if digests is not None else None
            yield decode_record(path, clip_id, read_fields(f, path, clip_id, spans), expected)


def read_shards(root: str | os.PathLike) -> Iterator[RawClip]:
    """Yield every clip of a shard folder in manifest order, each record checked against its digest."""
    root = Path(root)
    for entry in load_manifest(root)["shards"]:
        yield from read_shard(root / entry["file"], entry.get("clip_digests"))


# ----------------------------------------------------------------------------------------------
# manifest


_ENTRY_FIELDS = (
    ("file", str),
    ("num_clips", int),
    ("bytes", int),
    ("sha256", str),
    ("clip_ids", list),
    ("clip_domains", list),
    ("clip_categories", list),
)


def load_manifest(root: str | os.PathLike) -> dict[str, Any]:
    """Read and check `root/manifest.json`. FileNotFoundError if absent; ValueError if malformed."""
    path = Path(root) / MANIFEST_NAME
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: {root} is not a shard folder")
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CorruptFileError(path, f"not valid JSON ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT_NAME:
        raise CorruptFileError(path, f"not a {FORMAT_NAME} manifest")
    if manifest.get("schema_version") != SCHEMA_VERSION:
        got = manifest.get("schema_version")
        raise ValueError(f"{path}: schema_version {got!r}, this reader knows {SCHEMA_VERSION}")
    shards = manifest.get("shards")
    if not isinstance(shards, list):
        raise CorruptFileError(path, "'shards' must be a list")
    for i, entry in enumerate(shards):
        for key, kind in _ENTRY_FIELDS:
            if not isinstance(entry, dict) or not isinstance(entry.get(key), kind):
                raise CorruptFileError(path, f"shards[{i}].{key} missing or not a {kind.__name__}")
        # Optional: manifests written before per-record digests existed have no clip_digests.
        for key in ("clip_ids", "clip_domains", "clip_categories", "clip_digests"):
            if key == "clip_digests" and key not in entry:
                continue
            if not isinstance(entry[key], list) or len(entry[key]) != entry["num_clips"]:
                raise CorruptFileError(
                    path, f"shards[{i}].{key} must list num_clips = {entry['num_clips']} entries"
                )
        if not all(isinstance(d, str) for d in entry.get("clip_digests", ())):
            raise CorruptFileError(path, f"shards[{i}].clip_digests must hold strings")
    return manifest


def check_shard_sizes(root: str | os.PathLike, manifest: dict[str, Any]) -> None:
    """Every listed shard exists with the manifest's byte size (cheap: no data read). CorruptFileError if not."""
    root = Path(root)
    for entry in manifest["shards"]:
        path = root / entry["file"]
        if not path.is_file():
            raise CorruptFileError(path, f"listed in {root / MANIFEST_NAME} but the file is missing")
        size = path.stat().st_size
        if size != entry["bytes"]:
            raise CorruptFileError(path, f"size {size} bytes, the manifest says {entry['bytes']} (truncated?)")


def list_clip_ids(root: str | os.PathLike) -> list[str]:
    """Every clip id of a shard folder, in manifest order (the dataset's global clip index)."""
    return [cid for entry in load_manifest(root)["shards"] for cid in entry["clip_ids"]]


def _counts(values: list[str]) -> dict[str, int]:
    out: dict[str, int] = {}
    for v in values:
        out[v] = out.get(v, 0) + 1
    return dict(sorted(out.items()))


def _build_manifest(prefix: str, max_clips: int, shards: list[dict], stats: dict) -> dict[str, Any]:
    domains = [d for s in shards for d in s["clip_domains"]]
    categories = [c for s in shards for c in s["clip_categories"] if c is not None]
    return {
        "format": FORMAT_NAME,
        "schema_version": SCHEMA_VERSION,
        "prefix": prefix,
        "max_clips_per_shard": max_clips,
        "num_shards": len(shards),
        "num_clips": sum(s["num_clips"] for s in shards),
        "total_bytes": sum(s["bytes"] for s in shards),
        "domains": _counts(domains),
        "categories": _counts(categories),
        "stats": stats,
        "shards": shards,
    }


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# ----------------------------------------------------------------------------------------------
# verification


def verify_shards(root: str | os.PathLike) -> dict[str, Any]:
    """Check every shard against the manifest (size, sha256, clip ids) and decode every record.

    Returns a summary {root, num_shards, num_clips, total_bytes, domains}; the first problem raises
    CorruptFileError naming the file and what is wrong.
    """
    root = Path(root)
    manifest = load_manifest(root)
    seen: set[str] = set()
    total = 0
    for entry in manifest["shards"]:
        path = root / entry["file"]
        check_shard_sizes(root, {"shards": [entry]})
        digest = _sha256_file(path)
        if digest != entry["sha256"]:
            raise CorruptFileError(path, f"checksum mismatch (sha256 {digest}, manifest {entry['sha256']})")
        ids = []
        for clip in read_shard(path, entry.get("clip_digests")):
            ids.append(clip.clip_id)
            total += 1
        if ids != entry["clip_ids"]:
            raise CorruptFileError(path, f"holds clips {ids}, manifest lists {entry['clip_ids']}")
        dup = seen.intersection(ids)
        if dup:
            raise CorruptFileError(path, f"clip ids {sorted(dup)} also appear in an earlier shard")
        seen.update(ids)
    if total != manifest.get("num_clips"):
        got = manifest.get("num_clips")
        raise CorruptFileError(root / MANIFEST_NAME, f"num_clips {got} but the shards hold {total}")
    return {
        "root": str(root),
        "num_shards": len(manifest["shards"]),
        "num_clips": total,
        "total_bytes": sum(e["bytes"] for e in manifest["shards"]),
        "domains": manifest.get("domains", {}),
    }


# ----------------------------------------------------------------------------------------------
# writing


class _HashingFile:
    """Write-through wrapper that hashes and counts the bytes tarfile writes."""

    def __init__(self, f: IO[bytes]) -> None:
        self._f = f
        self.sha = hashlib.sha256()
        self.size = 0

    def write(self, data: bytes) -> int:
        self.sha.update(data)
        self.size += len(data)
        return self._f.write(data)

    def tell(self) -> int:
        return self.size

    def flush(self) -> None:
        self._f.flush()


class _OpenShard:
    """A shard being written under a temporary name; `finish` makes it visible atomically."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._ctx = atomic_open(path, "wb")
        self._file = self._ctx.__enter__()
        self._hashed = _HashingFile(self._file)
        self._tar = tarfile.open(fileobj=self._hashed, mode="w", format=tarfile.PAX_FORMAT)
        self.clip_ids: list[str] = []
        self.domains: list[str] = []
        self.categories: list[str | None] = []
        self.digests: list[str] = []

    def add(self, clip_id: str, fields: dict[str, bytes], domain: str, category: str | None) -> None:
        for field in sorted(fields):
            data = fields[field]
            info = tarfile.TarInfo(f"{clip_id}.{field}")
            info.size = len(data)
            info.mtime = _TAR_MTIME
            info.mode = 0o644
            info.uid = info.gid = 0
            info.uname = info.gname = ""
            self._tar.addfile(info, io.BytesIO(data))
        self.clip_ids.append(clip_id)
        self.domains.append(domain)
        self.categories.append(category)
        self.digests.append(record_digest(fields))

    def finish(self) -> dict[str, Any]:
        """Close the tar, fsync, rename into place; return the manifest entry."""
        self._tar.close()
        self._ctx.__exit__(None, None, None)
        return {
            "file": self.path.name,
            "num_clips": len(self.clip_ids),
            "bytes": self._hashed.size,
            "sha256": self._hashed.sha.hexdigest(),
            "clip_ids": list(self.clip_ids),
            "clip_domains": list(self.domains),
            "clip_categories": list(self.categories),
            "clip_digests": list(self.digests),
        }

    def abort(self) -> None:
        """Drop the temporary file; the shard never appears."""
        with contextlib.suppress(Exception):
            self._tar.close()
        err = RuntimeError("shard aborted")
        with contextlib.suppress(RuntimeError):
            self._ctx.__exit__(RuntimeError, err, None)


class ShardWriter:
    """Write RawClips into `<prefix>-NNNNNN.tar` shards of `max_clips_per_shard` clips plus a manifest.

    Opening a folder that already has a manifest resumes it (resume=True): finished shards are kept,
    `existing_clip_ids` tells a generator which clips to skip, leftover temporary files of a crash and
    shard files the manifest does not list are removed, and new clips go to new shards. Clips of a
    shard that was still open when the process died are lost and must be written again; a generator
    that writes the same clips in the same order therefore ends with the same bytes as an
    uninterrupted run. One writer per folder at a time.

    Use as a context manager: a clean exit finishes the last (partial) shard; an exception discards it.
    """

    def __init__(
        self,
        out_dir: str | os.PathLike,
        prefix: str = "shard",
        max_clips_per_shard: int = 32,
        resume: bool = True,
        compact: bool = False,
    ) -> None:
        _check_name("prefix", prefix)
        self.compact = compact  # store .npy members in the lossless compact encoding (data.flow_codec)
        if max_clips_per_shard < 1:
            raise ValueError(f"max_clips_per_shard: must be >= 1, got {max_clips_per_shard}")
        self.out_dir = Path(out_dir)
        self.prefix = prefix
        self.max_clips_per_shard = int(max_clips_per_shard)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self._pattern = re.compile(rf"^{re.escape(prefix)}-\d{{6}}\.tar$")
        manifest_path = self.out_dir / MANIFEST_NAME
        if manifest_path.exists():
            if not resume:
                raise FileExistsError(
                    f"{self.out_dir} already holds shards; resume it or choose an empty folder"
                )
            manifest = load_manifest(self.out_dir)
            for key, mine in (("prefix", prefix), ("max_clips_per_shard", self.max_clips_per_shard)):
                if manifest.get(key) != mine:
                    got = manifest.get(key)
                    raise ValueError(f"{manifest_path}: {key} is {got!r}, this writer uses {mine!r}")
            self._shards: list[dict[str, Any]] = manifest["shards"]
            self.stats: dict[str, Any] = dict(manifest.get("stats") or {})
        else:
            strays = [p.name for p in self.out_dir.iterdir() if self._pattern.match(p.name)]
            if strays:
                raise FileExistsError(f"{self.out_dir} holds shard files {strays[:3]} but no {MANIFEST_NAME}")
            self._shards, self.stats = [], {}
        self._check_listed_shards()  # first: a damaged or foreign manifest must not get files deleted
        self._remove_leftovers()
        self._ids: set[str] = {cid for s in self._shards for cid in s["clip_ids"]}
        self._open: _OpenShard | None = None
        self._closed = False
        self._write_manifest()

    # -- state

    @property
    def existing_clip_ids(self) -> frozenset[str]:
        """Clip ids already stored in finished shards (or in the shard being written)."""
        return frozenset(self._ids)

    @property
    def num_clips(self) -> int:
        return len(self._ids)

    def __contains__(self, clip_id: str) -> bool:
        return clip_id in self._ids

    def set_stats(self, stats: dict[str, Any]) -> None:
        """Replace the free-form stats saved with the manifest at the next finished shard and at close.

        Call it before `write(clip)` so the stats saved when that clip completes a shard describe exactly
        the work up to that clip (what a resumed run starts from).
        """
        _json_bytes(stats, "stats")
        self.stats = dict(stats)

    # -- writing

    def write(self, clip: RawClip, stats: dict[str, Any] | None = None) -> None:
        """Append one clip (optionally updating stats first). A clip id already stored raises ValueError."""
        if self._closed:
            raise ValueError("ShardWriter: write after close")
        if clip.clip_id in self._ids:
            raise ValueError(f"clip_id {clip.clip_id!r} is already in {self.out_dir}; skip existing clips")
        fields = encode_clip(clip)  # encode first: a bad clip leaves the writer untouched
        if self.compact:
            fields = compact_fields(fields)
        if stats is not None:
            self.set_stats(stats)
        if self._open is None:
            self._open = _OpenShard(self.out_dir / shard_file_name(self.prefix, len(self._shards)))
        category = clip.metadata.get("category")
        try:
            self._open.add(clip.clip_id, fields, clip.domain, category if isinstance(category, str) else None)
        except BaseException:
            self.abort_open_shard()
            raise
        self._ids.add(clip.clip_id)
        if len(self._open.clip_ids) >= self.max_clips_per_shard:
            self._finish_open_shard()

    def close(self, stats: dict[str, Any] | None = None) -> dict[str, Any]:
        """Finish the partial shard (if any), write the final manifest and return it."""
        if stats is not None:
            self.set_stats(stats)
        if not self._closed:
            if self._open is not None:
                self._finish_open_shard()
            self._write_manifest()
            self._closed = True
        return self.manifest()

    def abort_open_shard(self) -> None:
        """Discard the shard being written (its clips are forgotten); finished shards stay."""
        if self._open is not None:
            self._ids.difference_update(self._open.clip_ids)
            self._open.abort()
            self._open = None

    def manifest(self) -> dict[str, Any]:
        return _build_manifest(self.prefix, self.max_clips_per_shard, self._shards, self.stats)

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort_open_shard()
            self._closed = True

    # -- internals

    def _finish_open_shard(self) -> None:
        assert self._open is not None
        self._shards.append(self._open.finish())
        self._open = None
        self._write_manifest()

    def _write_manifest(self) -> None:
        text = json.dumps(self.manifest(), indent=1, sort_keys=False, allow_nan=False)
        atomic_write_text(self.out_dir / MANIFEST_NAME, text + "\n")

    def _remove_leftovers(self) -> None:
        """Delete temporary files of a crashed writer and shards the manifest does not list."""
        listed = {s["file"] for s in self._shards}
        for p in self.out_dir.iterdir():
            temp = p.name.startswith(f".{self.prefix}-") or p.name.startswith(f".{MANIFEST_NAME}.")
            if (temp and p.name.endswith(".tmp")) or (self._pattern.match(p.name) and p.name not in listed):
                p.unlink()

    def _check_listed_shards(self) -> None:
        for entry in self._shards:
            path = self.out_dir / entry["file"]
            if not path.is_file():
                raise CorruptFileError(path, "listed in the manifest but missing; cannot resume (nothing was "
                                       "changed): restore it, or write into a new folder")
            size = path.stat().st_size
            if size != entry["bytes"]:
                raise CorruptFileError(path, f"size {size} bytes, the manifest says {entry['bytes']} (truncated?); "
                                       "cannot resume (nothing was changed): restore it, or write into a new folder")
