"""Numeric precision of model passes: float32, or bfloat16 autocast where the hardware runs it fast.

bf16 on CPU pays only with native instructions: AMX (`amx_bf16`, Sapphire Rapids and later) or AVX-512
BF16 (`avx512_bf16`); without them oneDNN emulates bf16 and a pass gets slower and less exact. Both are
read from the `flags` line of /proc/cpuinfo. On CUDA, bf16 needs compute capability 8.0 (Ampere) or newer.

What runs in bf16 under autocast: the GEMMs (Linear layers, the sparse conv's per-offset GEMMs, attention).
What stays float32: the residual stream of every PTv3 block (each branch's output is added to a float32
stream), LayerNorm statistics (PyTorch computes them in float32 for bf16 inputs), the sparse conv's sums over
offsets, the input normalisation, the model's outputs (positions and log-variances are cast to float32 before
they leave the model) and therefore the loss.

    precision = resolve_precision("auto", device)      # "bf16" on an AMX CPU, "fp32" on an old one
    with autocast(precision, device):
        positions, log_variance = model(batch)
"""

from __future__ import annotations

import contextlib
import functools
from pathlib import Path

import torch

PRECISIONS: tuple[str, ...] = ("fp32", "bf16")
"""Explicit choices; 'auto' (resolve_precision) picks bf16 where supported, else fp32."""

CPU_BF16_FLAGS: tuple[str, ...] = ("amx_bf16", "avx512_bf16")
"""/proc/cpuinfo flags of native bf16 arithmetic, either one suffices."""


@functools.lru_cache(maxsize=1)
def cpu_flags(cpuinfo: str = "/proc/cpuinfo") -> frozenset[str]:
    """The CPU feature flags of the first processor in `cpuinfo` (empty where the file is absent)."""
    try:
        text = Path(cpuinfo).read_text()
    except OSError:
        return frozenset()
    for line in text.splitlines():
        if line.startswith("flags"):
            return frozenset(line.split(":", 1)[1].split())
    return frozenset()


def bf16_support(device: str | torch.device = "cpu", flags: frozenset[str] | None = None) -> tuple[bool, str]:
    """(whether `device` runs bf16 natively, a sentence saying why or why not).

    flags: CPU flags to judge (default: this machine's, from /proc/cpuinfo).
    """
    device = torch.device(device)
    if device.type == "cuda":
        major, minor = torch.cuda.get_device_capability(device)
        ok = major >= 8
        return ok, f"CUDA device of compute capability {major}.{minor} ({'>=' if ok else '<'} 8.0 needed for bf16)"
    if device.type != "cpu":
        return False, f"bf16 autocast is not set up for device type {device.type!r}"
    flags = cpu_flags() if flags is None else flags
    have = [f for f in CPU_BF16_FLAGS if f in flags]
    if have:
        return True, f"CPU has {' and '.join(have)}"
    return False, (
        f"this CPU has neither {' nor '.join(CPU_BF16_FLAGS)} (/proc/cpuinfo flags), so bf16 would be emulated: "
        "slower and less exact than fp32; use --precision fp32"
    )


def resolve_precision(precision: str, device: str | torch.device = "cpu") -> str:
    """'fp32', 'bf16' or 'auto' -> 'fp32' or 'bf16' for `device`.

    'auto' is bf16 where the device supports it natively, else fp32. An explicit 'bf16' on a device
    without native support raises ValueError naming what is missing.
    """
    if precision not in (*PRECISIONS, "auto"):
        raise ValueError(f"precision: expected one of {(*PRECISIONS, 'auto')}, got {precision!r}")
    if precision == "fp32":
        return "fp32"
    ok, why = bf16_support(device)
    if precision == "auto":
        return "bf16" if ok else "fp32"
    if not ok:
        raise ValueError(f"precision: bf16 requested but {why}")
    return "bf16"


def autocast(precision: str, device: str | torch.device = "cpu") -> contextlib.AbstractContextManager:
    """bf16 autocast on `device` for precision 'bf16', a no-op context for 'fp32'."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision: expected one of {PRECISIONS} (resolve 'auto' first), got {precision!r}")
    if precision == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(device_type=torch.device(device).type, dtype=torch.bfloat16)
