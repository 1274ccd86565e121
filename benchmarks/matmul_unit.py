"""The benchmarks' unit of time: one dense 2048^3 float32 matmul, timed in the same process as the work.

On a shared, noisy machine a time divided by this unit compares across runs better than seconds do.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable


def matmul_seconds(n: int = 2048, repeats: int = 3, clock: Callable[[], float] = time.perf_counter,
                   device: str = "cpu", dtype=None) -> float:  # fmt: skip
    """Median seconds of one n^3 matmul on `device` by `clock` (wall time by default; time.process_time for
    process CPU time), after one untimed warm-up product. dtype: a torch dtype (default float32)."""
    import torch

    dev = torch.device(device)
    dtype = dtype or torch.float32
    a, b = torch.randn(n, n, device=dev).to(dtype), torch.randn(n, n, device=dev).to(dtype)
    a @ b
    times = []
    for _ in range(repeats):
        if dev.type == "cuda":
            torch.cuda.synchronize()
        tic = clock()
        a @ b
        if dev.type == "cuda":
            torch.cuda.synchronize()
        times.append(clock() - tic)
    return statistics.median(times)
