"""The pure schedules beside λ(t): warm-up + cosine lr, FACTR's blur σ(t), DDPM ᾱ_k."""

from __future__ import annotations

import math
from itertools import pairwise

import pytest

from stages.common.schedules import (
    BLUR_SCHEDULES,
    blur_sigma,
    diffusion_alpha_bars,
    warmup_cosine_lr,
    warmup_lr,
)


def test_warmup_then_cosine_decay() -> None:
    lr, warm, total = 1e-3, 10, 110
    assert warmup_cosine_lr(0, lr, warm, total) == warmup_lr(0, lr, warm) == pytest.approx(1e-4)
    assert warmup_cosine_lr(warm, lr, warm, total) == pytest.approx(lr)
    assert warmup_cosine_lr(60, lr, warm, total, 0.0) == pytest.approx(lr * 0.5 * (1 + math.cos(
        math.pi * 50 / 99)))
    assert warmup_cosine_lr(total - 1, lr, warm, total, 0.1) == pytest.approx(0.1 * lr)
    decay = [warmup_cosine_lr(t, lr, warm, total, 0.1) for t in range(warm, total)]
    assert all(a > b for a, b in pairwise(decay))
    assert warmup_cosine_lr(0, lr, 0, 1) == lr  # a one-step run: no warm-up, no decay span
    with pytest.raises(ValueError, match="min_ratio"):
        warmup_cosine_lr(0, lr, 1, 10, 1.5)


@pytest.mark.parametrize("schedule", BLUR_SCHEDULES)
def test_blur_sigma_starts_at_sigma_init_and_never_rises(schedule: str) -> None:
    total = 101
    values = [blur_sigma(t, total, 5.0, schedule) for t in range(total)]
    assert values[0] == 5.0
    assert all(a >= b for a, b in pairwise(values))
    if schedule == "constant":
        assert set(values) == {5.0}
    else:
        assert values[-1] == 0.0 and values[50] < 5.0


def test_blur_sigma_shapes_and_hold() -> None:
    total = 101  # the decay spans steps 0..100: u = t / 100
    assert blur_sigma(50, total, 5.0, "linear") == pytest.approx(2.5)
    assert blur_sigma(50, total, 5.0, "cosine") == pytest.approx(2.5)
    assert blur_sigma(25, total, 4.0, "cosine") == pytest.approx(2.0 * (1 + math.cos(math.pi / 4)))
    ex = (math.exp(-2.5) - math.exp(-5)) / (1 - math.exp(-5))
    assert blur_sigma(50, total, 5.0, "exponential") == pytest.approx(5.0 * ex)
    assert blur_sigma(24, total, 4.0, "step") == 4.0 and blur_sigma(25, total, 4.0, "step") == 3.0
    # hold the first half at σ_init, then decay linearly over the second half
    assert blur_sigma(50, total, 5.0, "linear", hold=0.5) == 5.0
    assert blur_sigma(75, total, 5.0, "linear", hold=0.5) == pytest.approx(2.5)
    assert blur_sigma(100, total, 5.0, "linear", hold=1.0) == 5.0
    with pytest.raises(ValueError, match="schedule must be one of constant, linear"):
        blur_sigma(0, total, 5.0, "quadratic")
    with pytest.raises(ValueError, match="hold"):
        blur_sigma(0, total, 5.0, "linear", hold=2.0)


@pytest.mark.parametrize("schedule", ["cosine", "linear"])
def test_alpha_bars_fall_from_one_towards_zero(schedule: str) -> None:
    abar = diffusion_alpha_bars(100, schedule)
    assert len(abar) == 100 and 0.98 < abar[0] < 1.0 and abar[-1] < 0.01
    assert all(a > b for a, b in pairwise(abar))


def test_cosine_alpha_bar_follows_nichol_dhariwal() -> None:
    k, n = 49, 100
    f = [math.cos((t / n + 0.008) / 1.008 * math.pi / 2) ** 2 for t in (0, k + 1)]
    assert diffusion_alpha_bars(n, "cosine")[k] == pytest.approx(f[1] / f[0], rel=1e-9)
    with pytest.raises(ValueError, match="cosine, linear"):
        diffusion_alpha_bars(10, "sigmoid")
