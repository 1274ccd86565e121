"""Independent model forwards on several CPU threads at once (planning's candidate batches, eval's clip chunks).

torch operators release the GIL, so Python threads that each forward their own batch of candidates run on
separate cores. On a CPU this beats giving one forward all the cores through torch's intra-op threads, because
a planning forward is thousands of small operators whose OpenMP synchronisation eats most of a second thread.
Measured on 2 cores (tiny preset, 64 candidates, 1k scene points, fp32): 7.4-8.0 candidates/s with one torch
thread, 9.1-10.0 with two intra-op threads, 12.6-12.8 as two threads of one torch thread each, with bit-identical
outputs (a candidate's prediction does not depend on which thread forwards it).

OpenMP thread counts are per calling thread, so each pool thread sets its own (torch.set_num_threads in the
pool's initializer); the caller's count is restored afterwards all the same, for a torch built on a thread pool
whose count is global. torch's grad mode, inference mode and autocast are per thread too: each call runs under
the caller's, so `with torch.no_grad(), autocast(...)` around a thread_map covers the work it hands out.
"""

from __future__ import annotations

import contextlib
import math
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING, TypeVar

if TYPE_CHECKING:  # torch is imported where used: the CLI's parser asks available_cpus() for defaults
    import torch

T = TypeVar("T")
R = TypeVar("R")

MAX_DEFAULT_THREADS = 8
"""At most this many threads by default: beyond it the Python between the operators (held under the GIL)
starts to serialise them; the remaining cores go to each thread's intra-op pool instead."""


def available_cpus() -> int:
    """CPUs this process may run on (its affinity mask; os.cpu_count() where there is no such call)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def default_threads(device: str | torch.device = "cpu") -> int:
    """Forwarding threads for `device`: the available CPUs (at most MAX_DEFAULT_THREADS) on CPU; 1 on an
    accelerator, whose kernels one thread already keeps busy."""
    import torch

    if torch.device(device).type != "cpu":
        return 1
    return max(1, min(available_cpus(), MAX_DEFAULT_THREADS))


def split(count: int, batch_size: int, threads: int) -> list[slice]:
    """Slices of `count` items in batches of at most `batch_size`, and at least `threads` batches where there
    are that many items, so that every thread gets work (8 candidates on 2 threads: two batches of 4)."""
    if count <= 0:
        return []
    size = max(1, min(batch_size, math.ceil(count / max(1, threads))))
    return [slice(s, min(s + size, count)) for s in range(0, count, size)]


def thread_map(fn: Callable[[T], R], items: Sequence[T], threads: int) -> list[R]:
    """[fn(x) for x in items], on up to `threads` threads, each with available_cpus() // threads torch threads.
    In order; an exception in any call is raised here. One thread (or one item): a plain loop in this thread."""
    threads = min(threads, len(items))
    if threads <= 1:
        return [fn(x) for x in items]
    import torch

    in_callers_modes = _in_modes_of_caller(fn)
    intra, before = max(1, available_cpus() // threads), torch.get_num_threads()
    try:
        with ThreadPoolExecutor(threads, initializer=torch.set_num_threads, initargs=(intra,)) as pool:
            return list(pool.map(in_callers_modes, items))
    finally:
        torch.set_num_threads(before)


def _in_modes_of_caller(fn: Callable[[T], R]) -> Callable[[T], R]:
    """fn, run under the calling thread's grad mode, inference mode and autocast (torch keeps them per thread,
    and a pool thread starts with gradients on and no autocast)."""
    import torch

    inference, grad = torch.is_inference_mode_enabled(), torch.is_grad_enabled()
    autocasts = [(d, torch.get_autocast_dtype(d)) for d in ("cpu", "cuda") if torch.is_autocast_enabled(d)]

    def run(x: T) -> R:
        with contextlib.ExitStack() as modes:
            modes.enter_context(torch.inference_mode() if inference else torch.set_grad_enabled(grad))
            for device_type, dtype in autocasts:
                modes.enter_context(torch.autocast(device_type, dtype=dtype))
            return fn(x)

    return run
