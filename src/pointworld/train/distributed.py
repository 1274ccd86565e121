"""Process-group set-up for multi-process training launched by `torchrun` (DDP).

torchrun sets RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR and MASTER_PORT; multi-node runs use torchrun's
own flags (--nnodes, --node-rank, --rdzv-endpoint) and need nothing else here. The backend is NCCL when
CUDA is available, gloo otherwise (CPU).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class DistInfo:
    """This process's place in the job: rank in [0, world_size), local_rank on its node, device; joined: whether
    init_distributed joined the process group (then shutdown_distributed leaves it), not a caller before it."""

    rank: int
    world_size: int
    local_rank: int
    device: torch.device
    joined: bool = False

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def init_distributed(device: str | None = None) -> DistInfo:
    """Join the torchrun process group if WORLD_SIZE > 1 (or one is already initialised); else one process.

    device: 'cpu', 'cuda' or None (CUDA when available). Each process takes cuda:LOCAL_RANK.
    """
    use_cuda = torch.cuda.is_available() if device is None else device.startswith("cuda")
    if use_cuda and not torch.cuda.is_available():
        raise ValueError("device: CUDA was requested but is not available")
    world = int(os.environ.get("WORLD_SIZE", "1"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    joined = world > 1 and not dist.is_initialized()
    if joined:
        dist.init_process_group(backend="nccl" if use_cuda else "gloo")
    if dist.is_initialized():
        rank, world = dist.get_rank(), dist.get_world_size()
    else:
        rank, world = 0, 1
    if use_cuda:
        torch.cuda.set_device(local_rank)
        dev = torch.device("cuda", local_rank)
    else:
        dev = torch.device("cpu")
    return DistInfo(rank=rank, world_size=world, local_rank=local_rank, device=dev, joined=joined)


def shutdown_distributed() -> None:
    """Leave the process group, if there is one (a no-op otherwise). A process that exits without it can abort
    in the interpreter's teardown: gloo's worker threads still hold tensors whose release then needs the GIL of an
    interpreter being torn down (SIGABRT, "terminate called without an active exception"), which torchrun reports
    as a failed run after the training had finished."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def barrier() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.barrier()


def mean_over_processes(values: dict[str, float], device: torch.device) -> dict[str, float]:
    """Average a dict of floats over all processes, ignoring NaN entries (NaN where every process has NaN).

    Every process must pass the same keys. Identity in a single process.
    """
    if not (dist.is_available() and dist.is_initialized()) or not values:
        return values
    keys = sorted(values)
    v = torch.tensor([values[k] for k in keys], dtype=torch.float64, device=device)
    defined = ~torch.isnan(v)
    t = torch.stack([torch.where(defined, v, torch.zeros_like(v)), defined.double()])  # (2, K)
    dist.all_reduce(t)
    mean = torch.where(t[1] > 0, t[0] / t[1].clamp_min(1), torch.full_like(t[0], float("nan")))
    return dict(zip(keys, mean.tolist()))
