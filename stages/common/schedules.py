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


def warmup_cosine_lr(
    step: float, lr: float, warmup_steps: int, total_steps: int, min_ratio: float = 0.0
) -> float:
    """Linear warm-up to ``lr`` over ``warmup_steps``, then cosine decay to ``min_ratio · lr``.

    step: optimizer step, from 0; total_steps: the run's length [steps]; the decay spans
    steps warmup_steps .. total_steps − 1, so the last step gets exactly ``min_ratio · lr``.
    """
    if not 0.0 <= min_ratio <= 1.0:
        raise ValueError(f"min_ratio must be in [0, 1], got {min_ratio}")
    if step < warmup_steps:
        return warmup_lr(step, lr, warmup_steps)
    span = total_steps - 1 - warmup_steps
    u = 0.0 if span <= 0 else min(1.0, (step - warmup_steps) / span)  # no span: the peak
    return lr * (min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * u)))


BLUR_SCHEDULES = ("constant", "linear", "cosine", "exponential", "step")


def blur_sigma(
    step: float,
    total_steps: int,
    sigma_init: float,
    schedule: str,
    hold: float = 0.0,
    step_levels: int = 4,
) -> float:
    """FACTR's vision curriculum: the Gaussian-blur σ [px] at optimizer step ``step``.

    σ stays at ``sigma_init`` for the first ``hold`` fraction of the run, then decays to 0 at
    the last step along ``schedule``, with u ∈ [0, 1] the progress of the decay:
      constant     σ_init (never decays)
      linear       σ_init · (1 − u)
      cosine       σ_init · ½ (1 + cos πu)
      exponential  σ_init · (e^{−5u} − e^{−5}) / (1 − e^{−5})   (fast early, exactly 0 at u = 1)
      step         σ_init · (1 − ⌊u · step_levels⌋ / step_levels)  (piecewise constant)
    (Liu et al., "FACTR: Force-Attending Curriculum Training", 2025.)
    """
    if schedule not in BLUR_SCHEDULES:
        raise ValueError(f"schedule must be one of {', '.join(BLUR_SCHEDULES)}; got {schedule!r}")
    if not 0.0 <= hold <= 1.0:
        raise ValueError(f"hold must be in [0, 1], got {hold}")
    if sigma_init < 0:
        raise ValueError(f"sigma_init must be >= 0, got {sigma_init}")
    start = hold * (total_steps - 1)
    span = (total_steps - 1) - start
    if schedule == "constant" or step <= start:
        return float(sigma_init)
    u = 1.0 if span <= 0 else min(1.0, (step - start) / span)
    if schedule == "linear":
        factor = 1.0 - u
    elif schedule == "cosine":
        factor = 0.5 * (1.0 + math.cos(math.pi * u))
    elif schedule == "exponential":
        factor = (math.exp(-5.0 * u) - math.exp(-5.0)) / (1.0 - math.exp(-5.0))
    else:  # step
        factor = 1.0 - math.floor(u * step_levels) / step_levels
    return sigma_init * max(0.0, factor)


BETA_SCHEDULES = ("cosine", "linear")
# what a DDPM denoiser predicts: x0 ("sample"), the noise ε, or v = √ᾱ·ε − √(1−ᾱ)·x0
DIFFUSION_PREDICTIONS = ("sample", "epsilon", "v")


def diffusion_alpha_bars(num_steps: int, schedule: str = "cosine") -> list[float]:
    """ᾱ_k = Π_{j≤k} (1 − β_j) for k = 0 .. num_steps − 1 of a DDPM noise schedule.

    cosine: Nichol & Dhariwal 2021, ᾱ(t) = cos²((t + s)/(1 + s) · π/2) with s = 0.008 and β
    capped at 0.999 (diffusers' "squaredcos_cap_v2", as RDT uses); linear: Ho et al. 2020,
    β from 1e-4 to 0.02 (scaled for ``num_steps`` ≠ 1000 as in improved DDPM).
    """
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    if schedule not in BETA_SCHEDULES:
        raise ValueError(f"schedule must be one of {', '.join(BETA_SCHEDULES)}; got {schedule!r}")
    if schedule == "cosine":

        def abar(t: float) -> float:
            return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

        betas = [
            min(1.0 - abar((k + 1) / num_steps) / abar(k / num_steps), 0.999)
            for k in range(num_steps)
        ]
    else:
        scale = 1000.0 / num_steps
        lo, hi = 1e-4 * scale, min(0.02 * scale, 0.999)
        betas = [lo + (hi - lo) * k / max(1, num_steps - 1) for k in range(num_steps)]
    out, prod = [], 1.0
    for b in betas:
        prod *= 1.0 - b
        out.append(prod)
    return out
