"""Sharing a view without Python: a recording of its scene as one self-contained HTML page or a .viser file.

viser 1.1.1 ships its whole web client as a single `index.html`; `StateSerializer.as_html` embeds the
recorded scene (base64, zstd-compressed) into a copy of it, so the page opens from disk in any browser
with WebGL, offline. A `.viser` file is the bare recording, for viser's player
(`?playbackPath=...` on a served client build). Recording a timeline plays its steps at `dt`.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from pathlib import Path

import viser

from pointworld.atomic import atomic_write_bytes, atomic_write_text

EXPORT_SUFFIXES = (".html", ".viser")


def check_export_path(path: str | os.PathLike) -> Path:
    """The path, if it ends in .html or .viser (ValueError naming --export otherwise)."""
    path = Path(path)
    if path.suffix.lower() not in EXPORT_SUFFIXES:
        raise ValueError(f"--export: expected a file name ending in {' or '.join(EXPORT_SUFFIXES)}, got {path}")
    return path


def record(server: viser.ViserServer, steps: Iterable[int] = (), set_step: Callable[[int], None] | None = None,
           dt: float = 0.1):  # fmt: skip
    """A serializer holding the current scene and, when given, the scene at each step `dt` seconds apart."""
    serializer = server.get_scene_serializer()
    steps = list(steps)
    if steps and set_step is None:
        raise ValueError("record: steps given without a set_step function")
    for step in steps:
        set_step(step)
        server.flush()
        serializer.insert_sleep(dt)
    return serializer


def export_view(server: viser.ViserServer, path: str | os.PathLike, steps: Iterable[int] = (),
                set_step: Callable[[int], None] | None = None, dt: float = 0.1) -> Path:  # fmt: skip
    """Write the view to `path` (.html: a page that opens offline; .viser: the raw recording), atomically."""
    path = check_export_path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    serializer = record(server, steps, set_step, dt)
    if path.suffix.lower() == ".html":
        atomic_write_text(path, serializer.as_html())
    else:
        atomic_write_bytes(path, serializer.serialize())
    return path


def read_recording(path: str | os.PathLike) -> dict:
    """The content of a .viser recording (or of the scene embedded in an exported .html page):
    {'duration': seconds, 'viser_version', 'messages': [(time, message dict), ...]} with binary arrays left as
    placeholders. For checking an export without a browser."""
    import base64
    import re

    import msgspec.msgpack
    import zstandard

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"recording: no such file {path}")
    data = path.read_bytes()
    if path.suffix.lower() == ".html":
        found = re.search(rb'__VISER_EMBED_DATA__="([A-Za-z0-9+/=]*)"', data)
        if found is None:
            raise ValueError(f"recording: {path} holds no embedded viser scene")
        data = base64.b64decode(found.group(1))
    try:
        inner_size = int.from_bytes(data[:8], "little")
        inner = zstandard.ZstdDecompressor().decompress(data[8:], max_output_size=inner_size)
        length = int.from_bytes(inner[:8], "little")
        payload = msgspec.msgpack.decode(inner[8 : 8 + length])
    except (zstandard.ZstdError, msgspec.DecodeError, ValueError) as exc:
        raise ValueError(f"recording: {path} is not a viser recording ({exc})") from None
    return {"duration": payload["durationSeconds"], "viser_version": payload["viserVersion"],
            "messages": [tuple(m) for m in payload["messages"]]}  # fmt: skip
