"""Dynamics callables: (scene, K candidate motions) -> where every scene point is at frames 1..L.

    class Dynamics(Protocol):
        def __call__(self, scene: SceneState, candidates: Candidates) -> np.ndarray  # (K, L, N, 3)

The planner talks to a world model only through this callable. Three implementations live here, one more
(the simulator oracle) in pointworld.plan.oracle:

- ChunkedDynamics(window_fn, window): splits the L steps into windows of the model's H and rolls each
  candidate's scene forward window by window; the scene handed to window w + 1 is the one predicted at the
  end of window w. What is approximated there: positions come from the prediction, but colours, normals,
  depth validity and 2D features are carried over from the captured scene (normals are not rotated with
  the points; the model sees no new points where the motion uncovered surfaces).
- model_dynamics(world_model): ChunkedDynamics over a pointworld.model.inference.WorldModel. Each window
  is centred as the data pipeline centres a training clip (mean of the window's first-frame scene and robot
  points), packed for K candidates at once, and forwarded in batches of `batch_size`.
- zero_motion_dynamics(): nothing moves.
- gripper_follow_dynamics(radius): the gripper_follow baseline of pointworld.model.baselines (points within
  `radius` of a robot point at a window's start move with their nearest robot point), batched over K.

Every dynamics counts its forward calls in `.calls` (model calls per plan are reported from it).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Protocol

import numpy as np
import torch

from pointworld.geometry.neighbors import nearest_robot_index
from pointworld.parallel import default_threads, split, thread_map
from pointworld.plan.candidates import CandidateFlows, Candidates, robot_flows_for
from pointworld.types import PackedBatch, SceneState, offsets_from_counts


class Dynamics(Protocol):
    """(scene with N points, K candidates over L steps) -> (K, L, N, 3) positions at frames 1..L."""

    def __call__(self, scene: SceneState, candidates: Candidates) -> np.ndarray: ...


WindowFn = Callable[[torch.Tensor, SceneState, CandidateFlows], torch.Tensor]
"""(points (K, N, 3) at the window start, the captured scene (colours/normals/features), robot flows of the
window (K, H + 1, R, 3)) -> positions (K, H, N, 3) at the window's frames 1..H."""


class ChunkedDynamics:
    """A window model of horizon `window` turned into an L-step Dynamics by chaining windows.

    window_fn: see WindowFn; window: H, the steps per window (a last shorter window is padded by holding
    the final robot pose, and only its first steps are kept); batch_size: candidates per window_fn call;
    threads: batches rolled out at once on that many threads (pointworld.parallel; window_fn must then be
    thread-safe, as WorldModel's forward is). With threads > 1 the candidates are split into at least that
    many batches, so a K below threads x batch_size still keeps every thread busy.
    """

    def __init__(self, window_fn: WindowFn, window: int, batch_size: int = 64, name: str = "chunked",
                 threads: int = 1) -> None:  # fmt: skip
        if window < 1:
            raise ValueError(f"window: must be >= 1, got {window}")
        if batch_size < 1:
            raise ValueError(f"batch_size: must be >= 1, got {batch_size}")
        if threads < 1:
            raise ValueError(f"threads: must be >= 1, got {threads}")
        self.window_fn, self.window, self.batch_size, self.name = window_fn, int(window), int(batch_size), name
        self.threads = int(threads)
        self.calls = 0
        """window_fn calls so far (one per window per batch of candidates)."""

    def __call__(self, scene: SceneState, candidates: Candidates) -> np.ndarray:
        batches = split(candidates.num_candidates, self.batch_size, self.threads)
        out = thread_map(lambda part: self._rollout(scene, candidates.select(part)), batches, self.threads)
        # counted here, not in _rollout, which runs on several threads at once
        self.calls += len(batches) * math.ceil(candidates.num_steps / self.window)
        return np.concatenate(out)

    def _rollout(self, scene: SceneState, candidates: Candidates) -> np.ndarray:
        K, L = candidates.num_candidates, candidates.num_steps
        padded = _pad_to_windows(candidates, self.window)
        points = torch.as_tensor(scene.points, dtype=torch.float32).expand(K, -1, -1)  # (K, N, 3)
        steps = []
        for start in range(0, L, self.window):
            flows = robot_flows_for(padded, start, start + self.window)  # (K, H + 1, R, 3)
            predicted = self.window_fn(points, scene, flows)  # (K, H, N, 3)
            steps.append(predicted[:, : min(self.window, L - start)])
            points = predicted[:, -1]  # the next window starts from the scene predicted at this one's end
        return torch.cat(steps, dim=1).numpy().astype(np.float32)  # (K, L, N, 3)


def _pad_to_windows(candidates: Candidates, window: int) -> Candidates:
    """Extend L to a multiple of `window` by holding the last pose and openness."""
    L = candidates.num_steps
    extra = -L % window
    if extra == 0:
        return candidates
    poses = np.concatenate([candidates.poses, np.repeat(candidates.poses[:, -1:], extra, axis=1)], axis=1)
    openness = np.concatenate([candidates.openness, np.repeat(candidates.openness[:, -1:], extra, axis=1)], axis=1)
    return Candidates(poses=poses, openness=openness)


# ------------------------------------------------------------------------------------------------
# the learned model


def pack_window(points: torch.Tensor, scene: SceneState, flows: CandidateFlows) -> tuple[PackedBatch, torch.Tensor]:
    """K candidate windows as one PackedBatch centred per candidate, and the centres (K, 3).

    points: (K, N, 3) scene positions at the window start; scene: colours/normals/validity/features of the
    N points; flows: robot flows (K, T, R, 3). Centring follows pointworld.data.pipeline: the mean of the
    first-frame scene and robot points together.
    """
    K, N, _ = points.shape
    T, R = flows.positions.shape[1:3]
    centre = torch.cat([points, flows.positions[:, 0]], dim=1).double().mean(dim=1).float()  # (K, 3)
    scene_pts = (points - centre[:, None]).reshape(K * N, 3)  # (K N, 3)
    robot_pts = (flows.positions - centre[:, None, None]).transpose(0, 1).reshape(T, K * R, 3)  # (T, K R, 3)
    robot_nrm = flows.normals.transpose(0, 1).reshape(T, K * R, 3)
    openness = flows.openness.transpose(0, 1)  # (T, K): one gripper, every point carries its openness
    features = None
    if scene.features is not None:
        features = torch.as_tensor(scene.features, dtype=torch.float32).repeat(K, 1)
    batch = PackedBatch(
        scene_points=scene_pts.contiguous(),
        scene_colors=torch.as_tensor(scene.colors, dtype=torch.float32).repeat(K, 1),
        scene_normals=torch.as_tensor(scene.normals, dtype=torch.float32).repeat(K, 1),
        scene_depth_valid=torch.as_tensor(scene.depth_valid).repeat(K),
        scene_offsets=offsets_from_counts([N] * K),
        robot_positions=robot_pts.contiguous(),
        robot_normals=robot_nrm.contiguous(),
        robot_openness=openness.repeat_interleave(R, dim=1).contiguous(),
        robot_offsets=offsets_from_counts([R] * K),
        gripper_openness=flows.openness.contiguous(),
        is_sim=torch.zeros(K, dtype=torch.bool),
        scene_features=features,
    )
    return batch, centre


def model_window_fn(world_model) -> WindowFn:
    """The window function of a pointworld.model.inference.WorldModel (any checkpoint)."""
    uses_features = world_model.model.image_dim > 0

    def window(points: torch.Tensor, scene: SceneState, flows: CandidateFlows) -> torch.Tensor:
        K, N, _ = points.shape
        T = flows.positions.shape[1]
        if T != world_model.horizon + 1:
            raise ValueError(f"flows: the model takes H + 1 = {world_model.horizon + 1} frames, got {T}")
        if not uses_features and scene.features is not None:
            scene = SceneState(scene.points, scene.colors, scene.normals, scene.depth_valid)
        if uses_features and scene.features is None:
            raise ValueError("scene.features: this model's 2D encoder needs per-point features")
        batch, centre = pack_window(points, scene, flows)
        positions, _ = world_model.predict_batch(batch)  # (H, K N, 3)
        H = positions.shape[0]
        return positions.cpu().view(H, K, N, 3).transpose(0, 1) + centre[:, None, None]  # (K, H, N, 3)

    return window


def model_dynamics(world_model, batch_size: int = 16, threads: int | None = None) -> ChunkedDynamics:
    """The learned dynamics: a WorldModel chained over windows of its horizon, K candidates per call, on
    `threads` threads (default pointworld.parallel.default_threads: the available CPUs on a CPU, one on a GPU)."""
    threads = default_threads(world_model.device) if threads is None else threads
    return ChunkedDynamics(model_window_fn(world_model), world_model.horizon, batch_size, name="model",
                           threads=threads)  # fmt: skip


# ------------------------------------------------------------------------------------------------
# baselines


def zero_motion_window(points: torch.Tensor, scene: SceneState, flows: CandidateFlows) -> torch.Tensor:
    """Nothing moves: (K, H, N, 3) copies of the window's start positions."""
    H = flows.positions.shape[1] - 1
    return points[:, None].expand(-1, H, -1, -1).clone()


def gripper_follow_window(radius: float) -> WindowFn:
    """The gripper_follow rule of pointworld.model.baselines.GripperFollow, batched over K candidates:
    a point whose nearest robot point at the window start lies within `radius` copies that robot point's
    displacement r_k − r_0 at every step; others stay put."""
    if radius <= 0:
        raise ValueError(f"radius: must be positive, got {radius}")

    def window(points: torch.Tensor, scene: SceneState, flows: CandidateFlows) -> torch.Tensor:
        robot = flows.positions  # (K, T, R, 3)
        nearest = _nearest_at_start(points, robot[:, 0])  # (K, N)
        gather = nearest[:, None, :, None].expand(-1, robot.shape[1], -1, 3)  # (K, T, N, 3)
        carried = torch.gather(robot, 2, gather)  # (K, T, N, 3) nearest robot point over time
        attached = ((points - carried[:, 0]).norm(dim=-1) < radius).to(points.dtype)  # (K, N), as GripperFollow
        moves = carried[:, 1:] - carried[:, :1]  # (K, H, N, 3)
        return points[:, None] + moves * attached[:, None, :, None]

    return window


def _nearest_at_start(points: torch.Tensor, robot: torch.Tensor) -> torch.Tensor:
    """(K, N, 3) scene points, (K, R, 3) robot points -> (K, N) int64 index of each point's nearest robot point,
    candidate by candidate: on CPU the exact float64 search GripperFollow's kd-tree also gives (a float32 cdist
    can pick a farther point of a near tie), and no (K, N, R) distance tensor (207 MB at K = 64 of 1.6k x 500)."""
    if points.shape[0] == 0:
        return torch.zeros(points.shape[:2], dtype=torch.int64, device=points.device)
    return torch.stack([nearest_robot_index(p, r) for p, r in zip(points, robot)])


def zero_motion_dynamics(window: int = 10, batch_size: int = 64) -> ChunkedDynamics:
    return ChunkedDynamics(zero_motion_window, window, batch_size, name="zero_motion")


def gripper_follow_dynamics(radius: float = 0.05, window: int = 10, batch_size: int = 64) -> ChunkedDynamics:
    """gripper_follow chained over windows; radius defaults to EvalConfig.gripper_follow_radius (5 cm)."""
    return ChunkedDynamics(gripper_follow_window(radius), window, batch_size, name="gripper_follow")
