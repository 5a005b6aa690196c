"""The variational information bottleneck (Alemi et al. 2017) as CRAFT places it.

Applied to the fused vision-language features F only (never to proprioception). Two separate
linear layers predict μ and log σ² of the posterior p(F_c | F) = N(μ, σ²); the prior is N(0, I):

    KL = ½ Σ_i (−log σ_i² + μ_i² + σ_i² − 1)          (paper, eq. "VIB loss")
    F_c = μ + σ · ε,  ε ~ N(0, I)  while training;  F_c = μ  at inference.
"""

from __future__ import annotations

import math

import torch
from torch import nn


def gaussian_kl(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """KL(N(μ, σ²) ‖ N(0, I)) per sample, summed over the last dimension.

    mu, logvar: (B, D) mean and log-variance.  Returns (B,) [nats], in float32 (under a
    bfloat16 autocast too: a sum over D in bfloat16 keeps 3 digits).
    """
    wide = torch.promote_types(mu.dtype, torch.float32)  # bfloat16 -> float32; float64 stays
    mu, logvar = mu.to(wide), logvar.to(wide)
    return 0.5 * (-logvar + mu.square() + logvar.exp() - 1.0).sum(dim=-1)


class VIB(nn.Module):
    """F (B, in_dim) -> (F_c (B, out_dim), KL (B,)).

    logvar is clamped to [-10, 10] for numerical safety (σ in [6.7e-3, 148]); the clamp
    does not bind at initialisation.
    """

    def __init__(self, in_dim: int, out_dim: int):
        super().__init__()
        self.mu = nn.Linear(in_dim, out_dim)
        self.logvar = nn.Linear(in_dim, out_dim)

    @torch.no_grad()
    def open(self, sigma: float) -> None:
        """Start with the posterior's σ = ``sigma`` for every input (log σ² weights 0, bias
        2 ln σ): with a small σ the bottleneck passes F_c ≈ μ, the feature, from step 0."""
        self.logvar.weight.zero_()
        self.logvar.bias.fill_(2.0 * math.log(sigma))

    def forward(
        self,
        f: torch.Tensor,
        generator: torch.Generator | None = None,
        eps: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """eps: ε (B, D) drawn beforehand; None draws it (on the CPU) from ``generator``."""
        mu = self.mu(f)  # (B, D)
        logvar = self.logvar(f).clamp(-10.0, 10.0)  # (B, D)
        kl = gaussian_kl(mu, logvar)  # (B,)
        if not self.training:
            return mu, kl
        if eps is None:
            eps = torch.randn(mu.shape, generator=generator, dtype=mu.dtype).to(mu.device)
        return mu + (0.5 * logvar).exp() * eps, kl


class NoBottleneck(nn.Module):
    """The variants without VIB: a plain linear projection to the same width, KL = 0."""

    def __init__(self, in_dim: int, out_dim: int):
        super().__init__()
        self.proj = nn.Linear(in_dim, out_dim)

    def forward(
        self,
        f: torch.Tensor,
        generator: torch.Generator | None = None,
        eps: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return self.proj(f), f.new_zeros(f.shape[0])
