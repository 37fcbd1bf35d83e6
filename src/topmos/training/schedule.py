"""The pre-training learning-rate schedule (paper, appendix D)."""

from __future__ import annotations

import math


def warmup_cosine(
    step: int | float,
    total_steps: int,
    lr_start: float,
    lr_max: float,
    lr_min: float = 0.0,
    warmup_fraction: float = 0.02,
) -> float:
    """Learning rate at optimiser step ``step`` of ``total_steps`` (paper, appendix D).

    Linear from ``lr_start`` to ``lr_max`` over the first ``warmup_fraction`` of the steps, then a
    half cosine from ``lr_max`` down to ``lr_min`` at the last step.
    """
    total = max(int(total_steps), 1)
    warm = int(math.ceil(warmup_fraction * total))
    step = min(max(float(step), 0.0), float(total))
    if warm > 0 and step < warm:
        return lr_start + (lr_max - lr_start) * step / warm
    span = max(total - warm, 1)
    progress = min((step - warm) / span, 1.0)
    return lr_min + (lr_max - lr_min) * 0.5 * (1.0 + math.cos(math.pi * progress))
