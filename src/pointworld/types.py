"""Core data types that cross folder borders.

Data flows through three stages, each with its own type:

    RawClip      what a shard stores: per-camera point flows + RGB-D + the robot's joint trajectory
      │  data.pipeline: fuse cameras, robot FK → RobotFlows, Table 1 preprocessing
      ▼
    FlowClip     one training/evaluation sample: fused scene at t=0, robot flows, future positions
      │  data.collate: pack variable-size clips
      ▼
    PackedBatch  torch tensors, points of all clips concatenated with `offsets`

Numpy arrays live in the first two stages, torch tensors in the last. Letters: N scene points,
R robot points per step, T = H + 1 frames, H prediction steps, V views, G grippers.
Every constructor validates its fields and raises ValueError naming the field.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

if TYPE_CHECKING:  # imported where used: the data, sim and annotate commands run without torch
    import torch

Domain = Literal["sim", "real"]
DOMAINS: tuple[str, ...] = ("sim", "real")


# ----------------------------------------------------------------------------------------------
# validation helpers


def check_array(
    name: str,
    value: Any,
    shape: tuple[int | None, ...],
    kind: str = "f",
    finite: bool = True,
) -> np.ndarray:
    """Check a numpy array's shape (None = any size), dtype kind ('f', 'b', 'i', 'u') and finiteness.

    Returns the array unchanged. Integer kinds 'i' and 'u' accept each other.
    """
    if not isinstance(value, np.ndarray):
        raise ValueError(f"{name}: expected a numpy array, got {type(value).__name__}")
    if value.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, value.shape)):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name}: expected shape {want}, got {tuple(value.shape)}")
    kinds = {"i": "iu", "u": "iu"}.get(kind, kind)
    if value.dtype.kind not in kinds:
        raise ValueError(f"{name}: expected dtype kind '{kind}', got {value.dtype}")
    if finite and value.dtype.kind == "f" and value.size and not np.isfinite(value).all():
        bad = int((~np.isfinite(value)).sum())
        raise ValueError(f"{name}: {bad} non-finite values (NaN or inf); clean the input first")
    return value


def check_byte_range(name: str, value: np.ndarray) -> np.ndarray:
    """Check that an integer array documented as uint8 (RGB) holds only 0..255, so storing it as
    uint8 cannot wrap values silently. Returns the array unchanged."""
    if value.dtype != np.uint8 and value.size and (value.min() < 0 or value.max() > 255):
        raise ValueError(
            f"{name}: values must lie in 0..255 (uint8 RGB), got [{value.min()}, {value.max()}]"
        )
    return value


def check_rigid_transform(name: str, T: np.ndarray, tol: float = 1e-4) -> np.ndarray:
    """Check a 4x4 homogeneous rigid transform: orthonormal rotation with det +1, last row 0 0 0 1."""
    check_array(name, T, (4, 4))
    R = T[:3, :3]
    if not np.allclose(T[3], [0, 0, 0, 1], atol=tol):
        raise ValueError(f"{name}: last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    if not np.allclose(R @ R.T, np.eye(3), atol=tol) or np.linalg.det(R) < 0:
        raise ValueError(f"{name}: rotation block is not a proper rotation (R Rᵀ ≠ I or det < 0)")
    return T


# ----------------------------------------------------------------------------------------------
# cameras and views


@dataclass(frozen=True)
class CameraIntrinsics:
    """OpenCV pinhole intrinsics (x right, y down, z forward), in pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        for key in ("fx", "fy", "cx", "cy"):
            v = getattr(self, key)
            if not np.isfinite(v):
                raise ValueError(f"intrinsics.{key}: must be finite, got {v}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"intrinsics: focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        for key in ("width", "height"):
            v = getattr(self, key)
            whole = isinstance(v, (int, np.integer)) or (isinstance(v, (float, np.floating)) and float(v).is_integer())
            if isinstance(v, bool) or not whole:
                raise ValueError(f"intrinsics.{key}: must be a whole number of pixels, got {v!r}")
            object.__setattr__(self, key, int(v))  # numpy ints and whole floats become plain ints
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"intrinsics: image size must be positive, got {self.width}x{self.height}")

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 camera matrix."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)

    @classmethod
    def from_matrix(cls, K: np.ndarray, width: int, height: int) -> CameraIntrinsics:
        """From a (3, 3) pinhole matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]; skew is not supported."""
        K = check_array("K", np.asarray(K, dtype=np.float64), (3, 3))
        if not np.allclose([K[0, 1], K[1, 0], K[2, 0], K[2, 1], K[2, 2]], [0, 0, 0, 0, 1], atol=1e-9):
            raise ValueError(f"K: expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew), got {K.tolist()}")
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height))

    def scaled(self, width: int, height: int) -> CameraIntrinsics:
        """Intrinsics of the same camera resized to width x height (pixel-centre aligned)."""
        sx, sy = width / self.width, height / self.height
        return CameraIntrinsics(
            self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5, width, height
        )


@dataclass
class RGBDView:
    """One calibrated RGB-D image.

    rgb: (H, W, 3) uint8; depth: (H, W) float32 metres along the optical axis, 0 where unknown;
    T_world_cam: (4, 4) float64 mapping camera-frame points into the world frame;
    depth_valid: (H, W) bool, defaults to depth > 0; segmentation: optional (H, W) int32 ids.
    """

    name: str
    rgb: np.ndarray
    depth: np.ndarray
    intrinsics: CameraIntrinsics
    T_world_cam: np.ndarray
    depth_valid: np.ndarray | None = None
    segmentation: np.ndarray | None = None

    def __post_init__(self) -> None:
        h, w = self.intrinsics.height, self.intrinsics.width
        check_array(f"view[{self.name}].rgb", self.rgb, (h, w, 3), kind="u")
        check_byte_range(f"view[{self.name}].rgb", self.rgb)
        check_array(f"view[{self.name}].depth", self.depth, (h, w))
        if (self.depth < 0).any():
            raise ValueError(f"view[{self.name}].depth: negative depths; use 0 for unknown pixels")
        check_rigid_transform(f"view[{self.name}].T_world_cam", self.T_world_cam)
        if self.depth_valid is None:
            self.depth_valid = self.depth > 0
        check_array(f"view[{self.name}].depth_valid", self.depth_valid, (h, w), kind="b")
        if self.segmentation is not None:
            check_array(f"view[{self.name}].segmentation", self.segmentation, (h, w), kind="i")


# ----------------------------------------------------------------------------------------------
# robot


@dataclass
class RobotTrajectory:
    """A robot's commanded motion, as stored: robot flows are rebuilt from it by forward kinematics.

    embodiment: name of a registered robot model (see pointworld.robots);
    qpos: (T, D) float64 configuration per frame in the embodiment's documented layout;
    gripper: (T, G) float32 openness per gripper in [0, 1] (1 = fully open).
    """

    embodiment: str
    qpos: np.ndarray
    gripper: np.ndarray

    def __post_init__(self) -> None:
        check_array("robot.qpos", self.qpos, (None, None))
        check_array("robot.gripper", self.gripper, (self.qpos.shape[0], None))
        if self.qpos.shape[0] < 2:
            raise ValueError(f"robot.qpos: need at least 2 frames, got {self.qpos.shape[0]}")
        if (self.gripper < -1e-6).any() or (self.gripper > 1 + 1e-6).any():
            raise ValueError("robot.gripper: openness must lie in [0, 1]")

    @property
    def num_frames(self) -> int:
        return int(self.qpos.shape[0])


@dataclass
class RobotFlows:
    """Robot surface points over time, the action representation.

    positions: (T, R, 3) float32 world positions; normals: (T, R, 3) float32 unit normals;
    gripper_openness: (T, G) float32 in [0, 1]; gripper_index: (R,) int64 in [0, G), which gripper
    each point belongs to.
    """

    positions: np.ndarray
    normals: np.ndarray
    gripper_openness: np.ndarray
    gripper_index: np.ndarray

    def __post_init__(self) -> None:
        check_array("robot_flows.positions", self.positions, (None, None, 3))
        T, R, _ = self.positions.shape
        if R == 0:
            raise ValueError("robot_flows.positions: no robot points")
        if T < 2:
            raise ValueError(f"robot_flows.positions: need at least 2 frames, got {T}")
        check_array("robot_flows.normals", self.normals, (T, R, 3))
        check_array("robot_flows.gripper_openness", self.gripper_openness, (T, None))
        check_array("robot_flows.gripper_index", self.gripper_index, (R,), kind="i")
        G = self.gripper_openness.shape[1]
        if self.gripper_index.min() < 0 or self.gripper_index.max() >= G:
            raise ValueError(f"robot_flows.gripper_index: values must lie in [0, {G}) for {G} grippers")

    @property
    def num_frames(self) -> int:
        return int(self.positions.shape[0])

    @property
    def num_points(self) -> int:
        return int(self.positions.shape[1])


# ----------------------------------------------------------------------------------------------
# stored clips


@dataclass
class CameraFlows:
    """One camera's part of a stored clip: points back-projected at t = 0 and tracked over T frames.

    view: the initial RGB-D image; flows: (T, Nc, 3) float32 world positions (flows[0] = t=0 points);
    colors: (Nc, 3) uint8; normals: (Nc, 3) float32 at t = 0; visibility: (T, Nc) bool;
    depth_valid: (Nc,) bool, whether the point's depth is trusted.
    """

    view: RGBDView
    flows: np.ndarray
    colors: np.ndarray
    normals: np.ndarray
    visibility: np.ndarray
    depth_valid: np.ndarray

    def __post_init__(self) -> None:
        name = self.view.name
        check_array(f"camera[{name}].flows", self.flows, (None, None, 3))
        T, Nc, _ = self.flows.shape
        check_array(f"camera[{name}].colors", self.colors, (Nc, 3), kind="u")
        check_byte_range(f"camera[{name}].colors", self.colors)
        check_array(f"camera[{name}].normals", self.normals, (Nc, 3))
        check_array(f"camera[{name}].visibility", self.visibility, (T, Nc), kind="b")
        check_array(f"camera[{name}].depth_valid", self.depth_valid, (Nc,), kind="b")

    @property
    def name(self) -> str:
        return self.view.name


@dataclass
class RawClip:
    """A clip as a shard stores it (one record).

    clip_id: unique key; domain: 'sim' or 'real'; cameras: one or more CameraFlows with equal T;
    robot: the robot trajectory over the same T frames; metadata: JSON-serialisable dict
    (category, seed, source episode, ...).
    """

    clip_id: str
    domain: Domain
    cameras: tuple[CameraFlows, ...]
    robot: RobotTrajectory
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.clip_id or any(c in self.clip_id for c in "./\\ "):
            raise ValueError(f"clip_id: must be non-empty without '.', '/', '\\' or spaces, got {self.clip_id!r}")
        if self.domain not in DOMAINS:
            raise ValueError(f"domain: expected one of {DOMAINS}, got {self.domain!r}")
        if not self.cameras:
            raise ValueError("cameras: a clip needs at least one camera")
        self.cameras = tuple(self.cameras)
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ValueError(f"cameras: duplicate camera names {names}")
        frames = {c.flows.shape[0] for c in self.cameras} | {self.robot.num_frames}
        if len(frames) != 1:
            raise ValueError(f"cameras/robot: all must have the same number of frames, got {sorted(frames)}")

    @property
    def num_frames(self) -> int:
        return self.robot.num_frames


# ----------------------------------------------------------------------------------------------
# model-ready samples


@dataclass
class SceneState:
    """The scene at t = 0, fused over the chosen views.

    points: (N, 3) float32 model-frame positions (after centring/augmentation);
    colors: (N, 3) float32 RGB in [0, 1]; normals: (N, 3) float32 unit normals;
    depth_valid: (N,) bool; features: optional (N, C) float32 2D-encoder features;
    source_points: optional (N, 3) float32 positions in the views' world frame, untouched by
    centring and augmentation, so points can be projected into `views` for 2D features.
    """

    points: np.ndarray
    colors: np.ndarray
    normals: np.ndarray
    depth_valid: np.ndarray
    features: np.ndarray | None = None
    source_points: np.ndarray | None = None

    def __post_init__(self) -> None:
        check_array("scene.points", self.points, (None, 3))
        N = self.points.shape[0]
        if N == 0:
            raise ValueError("scene.points: the scene cloud is empty (no valid depth in the workspace?)")
        check_array("scene.colors", self.colors, (N, 3))
        if (self.colors < -1e-6).any() or (self.colors > 1 + 1e-6).any():
            raise ValueError("scene.colors: expected RGB floats in [0, 1]")
        check_array("scene.normals", self.normals, (N, 3))
        check_array("scene.depth_valid", self.depth_valid, (N,), kind="b")
        if self.features is not None:
            check_array("scene.features", self.features, (N, None))
        if self.source_points is not None:
            check_array("scene.source_points", self.source_points, (N, 3))

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])


@dataclass
class FlowClip:
    """One sample for the world model.

    scene: SceneState at t = 0; robot: RobotFlows with T = H + 1 frames (in the same frame as
    scene.points); future_positions: optional (H, N, 3) float32 ground truth for t = 1..H;
    visibility: optional (H, N) bool, whether each ground-truth position is supervised;
    views: the RGB-D views the scene came from (for 2D encoders), possibly empty;
    robot_distance: optional (T, N) float32 distance of each scene point to the nearest robot point at each
    frame (Table 2's d_t), precomputed by a training data worker (pointworld.data.features.with_robot_distance)
    so that the model does not compute it; None: the model does. robot_nearest: optional (N,) int64 index in
    [0, R) of each scene point's nearest robot point at t = 0, from the same queries (what
    pointworld.data.features.robot_follow_displacements reads); only beside robot_distance.
    """

    scene: SceneState
    robot: RobotFlows
    domain: Domain
    future_positions: np.ndarray | None = None
    visibility: np.ndarray | None = None
    views: tuple[RGBDView, ...] = ()
    clip_id: str = ""
    metadata: dict[str, Any] = field(default_factory=dict)
    robot_distance: np.ndarray | None = None
    robot_nearest: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.domain not in DOMAINS:
            raise ValueError(f"domain: expected one of {DOMAINS}, got {self.domain!r}")
        H, N = self.robot.num_frames - 1, self.scene.num_points
        if self.future_positions is not None:
            check_array("future_positions", self.future_positions, (H, N, 3))
            if self.visibility is None:
                self.visibility = np.ones((H, N), dtype=bool)
            check_array("visibility", self.visibility, (H, N), kind="b")
        elif self.visibility is not None:
            raise ValueError("visibility: given without future_positions")
        if self.robot_distance is not None:
            check_array("robot_distance", self.robot_distance, (H + 1, N))
        if self.robot_nearest is not None:
            if self.robot_distance is None:
                raise ValueError("robot_nearest: given without robot_distance (both come from the same queries)")
            check_array("robot_nearest", self.robot_nearest, (N,), kind="i")
            if N and (int(self.robot_nearest.min()) < 0 or int(self.robot_nearest.max()) >= self.robot.num_points):
                raise ValueError(f"robot_nearest: indices must lie in [0, {self.robot.num_points}) (the robot points)")
        self.views = tuple(self.views)

    @property
    def horizon(self) -> int:
        return self.robot.num_frames - 1


# ----------------------------------------------------------------------------------------------
# packed batches


def offsets_from_counts(counts: list[int] | torch.Tensor) -> torch.Tensor:
    """(B,) counts -> (B + 1,) int64 cumulative offsets starting at 0."""
    import torch

    counts = torch.as_tensor(counts, dtype=torch.int64)
    return torch.cat([counts.new_zeros(1), counts.cumsum(0)])


def batch_index(offsets: torch.Tensor) -> torch.Tensor:
    """(B + 1,) offsets -> (offsets[-1],) int64 index of the clip each packed point belongs to."""
    import torch

    counts = offsets[1:] - offsets[:-1]
    return torch.repeat_interleave(torch.arange(len(counts), device=offsets.device), counts)


@dataclass
class PackedBatch:
    """B clips packed point-wise (no padding). Offsets are (B + 1,) int64 starting at 0.

    scene_points / scene_colors / scene_normals: (sum N, 3) float32; scene_depth_valid: (sum N,) bool;
    scene_features: optional (sum N, C); scene_offsets: (B + 1,);
    robot_positions / robot_normals: (T, sum R, 3); robot_openness: (T, sum R) openness of each
    point's gripper; robot_offsets: (B + 1,); gripper_openness: (B, T) mean openness over grippers;
    future_positions: optional (H, sum N, 3); visibility: optional (H, sum N) bool;
    is_sim: (B,) bool; clip_ids: B strings; robot_distance: optional (T, sum N) precomputed Table-2 distances
    (every clip's FlowClip.robot_distance, or pointworld.data.features.robot_queries'), which scene_features then
    reads instead of computing them; robot_nearest: optional (sum N,) int64 t = 0 nearest-robot-point index
    within each clip's robot points (every clip's FlowClip.robot_nearest), which robot_follow_displacements reads.
    """

    scene_points: torch.Tensor
    scene_colors: torch.Tensor
    scene_normals: torch.Tensor
    scene_depth_valid: torch.Tensor
    scene_offsets: torch.Tensor
    robot_positions: torch.Tensor
    robot_normals: torch.Tensor
    robot_openness: torch.Tensor
    robot_offsets: torch.Tensor
    gripper_openness: torch.Tensor
    is_sim: torch.Tensor
    scene_features: torch.Tensor | None = None
    future_positions: torch.Tensor | None = None
    visibility: torch.Tensor | None = None
    clip_ids: tuple[str, ...] = ()
    robot_distance: torch.Tensor | None = None
    robot_nearest: torch.Tensor | None = None

    @property
    def batch_size(self) -> int:
        return int(self.scene_offsets.numel() - 1)

    @property
    def num_frames(self) -> int:
        return int(self.robot_positions.shape[0])

    @property
    def horizon(self) -> int:
        return self.num_frames - 1

    def scene_batch_index(self) -> torch.Tensor:
        """(sum N,) clip index of each scene point."""
        return batch_index(self.scene_offsets)

    def robot_batch_index(self) -> torch.Tensor:
        """(sum R,) clip index of each robot point."""
        return batch_index(self.robot_offsets)

    def to(self, device: torch.device | str, non_blocking: bool = False) -> PackedBatch:
        """Copy every tensor to `device`."""
        import torch

        moved = {}
        for name, value in self.__dict__.items():
            moved[name] = value.to(device, non_blocking=non_blocking) if torch.is_tensor(value) else value
        return PackedBatch(**moved)
