"""Learning-rate schedule: linear warmup, then cosine decay (a pure function of the step)."""

from __future__ import annotations

import math


def warmup_cosine(step: int, warmup_steps: int, total_steps: int, min_ratio: float) -> float:
    """Multiplier of the base learning rate at optimiser step ``step`` (0-based).

    It rises linearly to 1 over the first ``warmup_steps`` steps ((step + 1) / warmup_steps, so the first
    step already moves), then follows half a cosine from 1 down to ``min_ratio`` at ``total_steps``, and
    stays there.

    Args:
        step: optimiser steps taken so far.
        warmup_steps: length of the warmup, >= 0.
        total_steps: planned optimiser steps of the whole run.
        min_ratio: final multiplier in [0, 1].
    Returns:
        The multiplier.
    """
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    progress = min(1.0, (step - warmup_steps) / max(1, total_steps - warmup_steps))
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))
