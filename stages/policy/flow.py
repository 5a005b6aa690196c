"""The π0-style action head: a small transformer "action expert" trained by flow matching.

Conditional flow matching on the straight path from noise to data (Lipman et al. 2023; π0):

    x_t = (1 − t) · ε + t · A,   ε ~ N(0, I),  t ~ U(0, 1)
    target velocity  u = A − ε,  loss = ‖v_θ(x_t, t | c) − u‖²  (masked over padded steps)

Sampling integrates dx/dt = v_θ(x, t | c) from t = 0 (noise) to t = 1 (actions) with a fixed
number of Euler steps (10 by default, as π0). A is a normalised action chunk (B, H, A_dim).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from stages.policy.encoders import mlp


def time_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding of flow time t in [0, 1]: (B,) -> (B, dim)."""
    half = dim // 2
    freqs = torch.exp(
        -math.log(1000.0) * torch.arange(half, dtype=t.dtype, device=t.device) / half
    )  # (half,)
    angles = 1000.0 * t[:, None] * freqs[None]  # (B, half)
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


class ActionExpert(nn.Module):
    """v_θ(x_t, t | cond): noisy chunk (B, H, A) + context tokens (B, N, d) -> velocity (B, H, A).

    The sequence is [context tokens, time token, H action tokens] through a pre-norm
    transformer encoder; the action tokens' outputs are read back as the velocity.
    """

    def __init__(
        self, action_dim: int, horizon: int, d_model: int = 128, heads: int = 4, layers: int = 2
    ):
        super().__init__()
        self.d_model, self.horizon = d_model, horizon
        self.action_in = nn.Linear(action_dim, d_model)
        self.pos = nn.Parameter(torch.randn(1, horizon, d_model) * 0.02)
        self.time_mlp = mlp(d_model, d_model, d_model)
        layer = nn.TransformerEncoderLayer(
            d_model,
            heads,
            dim_feedforward=4 * d_model,
            dropout=0.0,
            activation="gelu",
            batch_first=True,
            norm_first=True,
        )
        self.blocks = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d_model)
        self.action_out = nn.Linear(d_model, action_dim)

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        h = self.horizon
        time_tok = self.time_mlp(time_embedding(t, self.d_model))[:, None]  # (B, 1, d)
        act_tok = self.action_in(x_t) + self.pos[:, :h] + time_tok  # (B, H, d)
        seq = torch.cat([context, time_tok, act_tok], dim=1)  # (B, N + 1 + H, d)
        out = self.norm(self.blocks(seq)[:, -h:])  # (B, H, d)
        return self.action_out(out)  # (B, H, A)


def flow_matching_loss(
    expert: ActionExpert,
    context: torch.Tensor,
    actions: torch.Tensor,
    mask: torch.Tensor,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Mean squared velocity error over the valid steps of each chunk.

    context: (B, N, d); actions: (B, H, A) normalised; mask: (B, H) bool, False on padding.
    """
    draws = draw_flow_noise(actions.shape, generator, actions.dtype)
    err = flow_matching_error(expert, context, actions, draws["noise"], draws["t"])  # (B, H)
    m = mask.to(err.dtype)
    return (err * m).sum() / m.sum().clamp_min(1.0)


def draw_flow_noise(
    shape: tuple[int, ...] | torch.Size,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float32,
) -> dict[str, torch.Tensor]:
    """The random draws of one flow-matching loss, on the CPU: ε (B, H, A), then t (B,)."""
    noise = torch.randn(tuple(shape), generator=generator, dtype=dtype)  # (B, H, A)
    t = torch.rand(shape[0], generator=generator, dtype=dtype)  # (B,)
    return {"noise": noise, "t": t}


def flow_matching_error(
    expert: nn.Module,
    context: torch.Tensor,
    actions: torch.Tensor,
    noise: torch.Tensor,
    t: torch.Tensor,
) -> torch.Tensor:
    """Per-step squared velocity error (B, H), averaged over action dims; no masking."""
    tt = t[:, None, None]
    x_t = (1.0 - tt) * noise + tt * actions  # (B, H, A)
    v = expert(x_t, t, context)  # (B, H, A)
    return (v - (actions - noise)).square().mean(dim=-1)  # (B, H)


@torch.no_grad()
def euler_sample(
    expert: ActionExpert,
    context: torch.Tensor,
    action_dim: int,
    steps: int = 10,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Integrate the learned flow from noise (t=0) to actions (t=1): -> (B, H, A)."""
    b = context.shape[0]
    x = torch.randn((b, expert.horizon, action_dim), generator=generator, dtype=context.dtype)
    x = x.to(context.device)  # drawn on the CPU: the same noise on every device
    dt = 1.0 / steps
    for k in range(steps):
        t = torch.full((b,), k * dt, dtype=context.dtype, device=context.device)
        x = x + dt * expert(x, t, context)
    return x
