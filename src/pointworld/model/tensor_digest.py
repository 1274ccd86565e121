"""A digest of a checkpoint's tensors and metadata, stored in the checkpoint and checked when it is loaded.

safetensors checks the header's structure and the file length, not the tensor bytes nor the values in its
metadata strings: a flipped byte inside a weight, or inside a number of the stored config, loads silently
and changes every prediction. Checkpoints therefore carry `tensor_digest(tensors, text)`, where `text` is
their metadata without the digest itself (`metadata_text` for safetensors metadata, `payload_text` for the
training checkpoint's JSON payload), and loaders compare it with what they loaded.
CRC-32 (~4 GB/s) finds accidental damage (bad disks, torn copies), not deliberate tampering.
"""

from __future__ import annotations

import json
import zlib
from typing import Any

import torch

DIGEST_KEY = "tensor_digest"
"""The safetensors metadata key (inference format) or payload field (training format) holding the digest."""


def tensor_digest(tensors: dict[str, torch.Tensor], text: str = "") -> str:
    """'crc32:<8 hex>' over every tensor's name, dtype, shape and bytes (sorted by name), then `text`."""
    crc = 0
    for name in sorted(tensors):
        t = tensors[name].detach().to("cpu").contiguous()
        crc = zlib.crc32(f"{name}\0{t.dtype}\0{tuple(t.shape)}\0".encode(), crc)
        if t.numel():
            crc = zlib.crc32(t.reshape(-1).view(torch.uint8).numpy(), crc)
    crc = zlib.crc32(text.encode("utf-8"), crc)
    return f"crc32:{crc:08x}"


def metadata_text(metadata: dict[str, str]) -> str:
    """The digested text of safetensors metadata: every entry but the digest, sorted by key."""
    return json.dumps(sorted((k, v) for k, v in metadata.items() if k != DIGEST_KEY))


def payload_text(payload: dict[str, Any]) -> str:
    """The digested text of a JSON payload: the payload without its digest field, in its own key order
    (json.dumps of what json.loads gave back is the text that was written)."""
    return json.dumps({k: v for k, v in payload.items() if k != DIGEST_KEY})


def digest_problem(tensors: dict[str, torch.Tensor], expected: str | None, text: str = "") -> str | None:
    """None when tensors and text match `expected` (or no digest was stored); else what is wrong, in words."""
    if expected is None:
        return None
    got = tensor_digest(tensors, text)
    if got == expected:
        return None
    return f"checksum mismatch ({got}, stored {expected}): its weights or metadata are damaged"


def save_deterministic(tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> bytes:
    """safetensors bytes of `tensors` whose header lists the metadata keys sorted.

    safetensors keeps metadata in a hash map, so with two or more keys the header order (and the file's
    bytes) changes from call to call; re-emitting the header with sorted keys makes the same tensors and
    metadata give the same bytes (the format: 8-byte little-endian header length, JSON header padded with
    spaces to a multiple of 8, then the tensor data, whose offsets are relative to its start).
    """
    from safetensors.torch import save

    raw = save(tensors, metadata=metadata)
    n = int.from_bytes(raw[:8], "little")
    header = json.loads(raw[8 : 8 + n])
    meta = header.pop("__metadata__", None)
    ordered = ({"__metadata__": dict(sorted(meta.items()))} if meta else {}) | header
    text = json.dumps(ordered, separators=(",", ":"), ensure_ascii=False).encode("utf-8")
    text += b" " * (-len(text) % 8)
    return len(text).to_bytes(8, "little") + text + raw[8 + n :]
