"""Exact nearest robot point of every scene point from float32 GEMMs, each answer certified by an error bound.

A gripper's few hundred robot points make scipy's kd-tree spend ~1-2 us per scene point (scenes lie around the
gripper, not among its points, so each query visits many cells). Brute force through a GEMM does the same work
in a few wide passes over memory instead (`benchmarks/kdtree.py`: 1.4-2.7x less CPU time on simulated clips;
2-3x on a planning batch, a scratch script), and with the checks below gives the kd-tree's distances bit for bit:

1. Both clouds are centred on the robot's bounding-box centre and rounded to float32. One GEMM of [x, 1] (N, 4)
   with [-2 r, |r|^2] (4, T R) gives f = |r|^2 - 2 x.r = |x - r|^2 - |x|^2 for every scene point x and robot
   point r; within a step the smallest f marks the nearest point.
2. f is off by the rounding of the coordinates to float32 and of the 4-term dot product. With u = 2^-24, X = |x|
   and rho the step's largest |r|, the coordinates' rounding moves f by at most 2.01 u rho^2 + 4.01 u X rho,
   |r|^2's own rounding by 1.01 u rho^2 and the dot product (gamma_4 times the sum of |terms|) by 4.02 u rho^2 +
   8.03 u X rho: in all E <= 8 u (rho^2 + 2 X rho). The true nearest point's computed f is within 2E of the
   smallest computed f, so where every other point's computed f is more than 2E above the smallest, the
   smallest's point is the nearest. The code tests with twice that margin (plus 1e-36 m^2 for float32's
   underflow, whose error is absolute).
3. The rows that fail it (ties and near ties: ~0.02 % of them on 12 simulated clips, a scratch script) are
   settled by float64 distances to all R points of their step.
4. The distance to the chosen point is computed in float64 from the given coordinates, in the kd-tree's order
   ((dx^2 + dy^2) + dz^2, then the root).
"""

from __future__ import annotations

import numpy as np
import torch

UNIT_ROUNDOFF = 2.0**-24  # float32
# float32 values of f per GEMM block (2 MiB): a block stays in cache through the argmin and min passes
BLOCK_VALUES = 1 << 19
# beyond this (metres from the robot's centre) the kd-trees answer: the margin grows with |x|, and with it the
# share of rows left to the float64 pass
MAX_EXTENT = 1e4
# rows of float64 differences (rows x R x 3) per step of the exact pass
EXACT_ROWS = 512


def nearest_points_gemm(scene: np.ndarray, robot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """scene (N, 3), robot (T, R, 3) float64 -> (T, N) float64 distances and (T, N) int64 indices in [0, R) of each
    scene point's nearest robot point at each step."""
    scene, robot = np.asarray(scene, dtype=np.float64), np.asarray(robot, dtype=np.float64)
    N, (T, R, _) = len(scene), robot.shape
    flat = robot.reshape(-1, 3)
    centre = 0.5 * (flat.min(0) + flat.max(0))
    x32, r32 = (scene - centre).astype(np.float32), (flat - centre).astype(np.float32)
    x64, r64 = x32.astype(np.float64), r32.astype(np.float64)
    x_norm = np.sqrt(np.einsum("ij,ij->i", x64, x64))  # (N,)
    r_norm2 = np.einsum("ij,ij->i", r64, r64)  # (T R,)
    rho = np.sqrt(r_norm2.reshape(T, R).max(1))  # (T,)
    margin = 32 * UNIT_ROUNDOFF * (rho[None] ** 2 + 2 * x_norm[:, None] * rho[None]) + 1e-36  # (N, T): 2 x 2E
    a = np.ones((N, 4), np.float32)
    a[:, :3] = x32
    b = np.empty((4, T * R), np.float32)
    b[:3], b[3] = -2.0 * r32.T, r_norm2

    index = np.empty(N * T, np.int64)  # (N, T) flattened, as the GEMM blocks' rows are
    unsure = np.empty(N * T, bool)
    rows = max(1, BLOCK_VALUES // (T * R))
    buffer = np.empty(min(rows, N) * T * R, np.float32)
    starts = np.arange(min(rows, N) * T) * R  # where each (point, step) row of a block starts in the buffer
    multiply = _torch_matmul_into if full_precision_torch_matmul() else _numpy_matmul_into  # decided once
    # float32 also inside a bf16 autocast region (a bf16 planning forward computes its features there)
    with torch.autocast("cpu", enabled=False):
        for lo in range(0, N, rows):
            hi = min(lo + rows, N)
            n = (hi - lo) * T
            f = multiply(a[lo:hi], b, buffer[: n * R].reshape(hi - lo, T * R)).reshape(n, R)
            best = f.argmin(1)  # numpy's argmin and min: several times faster than torch's at these shapes
            at = starts[:n] + best  # flat positions of the smallest values (cheaper than take_along_axis)
            smallest = buffer[at].astype(np.float64)
            buffer[at] = np.inf
            runner_up = f.min(1).astype(np.float64)
            index[lo * T : hi * T], unsure[lo * T : hi * T] = best, runner_up - smallest <= margin[lo:hi].reshape(-1)
    index, unsure = index.reshape(N, T), unsure.reshape(N, T)
    _settle_exactly(scene, robot, index, unsure)
    index = np.ascontiguousarray(index.T)  # (T, N)
    diff = scene[None] - flat[index + R * np.arange(T)[:, None]]  # (T, N, 3)
    distance = np.sqrt(diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1] + diff[..., 2] * diff[..., 2])
    return distance, index


def fits_gemm(scene: np.ndarray, robot: np.ndarray) -> bool:
    """Whether nearest_points_gemm's float32 bound holds for these clouds (finite, within MAX_EXTENT of the robot's
    centre)."""
    flat = robot.reshape(-1, 3)
    if len(flat) == 0:
        return False
    centre = 0.5 * (flat.min(0) + flat.max(0))
    extent = max(np.abs(scene - centre).max(initial=0.0), np.abs(flat - centre).max(initial=0.0))
    return bool(np.isfinite(extent) and extent <= MAX_EXTENT)


def _settle_exactly(scene: np.ndarray, robot: np.ndarray, index: np.ndarray, unsure: np.ndarray) -> None:
    """index[i, t] = the nearest of robot[t]'s points to scene[i] by float64 distances, for every unsure (i, t)."""
    points, steps = np.nonzero(unsure)
    for lo in range(0, len(points), EXACT_ROWS):
        p, t = points[lo : lo + EXACT_ROWS], steps[lo : lo + EXACT_ROWS]
        d = scene[p, None, :] - robot[t]  # (rows, R, 3)
        index[p, t] = (d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2]).argmin(1)


def full_precision_torch_matmul() -> bool:
    """Whether torch's float32 matmuls are IEEE float32 (its default); torch.set_float32_matmul_precision("high" or
    "medium") lets them round through TF32 or bf16, which the error bound does not allow for."""
    mkldnn = getattr(getattr(torch.backends, "mkldnn", None), "matmul", None)
    reduced = getattr(mkldnn, "fp32_precision", "none") not in ("none", "ieee")
    return torch.get_float32_matmul_precision() == "highest" and not reduced


def _torch_matmul_into(a: np.ndarray, b: np.ndarray, out: np.ndarray) -> np.ndarray:
    """out = a @ b in float32 through torch, where its matmuls are full precision: it keeps to torch's thread
    count, while numpy's OpenBLAS starts its own threads, which contend with the planner's two forward threads (two
    threads of 8 planning candidates each, a scratch script: 212-333 ms against torch's 164-208, kd-trees
    256-258)."""
    torch.mm(torch.from_numpy(a), torch.from_numpy(b), out=torch.from_numpy(out))
    return out


def _numpy_matmul_into(a: np.ndarray, b: np.ndarray, out: np.ndarray) -> np.ndarray:
    """out = a @ b in float32 through numpy, for when torch's float32 matmuls may round through TF32 or bf16."""
    return np.matmul(a, b, out=out)
