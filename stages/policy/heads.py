"""Action heads ("backbones"): what turns the context tokens into an action chunk.

Each head is a module with one contract, so the training loop never branches on the backbone:

    draw(b, generator)               -> dict of the loss's random draws, on the CPU, batch first
    error(context, actions, draws)   -> per-step task error (B, H), before masking
    sample(context, generator)       -> normalised action chunk (B, H, A)

context: (B, N, d) tokens [F_c, proprio]; actions: (B, H, A) normalised. The caller adds
"mask" (B, H) bool (False on end-of-demo padding) to the draws for heads that read the whole
chunk (act's CVAE). Drawing the noise on the CPU from the loop's generator makes a run the
same on any device and lets data-parallel ranks slice one global draw.

    flow       π0-style action expert, conditional flow matching, Euler sampling  (flow.py)
    diffusion  RDT-style diffusion transformer over the chunk, DDPM training (x0-prediction,
               as RDT), DDIM sampling (η = 0)
    act        ACT-style transformer: an encoder over the context tokens, H learned queries
               decoded against it, L1 loss; ACT's CVAE in training (a latent z from the
               chunk, one more memory token, + kl_weight · KL), z = 0 at inference
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import torch
from torch import nn

from stages.common.schedules import DIFFUSION_PREDICTIONS, diffusion_alpha_bars
from stages.policy import variants
from stages.policy.encoders import mlp
from stages.policy.flow import (
    ActionExpert,
    draw_flow_noise,
    euler_sample,
    flow_matching_error,
    time_embedding,
)


def _encoder_layer(d_model: int, heads: int) -> nn.TransformerEncoderLayer:
    return nn.TransformerEncoderLayer(
        d_model, heads, 4 * d_model, dropout=0.0, activation="gelu", batch_first=True,
        norm_first=True,
    )


def _decoder(d_model: int, heads: int, layers: int) -> nn.TransformerDecoder:
    layer = nn.TransformerDecoderLayer(
        d_model, heads, 4 * d_model, dropout=0.0, activation="gelu", batch_first=True,
        norm_first=True,
    )
    return nn.TransformerDecoder(layer, layers)


class FlowHead(ActionExpert):
    """π0: the action expert attends (self-attention over [context, time, actions]) to the
    context tokens; trained by flow matching, sampled in ``steps`` Euler steps."""

    def __init__(self, action_dim: int, horizon: int, d_model: int, heads: int, layers: int,
                 steps: int = 10):
        super().__init__(action_dim, horizon, d_model, heads, layers)
        self.action_dim, self.steps = action_dim, steps

    def draw(self, b: int, generator: torch.Generator | None) -> dict[str, torch.Tensor]:
        return draw_flow_noise((b, self.horizon, self.action_dim), generator)

    def error(self, context: torch.Tensor, actions: torch.Tensor, draws: dict) -> torch.Tensor:
        return flow_matching_error(self, context, actions, draws["noise"], draws["t"])

    @torch.no_grad()
    def sample(self, context: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        return euler_sample(self, context, self.action_dim, self.steps, generator)


class DiffusionTransformer(nn.Module):
    """RDT-style denoiser: x̂0(x_k, k | context).

    Tokens [timestep, H noisy actions] go through pre-norm blocks of self-attention,
    cross-attention to the context tokens and an MLP (RDT alternates its condition between
    image and language tokens; here both already sit in the context).
    """

    def __init__(self, action_dim: int, horizon: int, d_model: int, heads: int, layers: int):
        super().__init__()
        self.horizon, self.d_model = horizon, d_model
        self.action_in = nn.Linear(action_dim, d_model)
        self.pos = nn.Parameter(torch.randn(1, horizon + 1, d_model) * 0.02)
        self.time_mlp = mlp(d_model, d_model, d_model)
        self.blocks = _decoder(d_model, heads, layers)
        self.norm = nn.LayerNorm(d_model)
        self.action_out = nn.Linear(d_model, action_dim)

    def forward(self, x_k: torch.Tensor, t: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """x_k (B, H, A), t = k / K (B,), context (B, N, d) -> x̂0 (B, H, A)."""
        time_tok = self.time_mlp(time_embedding(t, self.d_model))[:, None]  # (B, 1, d)
        seq = torch.cat([time_tok, self.action_in(x_k)], dim=1) + self.pos  # (B, 1 + H, d)
        out = self.norm(self.blocks(seq, context)[:, 1:])  # (B, H, d)
        return self.action_out(out)


class DiffusionHead(nn.Module):
    """DDPM over the action chunk with ``train_steps`` noise levels; DDIM in ``sample_steps``.

    Training: k ~ U{0..K−1}, x_k = √ᾱ_k · A + √(1 − ᾱ_k) · ε, and the denoiser's output y is
    regressed on its ``prediction`` target: A ("sample", x0-prediction as RDT), ε ("epsilon",
    as DDPM and Diffusion Policy) or v = √ᾱ_k · ε − √(1 − ᾱ_k) · A ("v", Salimans & Ho 2022);
    the loss is ‖y − target‖². Each gives both estimates (:meth:`estimates`): from ε̂,
    x̂0 = (x − √(1 − ᾱ) ε̂) / √ᾱ; from v̂, x̂0 = √ᾱ x − √(1 − ᾱ) v̂ and ε̂ = √(1 − ᾱ) x + √ᾱ v̂.
    Sampling (DDIM, η = 0) on the evenly spaced sub-sequence K−1 = k_0 > ... > k_{S−1} = 0:
    ε̂ = (x − √ᾱ_k x̂0) / √(1 − ᾱ_k),  x ← √ᾱ_prev · x̂0 + √(1 − ᾱ_prev) · ε̂  (ᾱ_prev = 1 last).
    """

    alpha_bar: torch.Tensor  # ᾱ_k, (K,): a buffer

    def __init__(self, action_dim: int, horizon: int, d_model: int, heads: int, layers: int,
                 train_steps: int = 100, sample_steps: int = 10, schedule: str = "cosine",
                 prediction: str = "sample"):
        super().__init__()
        if prediction not in DIFFUSION_PREDICTIONS:
            raise ValueError(f"prediction must be one of {', '.join(DIFFUSION_PREDICTIONS)}; "
                             f"got {prediction!r}")
        self.action_dim, self.horizon, self.prediction = action_dim, horizon, prediction
        self.train_steps, self.sample_steps = train_steps, min(sample_steps, train_steps)
        self.denoiser = DiffusionTransformer(action_dim, horizon, d_model, heads, layers)
        abar = torch.tensor(diffusion_alpha_bars(train_steps, schedule), dtype=torch.float32)
        self.register_buffer("alpha_bar", abar, persistent=False)  # rebuilt from the config

    def draw(self, b: int, generator: torch.Generator | None) -> dict[str, torch.Tensor]:
        noise = torch.randn((b, self.horizon, self.action_dim), generator=generator)
        k = torch.randint(self.train_steps, (b,), generator=generator)
        return {"noise": noise, "k": k}

    def error(self, context: torch.Tensor, actions: torch.Tensor, draws: dict) -> torch.Tensor:
        k, noise = draws["k"], draws["noise"]
        abar = self.alpha_bar[k][:, None, None]  # (B, 1, 1)
        x_k = abar.sqrt() * actions + (1.0 - abar).sqrt() * noise
        y = self.denoiser(x_k, k.to(actions.dtype) / self.train_steps, context)
        if self.prediction == "sample":
            target = actions
        elif self.prediction == "epsilon":
            target = noise
        else:
            target = abar.sqrt() * noise - (1.0 - abar).sqrt() * actions
        return (y - target).square().mean(dim=-1)  # (B, H)

    def estimates(self, y: torch.Tensor, x: torch.Tensor, abar: torch.Tensor
                  ) -> tuple[torch.Tensor, torch.Tensor]:
        """The denoiser's output ``y`` at x_k = ``x`` (ᾱ_k = ``abar``) -> (x̂0, ε̂)."""
        a, s = abar.sqrt(), (1.0 - abar).sqrt()
        if self.prediction == "sample":
            return y, (x - a * y) / s.clamp_min(1e-6)
        if self.prediction == "epsilon":
            return (x - s * y) / a.clamp_min(1e-6), y
        return a * x - s * y, s * x + a * y

    @torch.no_grad()
    def sample(self, context: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        b, dev = context.shape[0], context.device
        x = torch.randn((b, self.horizon, self.action_dim), generator=generator).to(dev)
        ks = torch.linspace(self.train_steps - 1, 0, self.sample_steps).round().long().tolist()
        for i, k in enumerate(ks):
            abar = self.alpha_bar[k]
            t = torch.full((b,), k / self.train_steps, device=dev)
            x0, eps = self.estimates(self.denoiser(x, t, context), x, abar)
            abar_prev = self.alpha_bar[ks[i + 1]] if i + 1 < len(ks) else abar.new_tensor(1.0)
            x = abar_prev.sqrt() * x0 + (1.0 - abar_prev).sqrt() * eps
        return x


class ACTHead(nn.Module):
    """ACT (Zhao et al. 2023): the context tokens are encoded by a transformer encoder, H
    learned queries cross-attend to them in a decoder, one linear layer reads out the chunk.

    With ``kl_weight`` > 0 the head is ACT's conditional VAE. In training a second, small
    encoder reads [CLS, proprio token, H projected actions] (padded steps masked out) and gives
    μ, log σ² of a ``latent_dim`` style variable z = μ + σ·ε (ε drawn by :meth:`draw`); z is
    projected to one extra token the main encoder reads with the context, so the decoder
    attends to it too. Loss (per valid step) = L1 + kl_weight · KL(N(μ, σ²) ‖ N(0, I)), the KL
    summed over the latent dims. Outside training (and in :meth:`sample`) z = 0, the prior's
    mean, so the policy stays deterministic. The posterior sees the proprio token detached
    behind its own projection (ACT's posterior has its own state projection), so this
    training-only branch does not shape the token the decoder uses. ``kl_weight`` = 0: no CVAE
    (the deterministic L1 regression).
    """

    def __init__(self, action_dim: int, horizon: int, d_model: int, heads: int, layers: int,
                 kl_weight: float = 10.0, latent_dim: int = 32, use_proprio: bool = True):
        super().__init__()
        self.horizon, self.kl_weight, self.latent_dim = horizon, float(kl_weight), latent_dim
        self.use_proprio = use_proprio
        self.last_kl: torch.Tensor | None = None  # per-sample KL (B,) of the last error, detached
        self.encoder = nn.TransformerEncoder(
            _encoder_layer(d_model, heads), layers, enable_nested_tensor=False
        )
        self.queries = nn.Parameter(torch.randn(1, horizon, d_model) * 0.02)
        self.decoder = _decoder(d_model, heads, layers)
        self.norm = nn.LayerNorm(d_model)
        self.action_out = nn.Linear(d_model, action_dim)
        if self.kl_weight > 0:  # the CVAE: posterior encoder and latent -> memory token
            prefix = 2 if use_proprio else 1  # [CLS, (proprio)]
            self.cvae_cls = nn.Parameter(torch.randn(1, 1, d_model) * 0.02)
            if use_proprio:
                self.cvae_proprio = nn.Linear(d_model, d_model)
            self.cvae_action = nn.Linear(action_dim, d_model)
            self.cvae_pos = nn.Parameter(torch.randn(1, prefix + horizon, d_model) * 0.02)
            self.cvae_encoder = nn.TransformerEncoder(
                _encoder_layer(d_model, heads), layers, enable_nested_tensor=False
            )
            self.cvae_norm = nn.LayerNorm(d_model)
            self.cvae_stats = nn.Linear(d_model, 2 * latent_dim)  # -> μ, log σ²
            self.latent_token = nn.Linear(latent_dim, d_model)

    def posterior(
        self, context: torch.Tensor, actions: torch.Tensor, mask: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """-> μ, log σ² (B, latent_dim) of q(z | actions, proprio); mask (B, H) bool (True:
        valid step) keeps padded steps out of the encoder's attention."""
        b = actions.shape[0]
        tokens = [self.cvae_cls.expand(b, -1, -1)]
        if self.use_proprio:
            tokens.append(self.cvae_proprio(context[:, -1:].detach()))  # the proprio token
        prefix = len(tokens)
        tokens.append(self.cvae_action(actions))  # (B, H, d)
        seq = torch.cat(tokens, dim=1) + self.cvae_pos  # (B, prefix + H, d)
        pad = None
        if mask is not None:  # key_padding_mask: True = ignored
            pad = torch.cat([mask.new_zeros(b, prefix), ~mask.to(torch.bool)], dim=1)
        cls = self.cvae_norm(self.cvae_encoder(seq, src_key_padding_mask=pad)[:, 0])
        stats = self.cvae_stats(cls)  # float32 under a bfloat16 autocast: the KL is summed
        mu, logvar = stats.to(torch.promote_types(stats.dtype, torch.float32)).chunk(2, dim=-1)
        return mu, logvar

    def forward(self, context: torch.Tensor, z: torch.Tensor | None = None) -> torch.Tensor:
        """context (B, N, d), z (B, latent_dim) (None: 0, the prior's mean) -> chunk (B, H, A)."""
        if self.kl_weight > 0:
            if z is None:
                z = context.new_zeros(context.shape[0], self.latent_dim)
            context = torch.cat([self.latent_token(z)[:, None], context], dim=1)  # (B, 1+N, d)
        memory = self.encoder(context)  # (B, N (+1), d)
        q = self.queries.expand(context.shape[0], -1, -1)  # (B, H, d)
        return self.action_out(self.norm(self.decoder(q, memory)))  # (B, H, A)

    def draw(self, b: int, generator: torch.Generator | None) -> dict[str, torch.Tensor]:
        if self.kl_weight <= 0:
            return {}
        return {"latent": torch.randn((b, self.latent_dim), generator=generator)}

    def error(self, context: torch.Tensor, actions: torch.Tensor, draws: dict) -> torch.Tensor:
        """-> |Â − A| averaged over the action dims, + kl_weight · KL on every step (B, H).
        draws: "latent" ε (B, latent_dim); optionally "mask" (B, H) bool, the valid steps."""
        if self.kl_weight <= 0 or not self.training:
            self.last_kl = None
            return (self(context) - actions).abs().mean(dim=-1)  # (B, H)
        mu, logvar = self.posterior(context, actions, draws.get("mask"))
        z = mu + (0.5 * logvar).exp() * draws["latent"].to(mu.dtype)
        kl = 0.5 * (mu.square() + logvar.exp() - 1.0 - logvar).sum(dim=-1)  # (B,)
        self.last_kl = kl.detach()
        l1 = (self(context, z) - actions).abs().mean(dim=-1)  # (B, H)
        return l1 + self.kl_weight * kl[:, None]

    @torch.no_grad()
    def sample(self, context: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        return self(context)  # z = 0


class ActionHead(Protocol):
    """The contract above, as the network calls it."""

    horizon: int

    def draw(self, b: int, generator: torch.Generator | None) -> dict[str, torch.Tensor]: ...

    def error(self, context: torch.Tensor, actions: torch.Tensor, draws: dict
              ) -> torch.Tensor: ...

    def sample(self, context: torch.Tensor, generator: torch.Generator | None
               ) -> torch.Tensor: ...


HeadFactory = Callable[[Any], ActionHead]  # a ModelConfig -> a fresh head (an nn.Module)


def _shape(cfg) -> tuple[int, int, int, int, int]:
    """What every head is built from: action_dim, horizon, d_model, attention heads, layers."""
    return cfg.action_dim, cfg.horizon, cfg.d_model, cfg.heads, cfg.layers


# the backbones, by the name a training's ``policy`` gives (:func:`register_head` adds one)
HEADS: dict[str, HeadFactory] = {
    "flow": lambda cfg: FlowHead(*_shape(cfg), steps=cfg.flow_steps),
    "diffusion": lambda cfg: DiffusionHead(*_shape(cfg), cfg.diffusion_steps, cfg.ddim_steps,
                                           cfg.beta_schedule, cfg.diffusion_prediction),
    "act": lambda cfg: ACTHead(*_shape(cfg), kl_weight=cfg.act_kl_weight,
                               latent_dim=cfg.act_latent_dim),
}


def register_head(name: str, factory: HeadFactory) -> None:
    """Add an action head: ``factory(model_config)`` builds it (an ``nn.Module`` with the
    contract above); ``policy = name`` then trains, saves, loads and samples it in this process
    (docs/ARCHITECTURE.md, "Adding an action head")."""
    if name in HEADS:
        raise ValueError(f"an action head called {name!r} exists")
    HEADS[name] = factory
    if name not in variants.POLICIES:
        variants.POLICIES.append(name)


def make_head(cfg) -> ActionHead:
    """The head ``cfg.head`` (a ModelConfig) names."""
    factory = HEADS.get(cfg.head)
    if factory is None:
        from stages.common.errors import UnknownName

        raise UnknownName("policy", cfg.head, HEADS)
    return factory(cfg)
