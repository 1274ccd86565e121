"""Shared test helpers: small random clips built directly from the core types."""
from __future__ import annotations

import importlib.util
import os
import socket
from pathlib import Path

import numpy as np
import pytest
import torch

# MuJoCo picks its GL backend at first import, so set it before any test imports mujoco.
os.environ.setdefault("MUJOCO_GL", "egl")

from pointworld.types import (
    CameraFlows,
    CameraIntrinsics,
    FlowClip,
    RawClip,
    RGBDView,
    RobotFlows,
    RobotTrajectory,
    SceneState,
)


def random_flow_clip(
    rng: np.random.Generator, num_points: int = 200, num_robot: int = 50, horizon: int = 10, domain: str = "sim"
) -> FlowClip:
    """A random but well-formed FlowClip: a box of points, a gripper cloud sweeping across it."""
    T = horizon + 1
    points = rng.uniform(-0.3, 0.3, size=(num_points, 3)).astype(np.float32)
    normals = rng.normal(size=(num_points, 3)).astype(np.float32)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    start = rng.uniform(-0.05, 0.05, size=(num_robot, 3)).astype(np.float32) + np.array([-0.4, 0, 0.1], np.float32)
    sweep = np.linspace(0, 0.3, T, dtype=np.float32)[:, None, None] * np.array([1, 0, 0], np.float32)
    robot_pos = start[None] + sweep
    robot_n = np.broadcast_to(normals[:1], (T, num_robot, 3)).copy()
    future = points[None] + rng.normal(scale=0.01, size=(horizon, num_points, 3)).astype(np.float32)
    return FlowClip(
        scene=SceneState(
            points=points,
            colors=rng.uniform(0, 1, size=(num_points, 3)).astype(np.float32),
            normals=normals,
            depth_valid=np.ones(num_points, dtype=bool),
        ),
        robot=RobotFlows(
            positions=robot_pos,
            normals=robot_n,
            gripper_openness=np.linspace(1, 0, T, dtype=np.float32)[:, None],
            gripper_index=np.zeros(num_robot, dtype=np.int64),
        ),
        domain=domain,
        future_positions=future,
        visibility=rng.uniform(size=(horizon, num_points)) > 0.1,
        clip_id=f"clip{int(rng.integers(1 << 30))}",
    )


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Tests run many small ops: one thread avoids OpenMP oversubscription on a 2-core machine."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _rotation_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def sliding_robot_flows(rng: np.random.Generator, frames: int, num_points: int = 80) -> RobotFlows:
    """A blob of robot points 30 cm up (3 cm spread) sliding 20 cm along x over the clip; random unit normals."""
    start = rng.normal(scale=0.03, size=(num_points, 3)) + [0.0, 0.0, 0.3]
    positions = start[None] + np.linspace(0, 0.2, frames)[:, None, None] * np.array([1.0, 0, 0])
    normals = rng.normal(size=(num_points, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return RobotFlows(
        positions=positions.astype(np.float32),
        normals=np.broadcast_to(normals, (frames, num_points, 3)).astype(np.float32),
        gripper_openness=np.linspace(1, 0, frames, dtype=np.float32)[:, None],
        gripper_index=np.zeros(num_points, dtype=np.int64),
    )


def random_raw_clip(
    rng: np.random.Generator,
    clip_id: str,
    cameras: tuple[str, ...] = ("left", "head"),
    frames: int = 4,
    points: int = 37,
    size: tuple[int, int] = (9, 6),
    domain: str = "sim",
    category: str | None = "rigid",
) -> RawClip:
    """A small well-formed RawClip with random content in every field (sizes chosen to be awkward).

    Camera i has points + 3 i points, a few unknown / untrusted depth pixels, and (camera 0 only) a
    segmentation image; the robot is a "free_2f85" trajectory (position, unit quaternion, fingers).
    """
    width, height = size
    cams = []
    for i, name in enumerate(cameras):
        nc = points + 3 * i  # cameras differ in point count
        depth = rng.uniform(0.3, 2.5, size=(height, width)).astype(np.float32)
        depth[0, :3] = 0.0  # unknown pixels
        depth[1, 0] = 0.0002  # positive but below half a millimetre: must stay valid
        valid = depth > 0
        valid[2, 2] = False  # a pixel with depth that is not trusted
        T = np.eye(4)
        T[:3, :3] = _rotation_z(rng.uniform(-3, 3))
        T[:3, 3] = rng.normal(size=3)
        view = RGBDView(
            name=name,
            rgb=rng.integers(0, 256, size=(height, width, 3), dtype=np.uint8),
            depth=depth,
            intrinsics=CameraIntrinsics(fx=7.3 + i, fy=7.1, cx=4.2, cy=2.9, width=width, height=height),
            T_world_cam=T,
            depth_valid=valid,
            segmentation=rng.integers(-1, 70000, size=(height, width)).astype(np.int32) if i == 0 else None,
        )
        normals = rng.normal(size=(nc, 3)).astype(np.float32)
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        cams.append(
            CameraFlows(
                view=view,
                flows=rng.normal(size=(frames, nc, 3)).astype(np.float32),
                colors=rng.integers(0, 256, size=(nc, 3), dtype=np.uint8),
                normals=normals,
                visibility=rng.uniform(size=(frames, nc)) > 0.3,
                depth_valid=rng.uniform(size=nc) > 0.2,
            )
        )
    metadata = {"seed": int(rng.integers(1000)), "source": "test", "nested": {"a": [1, 2.5]}}
    if category is not None:
        metadata["category"] = category
    quat = rng.normal(size=(frames, 4))
    qpos = np.concatenate(
        [rng.uniform(-0.3, 0.3, (frames, 3)), quat / np.linalg.norm(quat, axis=1, keepdims=True),
         rng.uniform(0, 0.5, (frames, 6))], axis=1
    )  # (T, 13) in the free_2f85 layout
    return RawClip(
        clip_id=clip_id,
        domain=domain,
        cameras=tuple(cams),
        robot=RobotTrajectory(
            embodiment="free_2f85",
            qpos=qpos,
            gripper=rng.uniform(0, 1, size=(frames, 1)).astype(np.float32),
        ),
        metadata=metadata,
    )


def write_random_shards(out, seed: int, count: int, **clip_kw):
    """`count` random_raw_clip clips ("clip0", "clip1", ...) of one seed, two per shard, written to `out`."""
    from pointworld.data.shards import ShardWriter

    rng = np.random.default_rng(seed)
    with ShardWriter(out, max_clips_per_shard=2) as writer:
        for i in range(count):
            writer.write(random_raw_clip(rng, f"clip{i}", **clip_kw))
    return out


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (for a process group's MASTER_PORT)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def load_benchmark(name: str):
    """benchmarks/<name>.py as a module, without putting benchmarks/ (model.py, plan.py, ...) on sys.path."""
    spec = importlib.util.spec_from_file_location(f"bench_{name}", BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
