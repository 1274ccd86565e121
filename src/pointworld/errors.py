"""The one error type for damaged files, and a guard that turns decode failures into it.

Every reader of a file that came from outside the process (checkpoints, shards, manifests, task
files, episodes) raises `CorruptFileError` when the bytes cannot be what the file claims to be:
truncated, flipped, swapped for another file, or of the wrong type. It subclasses ValueError, so
callers that treat bad input as a ValueError keep working; the CLI reports it as one line naming
the file (exit status 1) and shows the traceback only under `pointworld --debug`.

This module imports nothing of ours, so any layer may use it.
"""

from __future__ import annotations

import contextlib
import json
import os
import struct
import tarfile
import zipfile
import zlib
from collections.abc import Iterator


class CorruptFileError(ValueError):
    """A file exists but its content is damaged or is not the kind of file expected.

    path: the file; problem: what is wrong with it, in words a user can act on.
    """

    def __init__(self, path: str | os.PathLike, problem: str) -> None:
        self.path = os.fspath(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


# Failures only bad bytes cause, and failures of content of the wrong shape (a missing member, tensor or
# key; JSON of the wrong type; numpy reshape / dtype errors), which inside a reader also mean a bad file.
_BAD_BYTES = (json.JSONDecodeError, UnicodeDecodeError, tarfile.TarError, zipfile.BadZipFile, zlib.error)
_BAD_CONTENT = (struct.error, EOFError, KeyError, IndexError, TypeError, AttributeError, ValueError)


def undecodable_errors() -> tuple[type[BaseException], ...]:
    """The decode failures only bad bytes cause (with safetensors' own error type): what the CLI reports as a
    damaged file even when a reader forgot to wrap them. KeyError / TypeError are left out: also bugs."""
    try:
        from safetensors import SafetensorError
    except ImportError:
        return _BAD_BYTES
    return (*_BAD_BYTES, SafetensorError)


@contextlib.contextmanager
def reading(path: str | os.PathLike, what: str, hint: str = "") -> Iterator[None]:
    """Within the block, a decode failure becomes CorruptFileError(path, "not a valid <what> (<detail>)"),
    followed by "; <hint>" when a hint (what the user can do about it) is given.

    A CorruptFileError raised inside passes through unchanged (it already names its file), and so do
    FileNotFoundError (absent is not corrupt) and errors that are not about decoding.
    """
    try:
        yield
    except (CorruptFileError, FileNotFoundError):
        raise
    except (*undecodable_errors(), *_BAD_CONTENT) as exc:
        detail = str(exc).strip() or type(exc).__name__
        if isinstance(exc, KeyError):
            detail = f"missing {detail}"
        if "allow_pickle" in detail:  # numpy's way of saying "not .npy": never suggest unpickling a damaged file
            detail = "not NumPy .npy/.npz data"
        problem = f"not a valid {what} ({_one_line(detail)})" + (f"; {hint}" if hint else "")
        raise CorruptFileError(path, problem) from exc


def _one_line(text: str, limit: int = 300) -> str:
    text = " ".join(text.split())
    return text if len(text) <= limit else text[: limit - 3] + "..."
