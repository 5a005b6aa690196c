"""Training-time weight schedules (pure; no torch).

The CRAFT curriculum weights the VIB's KL term by an exponentially decaying factor
(paper, "VIB Weight Schedule"):

    λ(t) = λ_init · exp(−t / T_decay)

so the bottleneck is tight early (the policy must lean on the force token) and relaxes later
(vision and language return).
"""

from __future__ import annotations

import math


def vib_weight(step: float, lambda_init: float, t_decay: float) -> float:
    """The KL weight λ at optimizer step ``step``.

    step: training step t, counted from 0 [steps].
    lambda_init: λ(0) (dimensionless, ≥ 0).
    t_decay: decay constant T_decay [steps], > 0; λ(T_decay) = λ_init / e.
    """
    if t_decay <= 0:
        raise ValueError(f"t_decay must be > 0, got {t_decay}")
    if lambda_init < 0:
        raise ValueError(f"lambda_init must be >= 0, got {lambda_init}")
    return lambda_init * math.exp(-step / t_decay)


def warmup_lr(step: float, lr: float, warmup_steps: int) -> float:
    """Learning rate with a linear warm-up from lr/warmup_steps to ``lr``, then constant."""
    if warmup_steps <= 0:
        return lr
    return lr * min(1.0, (step + 1) / warmup_steps)
