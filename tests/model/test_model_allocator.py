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


def _faults(keep: bool) -> tuple[bool, int]:
    out = subprocess.run([sys.executable, "-c", _CHAIN, "1" if keep else "0"], capture_output=True, text=True,
                         check=True).stdout.split()  # fmt: skip
    return out[0] == "True", int(out[1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc malloc tuning")
def test_freed_large_blocks_are_reused_without_page_faults():
    took, kept = _faults(True)
    _, default = _faults(False)
    assert took
    assert default > 3 * 3 * 16384 * 0.9, default  # glibc's default unmaps and refaults each temporary
    # the tuned heap hands the same pages back (here ~1/3 still refault: this VM's DAMON pages out cold memory)
    assert kept < default / 2, (kept, default)


def test_keep_freed_memory_is_idempotent():
    from pointworld.model.allocator import keep_freed_memory

    first = keep_freed_memory()
    assert keep_freed_memory() == first
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss > 0
