"""Printing command results: human-readable lines, or one JSON object on stdout with --json."""

from __future__ import annotations

import json
import math
import sys
from typing import Any

import numpy as np


def _plain(value: Any) -> Any:
    """Convert numpy scalars/arrays and non-finite floats into JSON-safe Python values."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, np.generic):
        return _plain(value.item())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def emit(result: dict[str, Any], as_json: bool) -> None:
    """Print `result` as one JSON object (as_json) or as indented `key: value` lines."""
    result = _plain(result)
    if as_json:
        json.dump(result, sys.stdout, sort_keys=False)
        sys.stdout.write("\n")
        return
    for line in _lines(result, 0):
        print(line)


def _lines(obj: Any, depth: int) -> list[str]:
    pad = "  " * depth
    out = []
    for key, value in obj.items():
        if isinstance(value, dict):
            out.append(f"{pad}{key}:")
            out.extend(_lines(value, depth + 1))
        elif isinstance(value, float):
            out.append(f"{pad}{key}: {value:.6g}")
        elif isinstance(value, list) and value and all(isinstance(v, float) for v in value):
            out.append(f"{pad}{key}: [" + ", ".join(f"{v:.4g}" for v in value) + "]")
        else:
            out.append(f"{pad}{key}: {value}")
    return out
