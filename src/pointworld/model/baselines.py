"""Baseline world models with the PointWorld interface: forward(batch) -> (positions, log_variance).

positions: (H, sum N, 3) predicted scene-point positions for steps 1..H; log_variance: (H, sum N).

- ZeroMotion: nothing moves (positions = x_0); a constant log-variance; no parameters.
- GripperFollow: a kinematic heuristic. Each scene point whose nearest robot point at t = 0 lies within
  `radius` is treated as attached to that robot point and copies its displacement r_k − r_0 at every
  step; all other points stay put. No parameters.
- GBND: graph-based neural dynamics, the starting point of the paper's roadmap (walkthrough chapter 9).
  A k-NN particle graph over the scene points at t = 0 and the robot points of every step, a few rounds of
  edge/node MLP message passing into the scene nodes, and a per-point head emitting H displacements and
  H log-variances. Trained with the same data, loss and trainer as PointWorld.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import nn

from pointworld.config import GBNDConfig
from pointworld.types import PackedBatch

# Positions enter the networks in units of 10 cm so typical offsets are O(1).
POSITION_SCALE = 10.0
# The displacement head's raw output is multiplied by this (metres), so an untrained GBND predicts
# centimetre-scale motion rather than metre-scale noise.
DISPLACEMENT_SCALE = 0.05


def _check_batch(batch: PackedBatch) -> None:
    if batch.scene_points.shape[0] == 0:
        raise ValueError("batch.scene_points: no scene points")
    if batch.horizon < 1:
        raise ValueError(f"batch.robot_positions: need at least 2 frames, got {batch.num_frames}")


class ZeroMotion(nn.Module):
    """Every point stays at its t = 0 position; log-variance is the constant `log_variance`."""

    def __init__(self, log_variance: float = 0.0) -> None:
        super().__init__()
        self.log_variance = float(log_variance)

    def forward(self, batch: PackedBatch) -> tuple[torch.Tensor, torch.Tensor]:
        _check_batch(batch)
        H, x0 = batch.horizon, batch.scene_points
        positions = x0[None].expand(H, -1, -1).clone()  # (H, sum N, 3)
        return positions, torch.full(positions.shape[:2], self.log_variance, device=x0.device)


def nearest_neighbours(query: torch.Tensor, ref: torch.Tensor, k: int, exclude_self: bool = False) -> torch.Tensor:
    """(M, k') indices into ref of the k nearest ref points of each query point, k' = min(k, usable refs).

    query: (M, 3), ref: (N, 3). exclude_self assumes query is ref and drops each point's own index.
    On CPU an exact kd-tree in float64 (scipy), on other devices torch.cdist in row chunks (memory O(chunk · N)).
    Either way the neighbours are the k nearest; between points at the same distance the pick is arbitrary.
    """
    k_eff = min(k, ref.shape[0] - int(exclude_self))
    if k_eff <= 0:
        return torch.zeros(query.shape[0], 0, dtype=torch.int64, device=query.device)
    if query.device.type == "cpu":
        return _kdtree_neighbours(query, ref, k_eff, exclude_self)
    out = []
    chunk = max(1, (1 << 22) // max(1, ref.shape[0]))
    for start in range(0, query.shape[0], chunk):
        d = torch.cdist(query[start : start + chunk], ref)  # (chunk, N)
        if exclude_self:
            rows = torch.arange(d.shape[0], device=d.device)
            d[rows, rows + start] = float("inf")
        out.append(d.topk(k_eff, dim=1, largest=False).indices)
    return torch.cat(out)


def _kdtree_neighbours(query: torch.Tensor, ref: torch.Tensor, k: int, exclude_self: bool) -> torch.Tensor:
    """nearest_neighbours on CPU: 3.8x faster than cdist + topk on 3.5k-point clips, and exact where cdist's
    |a|^2 + |b|^2 - 2ab in float32 is off by ~1e-7 m^2, a fifth of a 5 mm neighbour's squared distance."""
    points = query.detach().double().numpy()
    _, index = cKDTree(ref.detach().double().numpy()).query(points, k + int(exclude_self))
    index = index.reshape(points.shape[0], -1)
    if exclude_self:
        own = index == np.arange(points.shape[0])[:, None]
        own[~own.any(1), -1] = True  # itself not among them (k+1 duplicates of it): drop the farthest instead
        index = index[~own].reshape(points.shape[0], k)
    return torch.from_numpy(index.astype(np.int64))


class GripperFollow(nn.Module):
    """Scene points within `radius` of a robot point at t = 0 move rigidly with their nearest robot point."""

    def __init__(self, radius: float = 0.05, log_variance: float = 0.0) -> None:
        super().__init__()
        if radius <= 0:
            raise ValueError(f"radius: must be positive, got {radius}")
        self.radius = float(radius)
        self.log_variance = float(log_variance)

    def forward(self, batch: PackedBatch) -> tuple[torch.Tensor, torch.Tensor]:
        _check_batch(batch)
        x0, robot = batch.scene_points, batch.robot_positions  # (sum N, 3), (T, sum R, 3)
        H = batch.horizon
        displacement = torch.zeros(H, x0.shape[0], 3, dtype=x0.dtype, device=x0.device)
        for b in range(batch.batch_size):
            s0, s1 = int(batch.scene_offsets[b]), int(batch.scene_offsets[b + 1])
            r0, r1 = int(batch.robot_offsets[b]), int(batch.robot_offsets[b + 1])
            clip_robot = robot[:, r0:r1]  # (T, R_b, 3)
            nearest = nearest_neighbours(x0[s0:s1], clip_robot[0], 1)[:, 0]  # (N_b,)
            attached = (x0[s0:s1] - clip_robot[0, nearest]).norm(dim=-1) < self.radius
            moves = clip_robot[1:, nearest] - clip_robot[0, nearest][None]  # (H, N_b, 3)
            displacement[:, s0:s1] = moves * attached[None, :, None]
        positions = x0[None] + displacement
        return positions, torch.full(positions.shape[:2], self.log_variance, device=x0.device)


def _mlp(inp: int, hidden: int, out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(inp, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU(), nn.Linear(hidden, out)
    )


def _scatter_mean(values: torch.Tensor, index: torch.Tensor, size: int) -> torch.Tensor:
    """(E, C) values averaged into (size, C) rows by index (E,); rows with no entry are zero."""
    total = values.new_zeros(size, values.shape[1]).index_add_(0, index, values)
    count = values.new_zeros(size).index_add_(0, index, values.new_ones(index.shape[0]))
    return total / count.clamp_min(1)[:, None]


class _EdgeMLP(nn.Module):
    """MLP on [h_dst, h_src, geometry] per edge, its first (linear) layer split by input so the two node
    parts are computed once per node, not once per edge — the same function, several times cheaper."""

    def __init__(self, hidden: int, geo: int = 4) -> None:
        super().__init__()
        self.dst = nn.Linear(hidden, hidden)
        self.src = nn.Linear(hidden, hidden, bias=False)
        self.geo = nn.Linear(geo, hidden, bias=False)
        self.rest = nn.Sequential(nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU(), nn.Linear(hidden, hidden))

    def forward(self, h_dst, h_src, dst, src, geo):
        """h_dst (N, C), h_src (M, C) node embeddings; dst, src (E,) edge endpoints; geo (E, 4) -> (E, C)."""
        return self.rest(self.dst(h_dst)[dst] + self.src(h_src)[src] + self.geo(geo))


class _Graph:
    """Edges of a packed batch: scene→scene (ss) and robot→scene (rs), as flat (src, dst) index pairs."""

    def __init__(self, ss_src, ss_dst, rs_src, rs_dst) -> None:
        self.ss_src, self.ss_dst, self.rs_src, self.rs_dst = ss_src, ss_dst, rs_src, rs_dst


class GBND(nn.Module):
    """Graph-based neural dynamics over a k-NN particle graph (see module docstring).

    Scene node input (9): position, colour, normal. Robot node (one per kept robot point and step, 11):
    displacement from its t = 0 position, step velocity, normal, gripper openness, normalised time t/(T-1).
    Edge input: both endpoint embeddings, the relative offset and its length.
    """

    SCENE_IN = 9
    ROBOT_IN = 11

    def __init__(self, cfg: GBNDConfig | None = None) -> None:
        super().__init__()
        cfg = cfg if cfg is not None else GBNDConfig()
        self.cfg = cfg
        h = cfg.hidden
        self.scene_encoder = _mlp(self.SCENE_IN, h, h)
        self.robot_encoder = _mlp(self.ROBOT_IN, h, h)
        self.scene_edges = nn.ModuleList([_EdgeMLP(h) for _ in range(cfg.rounds)])
        self.robot_edges = nn.ModuleList([_EdgeMLP(h) for _ in range(cfg.rounds)])
        self.node_updates = nn.ModuleList([_mlp(3 * h, h, h) for _ in range(cfg.rounds)])
        self.norms = nn.ModuleList([nn.LayerNorm(h) for _ in range(cfg.rounds)])
        self.head = _mlp(h, h, 4 * cfg.horizon)

    # -- graph -----------------------------------------------------------------------------------

    def _robot_nodes(self, batch: PackedBatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Kept robot points of every step: positions (M, 3), features (M, 11), clip offsets (B + 1,)."""
        T = batch.num_frames
        pos, normals, openness = batch.robot_positions, batch.robot_normals, batch.robot_openness
        velocity = torch.cat([torch.zeros_like(pos[:1]), pos[1:] - pos[:-1]])  # (T, sum R, 3)
        time = torch.linspace(0, 1, T, device=pos.device)[:, None, None].expand(T, pos.shape[1], 1)
        feats = torch.cat(
            [(pos - pos[:1]) * POSITION_SCALE, velocity * POSITION_SCALE * 10, normals, openness[..., None], time],
            dim=-1,
        )  # (T, sum R, 11)
        all_pos, all_feats, counts = [], [], []
        for b in range(batch.batch_size):
            r0, r1 = int(batch.robot_offsets[b]), int(batch.robot_offsets[b + 1])
            keep = min(r1 - r0, self.cfg.robot_points_per_step)
            idx = torch.linspace(r0, r1 - 1, keep, device=pos.device).round().long()
            all_pos.append(pos[:, idx].reshape(-1, 3))  # (T * keep, 3)
            all_feats.append(feats[:, idx].reshape(-1, self.ROBOT_IN))
            counts.append(T * keep)
        offsets = torch.tensor([0, *counts], device=pos.device).cumsum(0)
        return torch.cat(all_pos), torch.cat(all_feats), offsets

    @torch.no_grad()
    def _build_graph(self, batch: PackedBatch, robot_pos: torch.Tensor, robot_offsets: torch.Tensor) -> _Graph:
        x0 = batch.scene_points
        ss_src, ss_dst, rs_src, rs_dst = [], [], [], []
        for b in range(batch.batch_size):
            s0, s1 = int(batch.scene_offsets[b]), int(batch.scene_offsets[b + 1])
            q0, q1 = int(robot_offsets[b]), int(robot_offsets[b + 1])
            dst = torch.arange(s0, s1, device=x0.device)
            nn_s = nearest_neighbours(x0[s0:s1], x0[s0:s1], self.cfg.k_scene, exclude_self=True)  # (N_b, k)
            ss_src.append((nn_s + s0).reshape(-1))
            ss_dst.append(dst.repeat_interleave(nn_s.shape[1]))
            nn_r = nearest_neighbours(x0[s0:s1], robot_pos[q0:q1], self.cfg.k_robot)  # (N_b, k)
            rs_src.append((nn_r + q0).reshape(-1))
            rs_dst.append(dst.repeat_interleave(nn_r.shape[1]))
        return _Graph(torch.cat(ss_src), torch.cat(ss_dst), torch.cat(rs_src), torch.cat(rs_dst))

    # -- forward ---------------------------------------------------------------------------------

    def forward(self, batch: PackedBatch) -> tuple[torch.Tensor, torch.Tensor]:
        _check_batch(batch)
        H = self.cfg.horizon
        if batch.horizon != H:
            raise ValueError(f"batch.robot_positions: GBND was built for horizon {H}, got {batch.horizon}")
        x0 = batch.scene_points
        robot_pos, robot_feats, robot_offsets = self._robot_nodes(batch)
        graph = self._build_graph(batch, robot_pos, robot_offsets)

        h = self.scene_encoder(torch.cat([x0 * POSITION_SCALE, batch.scene_colors, batch.scene_normals], -1))
        g = self.robot_encoder(robot_feats)
        n = x0.shape[0]
        ss_rel = (x0[graph.ss_src] - x0[graph.ss_dst]) * POSITION_SCALE  # (E_ss, 3)
        rs_rel = (robot_pos[graph.rs_src] - x0[graph.rs_dst]) * POSITION_SCALE  # (E_rs, 3)
        ss_geo = torch.cat([ss_rel, ss_rel.norm(dim=-1, keepdim=True)], -1)
        rs_geo = torch.cat([rs_rel, rs_rel.norm(dim=-1, keepdim=True)], -1)
        for r in range(self.cfg.rounds):
            m_ss = self.scene_edges[r](h, h, graph.ss_dst, graph.ss_src, ss_geo)
            m_rs = self.robot_edges[r](h, g, graph.rs_dst, graph.rs_src, rs_geo)
            agg = torch.cat([_scatter_mean(m_ss, graph.ss_dst, n), _scatter_mean(m_rs, graph.rs_dst, n)], -1)
            h = self.norms[r](h + self.node_updates[r](torch.cat([h, agg], -1)))

        out = self.head(h).reshape(n, H, 4).transpose(0, 1)  # (H, sum N, 4)
        positions = x0[None] + DISPLACEMENT_SCALE * out[..., :3]
        return positions, out[..., 3]


BASELINE_NAMES: tuple[str, ...] = ("zero_motion", "gripper_follow", "gbnd")


def build_parameter_free_baseline(name: str, gripper_radius: float = 0.05) -> nn.Module:
    """'zero_motion' or 'gripper_follow' (gbnd needs training: load it from its checkpoint)."""
    if name == "zero_motion":
        return ZeroMotion()
    if name == "gripper_follow":
        return GripperFollow(radius=gripper_radius)
    raise ValueError(f"baseline: expected 'zero_motion' or 'gripper_follow', got {name!r}")
