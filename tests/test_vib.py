"""The VIB's KL, its reparameterisation, and the λ(t) schedule: checked against identities."""

from __future__ import annotations

import math
from itertools import pairwise

import pytest
import torch
from torch.distributions import Normal, kl_divergence

from stages.common.schedules import vib_weight, warmup_lr
from stages.policy.vib import VIB, NoBottleneck, gaussian_kl


def _mu_logvar(seed: int = 0, b: int = 5, d: int = 7) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    mu = torch.randn(b, d, generator=g, dtype=torch.float64) * 2
    logvar = torch.randn(b, d, generator=g, dtype=torch.float64) * 1.5
    return mu, logvar


def _reference_kl(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    q = Normal(mu, (0.5 * logvar).exp())
    prior = Normal(torch.zeros_like(mu), torch.ones_like(mu))
    return kl_divergence(q, prior).sum(dim=-1)


def test_kl_matches_torch_distributions() -> None:
    mu, logvar = _mu_logvar()
    torch.testing.assert_close(
        gaussian_kl(mu, logvar), _reference_kl(mu, logvar), rtol=1e-12, atol=1e-12
    )


def test_kl_is_zero_exactly_at_the_prior_and_positive_elsewhere() -> None:
    zeros = torch.zeros(3, 4)
    assert torch.equal(gaussian_kl(zeros, zeros), torch.zeros(3))
    mu, logvar = _mu_logvar(seed=1)
    assert (gaussian_kl(mu, logvar) > 0).all()


def test_kl_gradient_matches_autograd_of_the_distributions_version() -> None:
    mu, logvar = _mu_logvar(seed=2)
    grads = []
    for fn in (gaussian_kl, _reference_kl):
        m, lv = mu.clone().requires_grad_(), logvar.clone().requires_grad_()
        fn(m, lv).mean().backward()
        grads.append((m.grad, lv.grad))
    (gm, glv), (rm, rlv) = grads
    torch.testing.assert_close(gm, rm, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(glv, rlv, rtol=1e-10, atol=1e-12)
    # and the closed form: dKL/dμ = μ / B, dKL/dlogσ² = (σ² − 1) / (2B)
    b = mu.shape[0]
    torch.testing.assert_close(gm, mu / b)
    torch.testing.assert_close(glv, (logvar.exp() - 1) / (2 * b))


def test_vib_reparameterises_in_training_and_returns_mu_at_inference() -> None:
    torch.manual_seed(0)
    vib = VIB(6, 4)
    f = torch.randn(3, 6)
    mu, logvar = vib.mu(f), vib.logvar(f).clamp(-10, 10)
    z, kl = vib(f, torch.Generator().manual_seed(7))
    eps = torch.randn(mu.shape, generator=torch.Generator().manual_seed(7))
    torch.testing.assert_close(z, mu + (0.5 * logvar).exp() * eps)
    torch.testing.assert_close(kl, gaussian_kl(mu, logvar))
    vib.eval()
    z_eval, _ = vib(f)
    torch.testing.assert_close(z_eval, mu)


def test_no_bottleneck_has_zero_kl() -> None:
    z, kl = NoBottleneck(6, 4)(torch.randn(3, 6))
    assert z.shape == (3, 4) and torch.equal(kl, torch.zeros(3))


def test_lambda_schedule() -> None:
    assert vib_weight(0, 0.3, 100) == 0.3
    assert vib_weight(100, 0.3, 100) == pytest.approx(0.3 / math.e, rel=1e-12)
    assert vib_weight(250, 2.0, 50) == pytest.approx(2.0 * math.exp(-5), rel=1e-12)
    values = [vib_weight(t, 1.0, 40) for t in range(0, 400, 10)]
    assert all(a > b for a, b in pairwise(values))
    assert vib_weight(10, 0.0, 40) == 0.0
    with pytest.raises(ValueError, match="t_decay"):
        vib_weight(0, 1.0, 0)
    with pytest.raises(ValueError, match="lambda_init"):
        vib_weight(0, -1.0, 10)


def test_warmup_lr() -> None:
    assert warmup_lr(0, 1e-3, 10) == pytest.approx(1e-4)
    assert warmup_lr(9, 1e-3, 10) == warmup_lr(500, 1e-3, 10) == 1e-3
    assert warmup_lr(0, 1e-3, 0) == 1e-3
