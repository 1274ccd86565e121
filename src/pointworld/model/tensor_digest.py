"""A digest of a set of named tensors, stored in a checkpoint's metadata and checked when it is loaded.

safetensors checks the header and the file length, not the tensor bytes: a flipped byte inside a
weight loads silently and changes every prediction. Checkpoints therefore carry
`tensor_digest(tensors)` in their metadata, and loaders compare it with the loaded tensors.
CRC-32 (~4 GB/s) finds accidental damage (bad disks, torn copies), not deliberate tampering.
"""

from __future__ import annotations

import zlib

import torch

DIGEST_KEY = "tensor_digest"
"""The safetensors metadata key (inference format) or meta field (training format) holding the digest."""


def tensor_digest(tensors: dict[str, torch.Tensor]) -> str:
    """'crc32:<8 hex>' over every tensor's name, dtype, shape and bytes, in sorted name order."""
    crc = 0
    for name in sorted(tensors):
        t = tensors[name].detach().to("cpu").contiguous()
        crc = zlib.crc32(f"{name}\0{t.dtype}\0{tuple(t.shape)}\0".encode(), crc)
        if t.numel():
            crc = zlib.crc32(t.reshape(-1).view(torch.uint8).numpy(), crc)
    return f"crc32:{crc:08x}"


def digest_problem(tensors: dict[str, torch.Tensor], expected: str | None) -> str | None:
    """None when the tensors match `expected` (or no digest was stored); else what is wrong, in words."""
    if expected is None:
        return None
    got = tensor_digest(tensors)
    if got == expected:
        return None
    return f"tensor data checksum mismatch ({got}, stored {expected}): the weights are damaged"


def save_deterministic(tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> bytes:
    """safetensors bytes of `tensors` whose header lists the metadata keys sorted.

    safetensors keeps metadata in a hash map, so with two or more keys the header order (and the file's
    bytes) changes from call to call; re-emitting the header with sorted keys makes the same tensors and
    metadata give the same bytes (the format: 8-byte little-endian header length, JSON header padded with
    spaces to a multiple of 8, then the tensor data, whose offsets are relative to its start).
    """
    import json

    from safetensors.torch import save

    raw = save(tensors, metadata=metadata)
    n = int.from_bytes(raw[:8], "little")
    header = json.loads(raw[8 : 8 + n])
    meta = header.pop("__metadata__", None)
    ordered = ({"__metadata__": dict(sorted(meta.items()))} if meta else {}) | header
    text = json.dumps(ordered, separators=(",", ":"), ensure_ascii=False).encode("utf-8")
    text += b" " * (-len(text) % 8)
    return len(text).to_bytes(8, "little") + text + raw[8 + n :]
