"""Ways to damage a file, and a snapshot of a folder to prove a failing command changed nothing."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path


def truncate(path: Path, keep: float = 0.5) -> None:
    """Cut `path` to `keep` of its size (a torn copy or a full disk)."""
    size = path.stat().st_size
    with open(path, "r+b") as f:
        f.truncate(int(size * keep))


def flip_byte(path: Path, offset: int) -> None:
    """Invert every bit of the byte at `offset` (negative: from the end), as a bad sector would."""
    with open(path, "r+b") as f:
        f.seek(offset, os.SEEK_SET if offset >= 0 else os.SEEK_END)
        pos = f.tell()
        byte = f.read(1)
        f.seek(pos)
        f.write(bytes([byte[0] ^ 0xFF]))


def swap(a: Path, b: Path) -> None:
    """Exchange the contents of two files (a copy script that mixed up names)."""
    tmp = a.with_name(a.name + ".swap")
    os.replace(a, tmp)
    os.replace(b, a)
    os.replace(tmp, b)


def random_bytes(path: Path, seed: int = 0, size: int | None = None) -> None:
    """Replace `path` with random bytes (by default of the same size)."""
    import numpy as np

    n = path.stat().st_size if size is None else size
    path.write_bytes(np.random.default_rng(seed).integers(0, 256, n, dtype=np.uint8).tobytes())


def wrong_type(path: Path, kind: str) -> None:
    """Replace `path` with a well-formed file of another kind: 'json' (a JSON list), 'text', 'empty'."""
    content = {"json": json.dumps([1, 2, 3]).encode(), "text": b"hello, I am not what you think\n",
               "empty": b""}[kind]
    path.write_bytes(content)


def snapshot(folder: Path) -> dict[str, str]:
    """{relative path: sha256} of every file under `folder` (names and contents)."""
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            out[str(p.relative_to(folder))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def assert_one_line_error(err: str, command: str, path: Path | str, *words: str) -> str:
    """`err` is the CLI's single error line for a corrupt file: it names the command, the file (by full
    path) and holds `words`; no traceback. Returns the line."""
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert len(lines) == 1, err
    line = lines[0]
    assert line.startswith(f"pointworld {command}: error: corrupt file: "), line
    assert str(path) in line, (str(path), line)
    for w in words:
        assert w in line, (w, line)
    assert "Traceback" not in err
    return line


def checkpoint_state(path: Path) -> tuple[str, dict]:
    """(digest of every tensor, byte for byte; the JSON payload without wall-clock time and digest) of a
    training checkpoint: what must be equal between a resumed and an uninterrupted run."""
    from safetensors.torch import load_file

    from pointworld.model.checkpoints import read_training_meta as read_meta
    from pointworld.model.tensor_digest import DIGEST_KEY, tensor_digest

    payload = {k: v for k, v in read_meta(path).items() if k not in ("elapsed_s", DIGEST_KEY)}
    return tensor_digest(load_file(str(path))), payload
