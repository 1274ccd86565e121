"""The released model's raw per-point input features (before its normalisation statistics).

scene (N, 9 + 2T): xyz at frame 0, rgb in [0, 1], unit normal, the gripper-open flag of every frame (T),
    the distance from the point (at frame 0) to the nearest robot point of every frame (T);
robot (T, R, 16): xyz, colour (1, 0, 1) (magenta: marks robot points), unit normal, gripper-open flag,
    velocity and acceleration per frame by central differences (one-sided at the ends, in metres per frame).
"""

from __future__ import annotations

import torch

ROBOT_COLOUR = (1.0, 0.0, 1.0)


def flow_derivatives(flows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(T, R, 3) positions -> velocity, acceleration (T, R, 3): central differences, one-sided at the ends."""
    T = flows.shape[0]
    if T < 3:
        raise ValueError(f"robot_flows: need at least 3 frames for velocity and acceleration, got {T}")

    def diff(x: torch.Tensor) -> torch.Tensor:
        return torch.cat([x[1:2] - x[0:1], (x[2:] - x[:-2]) / 2.0, x[-1:] - x[-2:-1]])

    velocity = diff(flows)
    return velocity, diff(velocity)


def robot_features(robot_flows: torch.Tensor, robot_normals: torch.Tensor, gripper_open: torch.Tensor) -> torch.Tensor:
    """robot_flows, robot_normals: (T, R, 3); gripper_open: (T,) -> (T, R, 16)."""
    T, R, _ = robot_flows.shape
    velocity, acceleration = flow_derivatives(robot_flows)
    colour = robot_flows.new_tensor(ROBOT_COLOUR).expand(T, R, 3)
    opened = gripper_open.to(robot_flows.dtype)[:, None, None].expand(T, R, 1)
    return torch.cat([robot_flows, colour, robot_normals, opened, velocity, acceleration], dim=-1)


def distance_to_robot(points: torch.Tensor, robot_flows: torch.Tensor, robot_exists: torch.Tensor | None = None,
                      chunk: int = 4096) -> torch.Tensor:  # fmt: skip
    """(N, 3) points, (T, R, 3) robot positions -> (N, T) distance to the nearest robot point per frame."""
    out = []
    for t in range(robot_flows.shape[0]):
        robot = robot_flows[t] if robot_exists is None else robot_flows[t][robot_exists[t]]
        d = [torch.cdist(points[i : i + chunk].double(), robot.double()).min(1).values
             for i in range(0, points.shape[0], chunk)]  # fmt: skip
        out.append(torch.cat(d).to(points.dtype))
    return torch.stack(out, dim=1)


def scene_features(points: torch.Tensor, colors: torch.Tensor, normals: torch.Tensor, gripper_open: torch.Tensor,
                   robot_flows: torch.Tensor, robot_exists: torch.Tensor | None = None) -> torch.Tensor:  # fmt: skip
    """points, colors ([0, 1]), normals: (N, 3); gripper_open: (T,); robot_flows: (T, R, 3) -> (N, 9 + 2T)."""
    n = points.shape[0]
    opened = gripper_open.to(points.dtype)[None, :].expand(n, -1)
    return torch.cat([points, colors, normals, opened, distance_to_robot(points, robot_flows, robot_exists)], dim=1)
