"""Keep freed CPU memory in the process instead of handing it back to the kernel after every tensor.

PyTorch's CPU allocator is plain malloc. glibc serves a block above its mmap threshold (at most 32 MiB, grown
only by frees) with a fresh mmap, and unmaps it on free, so every large temporary of a forward (a (K N, C)
activation of a batched planning pass is 10-100 MiB) is page-faulted in, zero-filled by the kernel, and
returned, once per op. On one thread of this CPU that costs about 1 ms per 1-2 MiB: measured on a 104k x 128
float32 GELU, 47 ms with the defaults against 7.7 ms once the heap keeps its memory (the op itself); batched
planning at K = 64 spent a third of its time in those faults (benchmarks/model.py).

`keep_freed_memory()` sets glibc's M_MMAP_THRESHOLD to 1 GiB (blocks below it come from the heap and are
reused) and M_TRIM_THRESHOLD to 2 GiB (the heap's free top is not trimmed back): the process keeps its peak
resident set instead of refaulting it. Process-wide and idempotent; a no-op (returning False) where the C
library is not glibc. The environment variable POINTWORLD_KEEP_FREED_MEMORY=0 turns it off.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os

M_TRIM_THRESHOLD = -1  # glibc mallopt parameter numbers (malloc.h)
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_BYTES = 1 << 30
"""Blocks below this are served from (and freed back into) the heap."""
TRIM_THRESHOLD_BYTES = (1 << 31) - 1
"""Free memory at the heap's top beyond this is returned to the kernel (int max: effectively never)."""


@functools.lru_cache(maxsize=1)
def keep_freed_memory() -> bool:
    """Tune glibc malloc as the module doc says, once per process; True where it took effect."""
    if os.environ.get("POINTWORLD_KEEP_FREED_MEMORY", "1") == "0":
        return False
    name = ctypes.util.find_library("c")
    if not name:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
        gnu_version = libc.gnu_get_libc_version  # glibc only: musl and others have no such function
    except (OSError, AttributeError):
        return False
    del gnu_version
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and bool(
        mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES)
    )
