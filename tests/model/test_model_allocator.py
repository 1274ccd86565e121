import resource
import subprocess
import sys

import pytest

# A forward-like chain of large temporaries (64 MiB each, above glibc's largest default mmap threshold),
# run once to warm up and then timed in minor page faults: 16384 pages per refaulted temporary.
_CHAIN = """
import resource, sys, torch
from pointworld.model.allocator import keep_freed_memory
took = keep_freed_memory() if sys.argv[1] == "1" else False
def chain():
    x = torch.ones(1 << 24)
    y = x * 2.0
    z = torch.nn.functional.gelu(y)
    return float(z[0])
chain()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(3):
    chain()
print(took, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


# glibc's own bookkeeping after the chain: how many bytes the heap (not mmap) holds. Independent of the kernel:
# page-fault counts also depend on whether the VM pages out cold memory (DAMON), which varies by machine.
_HEAP = _CHAIN + """
import ctypes
class MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                               "fsmblks", "uordblks", "fordblks", "keepcost")]
libc = ctypes.CDLL(None)
libc.mallinfo2.restype = MallInfo2
print(libc.mallinfo2().arena)
"""


def _run(code: str, keep: bool) -> list[str]:
    return subprocess.run([sys.executable, "-c", code, "1" if keep else "0"], capture_output=True, text=True,
                          check=True).stdout.split()  # fmt: skip


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc malloc tuning")
def test_freed_large_blocks_stay_in_the_heap_and_refault_less():
    took, kept_faults, kept_heap = _run(_HEAP, True)
    _, default_faults, default_heap = _run(_HEAP, False)
    assert took == "True"
    # defaults: the 64 MiB temporaries are mmapped and returned on free; tuned: they come from the heap and stay
    # there for the next op (measured: 87 MB of heap, Python and torch, against 490 MB)
    assert int(kept_heap) >= int(default_heap) + 2 * (64 << 20), (kept_heap, default_heap)
    assert int(default_faults) > 3 * 3 * 16384 * 0.9, default_faults  # each refaulted temporary is 16384 pages
    # fewer refaults (not zero: a VM that pages out cold memory, as this one's DAMON does, refaults some)
    assert int(kept_faults) < int(default_faults), (kept_faults, default_faults)


def test_keep_freed_memory_is_idempotent():
    from pointworld.model.allocator import keep_freed_memory

    first = keep_freed_memory()
    assert keep_freed_memory() == first
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss > 0
