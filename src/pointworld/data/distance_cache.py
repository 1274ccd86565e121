"""Table-2 robot distances of training clips, kept on disk from one epoch to the next.

A training run sees each clip many times (the shipped recipe: 6000 steps of 2 clips over 320 clips), each time
with a new augmentation. The distances d_t = min_j || x0_i - r_{t,j} || do not change under the augmentation's
similarity map A = F · s · Rz (they scale by s), nor under the centring, so they are computed once per clip, in
world coordinates, on the clip's voxel-sampled scene points (before the random crop and caps), and read back on
every later visit (`pointworld.data.pipeline.build_flow_clip`). On the 2-core CPU box the kd-tree queries were
half of a data worker's time per clip, and under two DDP processes the workers share the trainers' cores. Each
entry also keeps the index of every scene point's nearest robot point at t = 0 (the robot-follow features' input),
which the augmentation does not change either.

Entries are content-addressed: the file name is a digest of the exact bytes of the scene and robot positions
they were computed from, so a changed clip, camera choice, voxel size or robot sampling is a new entry, never a
stale one. Files (`<digest>.npz`: `distance`, a (T, N) float64 array, and `nearest`, (N,) int64) are written
atomically; one that does not read back whole, finite, of the expected shapes and with indices among the robot
points is recomputed and replaced. Several processes (DataLoader workers, DDP ranks) may share a folder: two that
compute the same entry write the same arrays (the zip headers' timestamps may differ), each atomically, so a reader
sees one whole file. Entries of the earlier format (`<digest>.npy`, distances alone) are not read; they still count
against the budget until the folder is deleted.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import os
import sys
import zipfile
from pathlib import Path

import numpy as np

from pointworld.atomic import atomic_write_bytes
from pointworld.config import DISTANCE_CACHE_MB
from pointworld.geometry.neighbors import nearest_robot_points

_VERSION = b"pointworld-robot-distance-v2"


class DistanceCache:
    """Robot distances by content, in `folder` (created on first write), up to about `max_bytes` on disk.

    The budget is counted per process (the files found when it first writes, plus its own writes), so processes
    sharing a folder may together pass it by what each adds; past it, distances are computed and not stored. A
    write that fails (full or read-only disk) is reported once on stderr and the cache stops storing. `hits` and
    `misses` count this process's lookups.
    """

    def __init__(self, folder: str | os.PathLike, max_bytes: int = DISTANCE_CACHE_MB << 20) -> None:
        if max_bytes < 0:
            raise ValueError(f"max_bytes: expected >= 0, got {max_bytes}")
        self.folder = Path(folder)
        self.max_bytes = int(max_bytes)
        self._used: int | None = None  # bytes on disk as this process counts them; None until the first write
        self.hits = 0
        self.misses = 0

    def queries(self, scene_points: np.ndarray, robot_positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """scene_points (N, 3), robot_positions (T, R, 3), world coordinates -> (T, N) float64 distances and the
        (N,) int64 index in [0, R) of each scene point's nearest robot point at t = 0."""
        scene = np.ascontiguousarray(scene_points)
        robot = np.ascontiguousarray(robot_positions)
        path = self.folder / f"{_digest(scene, robot)}.npz"
        cached = _read(path, robot.shape[0], scene.shape[0], robot.shape[1])
        if cached is not None:
            self.hits += 1
            return cached
        self.misses += 1
        distance, nearest = nearest_robot_points(scene, robot, dtype=np.float64)  # (T, N), (T, N)
        out = distance, nearest[0]
        self._store(path, *out)
        return out

    def summary(self) -> dict:
        """{'folder', 'entries', 'bytes'}: what is on disk now (every process's writes)."""
        files = list(self.folder.glob("*.npz")) if self.folder.is_dir() else []
        return {"folder": str(self.folder), "entries": len(files), "bytes": sum(f.stat().st_size for f in files)}

    def _store(self, path: Path, distance: np.ndarray, nearest: np.ndarray) -> None:
        if self._used is None:
            self._used = _folder_bytes(self.folder)
        if self._used + distance.nbytes + nearest.nbytes > self.max_bytes:  # past the budget: not even serialised
            return
        buffer = io.BytesIO()
        np.savez(buffer, distance=distance, nearest=nearest)
        data = buffer.getvalue()
        try:
            atomic_write_bytes(path, data)
        except OSError as e:  # a full or read-only disk costs the cache, never the training
            print(f"warning: robot-distance cache {self.folder}: cannot write ({e}); going on without storing",
                  file=sys.stderr)
            self.max_bytes = 0
            return
        self._used += len(data)


def _digest(scene: np.ndarray, robot: np.ndarray) -> str:
    h = hashlib.blake2b(_VERSION, digest_size=20)
    for a in (scene, robot):
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _read(path: Path, steps: int, points: int, robot_points: int) -> tuple[np.ndarray, np.ndarray] | None:
    """The entry at path, (steps, points) distances and (points,) indices in [0, robot_points), if it is whole and
    of the expected shapes, else None (missing or damaged)."""
    try:
        entry = np.load(path, allow_pickle=False)
        if not isinstance(entry, np.lib.npyio.NpzFile):  # a lone .npy: not an entry of this format
            return None
        with entry:
            distance, nearest = entry["distance"], entry["nearest"]
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile):  # missing, or damaged: recomputed
        return None
    if distance.shape != (steps, points) or distance.dtype != np.float64 or not np.isfinite(distance).all():
        return None
    if nearest.shape != (points,) or nearest.dtype != np.int64:
        return None
    if points and (int(nearest.min()) < 0 or int(nearest.max()) >= robot_points):
        return None
    return distance, nearest


def _folder_bytes(folder: Path) -> int:
    total = 0
    with contextlib.suppress(OSError):  # missing (nothing written yet) or unreadable: the write will tell
        for entry in os.scandir(folder):
            if entry.is_file():
                total += entry.stat().st_size
    return total
