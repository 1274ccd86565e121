"""The .npy reader of shard members: numpy's own answer, fast for numpy's own headers."""

from __future__ import annotations

import io

import numpy as np
import pytest

from pointworld.data.npy import _fast_header, load_npy, npy_header


def _npy(array: np.ndarray, **kw) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, array, allow_pickle=kw.pop("allow_pickle", False), **kw)
    return buf.getvalue()


ARRAYS = {
    "float32_3d": np.arange(11 * 7 * 3, dtype=np.float32).reshape(11, 7, 3),
    "float64_2d": np.linspace(0, 1, 12).reshape(3, 4),
    "uint16_image": np.arange(6 * 5, dtype=np.uint16).reshape(6, 5),
    "uint8_1d": np.arange(9, dtype=np.uint8),
    "int64": np.array([-3, 0, 7], dtype=np.int64),
    "bool": np.array([[True, False], [False, True]]),
    "big_endian": np.arange(4, dtype=">f4"),
    "scalar": np.array(2.5),
    "empty": np.zeros((0, 3), np.float32),
    "fortran": np.asfortranarray(np.arange(12, dtype=np.float32).reshape(3, 4)),
}


@pytest.mark.parametrize("name", sorted(ARRAYS))
def test_numpy_headers_take_the_fast_path_and_give_np_load(name):
    data = _npy(ARRAYS[name])
    assert _fast_header(data) is not None  # numpy's own layout: no ast parsing
    want, got = np.load(io.BytesIO(data), allow_pickle=False), load_npy(data)
    assert got.dtype == want.dtype and got.shape == want.shape and np.array_equal(got, want)
    assert got.flags.writeable and got.flags.f_contiguous == want.flags.f_contiguous
    got[...] = 0  # a copy: the member's bytes are untouched
    np.testing.assert_array_equal(np.load(io.BytesIO(data)), want)
    offset, shape, fortran, dtype = npy_header(data)
    assert (shape, dtype) == (want.shape, want.dtype) and data[offset:] == want.tobytes(order="F" if fortran else "C")


def test_other_headers_go_through_numpy():
    strings = np.array(["ab", "cde"])
    version2 = _npy(np.arange(5, dtype=np.float32), version=(2, 0))
    for data, want in ((_npy(strings), strings), (version2, np.arange(5, dtype=np.float32))):
        np.testing.assert_array_equal(load_npy(data), want)
    # a header in another writer's spacing: not the fast path, the same array
    data = _npy(np.arange(3, dtype="<f4"))
    start = 10
    length = int.from_bytes(data[8:10], "little")
    header = data[start : start + length].replace(b"'descr': ", b"'descr':  ").replace(b"  \n", b" \n", 1)
    odd = data[:8] + len(header).to_bytes(2, "little") + header + data[start + length :]
    assert _fast_header(odd) is None
    np.testing.assert_array_equal(load_npy(odd), np.arange(3, dtype="<f4"))


def test_bad_bytes_are_refused_as_numpy_refuses_them():
    data = _npy(np.arange(100, dtype=np.float32))
    with pytest.raises(ValueError):
        load_npy(data[:-8])  # truncated data
    with pytest.raises(ValueError):
        load_npy(b"not an npy file at all")
    with pytest.raises(ValueError):
        load_npy(_npy(np.array([{"a": 1}], dtype=object), allow_pickle=True))  # never unpickled
    with pytest.raises(ValueError):
        npy_header(b"garbage")
