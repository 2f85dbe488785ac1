"""The optimiser and its learning-rate schedule: fused AdamW, linear warmup, then cosine decay."""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch
from torch import Tensor


def adamw(parameters: Iterable[Tensor], lr: float, weight_decay: float, fused: bool = True) -> torch.optim.AdamW:
    """AdamW over the trainable ``parameters``, with torch's fused kernel unless ``fused`` is False.

    One fused call updates every tensor, where torch's default on a CPU loops over them in Python: on the CPU
    default (108 tensors for the vanilla planner, 189 with the world model) the optimiser step went from 7.6
    and 17.2 ms to 3.9 and 5.7 ms (bench/RESULTS.md). The update is AdamW's, to rounding. Under Lightning's
    mixed precision, gradient clipping refuses a fused optimiser (it would unscale gradients itself), so
    training passes ``fused=False`` there and gets torch's default (multi-tensor on a GPU).
    """
    return torch.optim.AdamW([p for p in parameters if p.requires_grad], lr=lr, weight_decay=weight_decay,
                             fused=fused or None)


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
