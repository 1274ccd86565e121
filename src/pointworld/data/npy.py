"""Reading .npy bytes (shard members) without numpy's general header parser.

numpy's `np.load` parses every header with `ast.literal_eval`: ~0.1 ms per member, and a simulated clip has about
40 members, so a training data worker spent ~10 % of a clip in header parsing. The headers numpy itself writes
have one fixed form, "{'descr': '<f4', 'fortran_order': False, 'shape': (11, 3400, 3), }" padded with spaces,
which a regular expression reads in microseconds. Anything else (another writer's layout, string or object
dtypes) goes through numpy's own reader, so the result is always what `np.load(..., allow_pickle=False)` gives.
"""

from __future__ import annotations

import io
import re

import numpy as np

MAGIC = b"\x93NUMPY"
_HEADER = re.compile(
    rb"\{'descr': '([<>|][biuf]\d+)', 'fortran_order': (True|False), 'shape': \(((?:\d+, ?)*\d*)\), \}"
)


def npy_header(data: bytes) -> tuple[int, tuple[int, ...], bool, np.dtype]:
    """(offset of the array data, shape, fortran_order, dtype) of .npy bytes; ValueError when they are not .npy."""
    fast = _fast_header(data)
    if fast is not None:
        return fast
    f = io.BytesIO(data)
    major, _ = np.lib.format.read_magic(f)
    if major == 1:
        shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
    elif major in (2, 3):
        shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
    else:
        raise ValueError(f"unsupported .npy version {major}")
    return f.tell(), shape, fortran, dtype


def load_npy(data: bytes) -> np.ndarray:
    """The array of .npy bytes, a writable copy, as `np.load(io.BytesIO(data), allow_pickle=False)` returns it."""
    fast = _fast_header(data)
    if fast is None:
        return np.load(io.BytesIO(data), allow_pickle=False)
    offset, shape, fortran, dtype = fast
    count = 1
    for size in shape:
        count *= size
    flat = np.frombuffer(data, dtype=dtype, count=count, offset=offset)  # ValueError when the data is short
    return flat.reshape(shape, order="F" if fortran else "C").copy(order="K")


def _fast_header(data: bytes) -> tuple[int, tuple[int, ...], bool, np.dtype] | None:
    """npy_header's answer for a header in numpy's own layout, else None."""
    if data[:6] != MAGIC or len(data) < 10:
        return None
    major = data[6]
    if major == 1:
        length, start = int.from_bytes(data[8:10], "little"), 10
    elif major in (2, 3) and len(data) >= 12:
        length, start = int.from_bytes(data[8:12], "little"), 12
    else:
        return None
    match = _HEADER.match(data, start, start + length)
    if match is None:
        return None
    shape = tuple(int(s) for s in match.group(3).split(b",") if s.strip())
    return start + length, shape, match.group(2) == b"True", np.dtype(match.group(1).decode())
