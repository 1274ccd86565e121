"""Lossless compact storage of shard members: the exact `.npy` bytes back, in about a third of the space.

A compact record stores member `<field>.npy` as `<field>.npy.z`, whose payload decodes to the very bytes
the plain member would hold (so the record schema in data.shards is unchanged and every reader decodes
it the same way). Payload layout:

    b"PWC1" | method (1 byte) | method body

- method 0 (any member): zlib of the member's bytes.
- method 1 (float32 arrays of >= 2 dimensions, little-endian, C order: the scene flows (T, Nc, 3)):
  uint32 (len of the .npy header) | the .npy header bytes verbatim | zlib of the data after
  1. an XOR of each frame's bit patterns with the previous frame's (frame 0 kept): a point that did not
     move gives exactly 0, one that moved a little keeps its sign, exponent and high mantissa bits, so the
     XOR is mostly zero bits; XOR is its own inverse, so nothing is rounded;
  2. a byte shuffle (all first bytes, then all second bytes, ...): zero bytes line up into long runs.
  In simulation ~98 % of scene points are static over a clip, so flows shrink by ~10x (benchmarks/
  flow_codec.py measures size and decode speed).

`compact_fields` / `expand_fields` map a whole record; `expand_fields` passes plain members through, so
readers accept old (plain) and new (compact) records alike.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

from pointworld.data.npy import npy_header

MAGIC = b"PWC1"
SUFFIX = ".z"  # member name suffix of a compact member: '<field>.npy.z'
METHOD_ZLIB = 0
METHOD_XOR_SHUFFLE = 1
ZLIB_LEVEL = 6  # zlib's default: level 9 saves ~1 % more here at ~3x the encode time
MIN_COMPACT_BYTES = 256  # smaller members stay plain: the payload header would eat the gain


def _xor_shuffle_ok(shape: tuple[int, ...], fortran: bool, dtype: np.dtype) -> bool:
    return dtype == np.dtype("<f4") and not fortran and len(shape) >= 2 and shape[0] >= 1


def encode_member(data: bytes) -> bytes:
    """Compact payload of one member's bytes (method 1 for 2D+ little-endian float32 .npy, else method 0)."""
    try:
        header_len, shape, fortran, dtype = npy_header(data)
    except ValueError:
        header_len = -1
    if header_len > 0 and _xor_shuffle_ok(shape, fortran, dtype):
        bits = np.frombuffer(data, dtype="<u4", offset=header_len).reshape(shape[0], -1)  # (T, rest)
        delta = bits.copy()
        delta[1:] ^= bits[:-1]  # frame t XOR frame t-1
        shuffled = delta.view(np.uint8).reshape(-1, 4).T.tobytes()  # (4, T * rest) byte planes
        return (MAGIC + bytes([METHOD_XOR_SHUFFLE]) + struct.pack("<I", header_len) + data[:header_len]
                + zlib.compress(shuffled, ZLIB_LEVEL))  # fmt: skip
    return MAGIC + bytes([METHOD_ZLIB]) + zlib.compress(data, ZLIB_LEVEL)


def decode_member(payload: bytes, name: str = "member") -> bytes:
    """The exact member bytes of a compact payload; ValueError naming `name` when it is not one."""
    if payload[:4] != MAGIC or len(payload) < 5:
        raise ValueError(f"{name}: not a compact member (expected magic {MAGIC!r})")
    method = payload[4]
    try:
        if method == METHOD_ZLIB:
            return zlib.decompress(payload[5:])
        if method == METHOD_XOR_SHUFFLE:
            (header_len,) = struct.unpack_from("<I", payload, 5)
            header = payload[9 : 9 + header_len]
            _, shape, fortran, dtype = npy_header(header)
            if not _xor_shuffle_ok(shape, fortran, dtype):
                raise ValueError("the stored header is not a 2D+ little-endian float32 array")
            planes = np.frombuffer(zlib.decompress(payload[9 + header_len :]), dtype=np.uint8)
            count = int(np.prod(shape))
            if planes.size != 4 * count:
                raise ValueError(f"holds {planes.size} data bytes, its header needs {4 * count}")
            delta = np.ascontiguousarray(planes.reshape(4, count).T).view("<u4").reshape(shape[0], -1)
            for t in range(1, delta.shape[0]):  # undo the frame-to-frame XOR in place (10x faster than accumulate)
                np.bitwise_xor(delta[t], delta[t - 1], out=delta[t])
            return header + delta.tobytes()
    except (zlib.error, struct.error) as exc:
        raise ValueError(f"{name}: damaged compact member ({exc})") from None
    raise ValueError(f"{name}: unknown compact method {method}")


def compact_fields(fields: dict[str, bytes]) -> dict[str, bytes]:
    """A record's members with every `.npy` of at least MIN_COMPACT_BYTES stored as `.npy.z`."""
    out = {}
    for name, data in fields.items():
        if name.endswith(".npy") and len(data) >= MIN_COMPACT_BYTES:
            out[name + SUFFIX] = encode_member(data)
        else:
            out[name] = data
    return out


def expand_fields(fields: dict[str, bytes]) -> dict[str, bytes]:
    """The plain members of a record (compact `.npy.z` members decoded; plain ones passed through)."""
    if not any(name.endswith(".npy" + SUFFIX) for name in fields):
        return fields
    out = {}
    for name, data in fields.items():
        if name.endswith(".npy" + SUFFIX):
            plain = name[: -len(SUFFIX)]
            if plain in fields:
                raise ValueError(f"{plain}: stored both plain and compact")
            out[plain] = decode_member(data, name)
        else:
            out[name] = data
    return out
