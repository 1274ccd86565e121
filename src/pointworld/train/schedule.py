"""Learning-rate schedule: linear warm-up, then cosine decay to a floor. A pure function of the step."""

from __future__ import annotations

import math


def learning_rate(step: int, peak: float, total_steps: int, warmup_steps: int, min_ratio: float) -> float:
    """Learning rate for optimiser step `step` (0-based).

    Warm-up rises linearly to `peak` over `warmup_steps` (step 0 gets peak / warmup_steps, never 0, so
    the first update is not wasted); then cosine from `peak` to `peak * min_ratio` at `total_steps - 1`.
    Being a function of the step alone, the schedule needs no state of its own to resume exactly.
    """
    if total_steps <= 0:
        raise ValueError(f"total_steps: must be positive, got {total_steps}")
    if step < warmup_steps:
        return peak * (step + 1) / warmup_steps
    span = max(1, total_steps - 1 - warmup_steps)
    progress = min(1.0, (step - warmup_steps) / span)
    return peak * (min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress)))
