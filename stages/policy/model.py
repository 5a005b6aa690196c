"""The policy network: a VLA model in miniature, one trunk and a choice of action head.

    cameras ─► CNN (one per camera) ───────────┐
    instruction ─► MiniLM (frozen) ─► linear ──┴► MLP ─► F ─► VIB | linear ─► F_c ─► token
    proprioception (τ or q) ─► normalise ─► MLP ─────────────────────────────────► token
    [F_c token, proprio token] ─► action head (flow | diffusion | act) ─► action chunk (H, A)

The proprioception token never passes through the bottleneck: that is the point of CRAFT, the
KL squeezes vision and language while force flows freely. The network owns the normalisation
statistics (buffers saved with the weights), so it takes and returns dataset units. The head
(``stages.policy.heads``) owns its loss and its sampler; everything else is shared.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from stages.policy.encoders import ConvEncoder, mlp
from stages.policy.heads import ActionHead, make_head
from stages.policy.vib import VIB, NoBottleneck


@dataclass(frozen=True)
class ModelConfig:
    """Every number needed to rebuild the network (saved as JSON next to the weights)."""

    cameras: tuple[str, ...]
    proprio_key: str
    proprio_dim: int
    vib: bool
    action_dim: int = 8  # 7 for the ee action mode (stages.policy.actions.action_dim)
    horizon: int = 16  # H, the action chunk [steps at the policy rate]
    action_norm: str = "pooled"  # pooled: one action mean/std per dim | per_offset: per (i, dim)
    image_feat_dim: int = 128
    cnn_width: int = 32
    keypoint_stride: int = 16  # the camera encoders' total stride (8: a finer keypoint map)
    lang_dim: int = 384
    lang_proj_dim: int = 64
    fused_dim: int = 256  # F
    bottleneck_dim: int = 64  # F_c
    d_model: int = 128
    heads: int = 4
    layers: int = 2
    flow_steps: int = 10  # Euler steps at inference (flow)
    head: str = "flow"  # the backbone's action head: flow | diffusion | act
    diffusion_steps: int = 100  # DDPM noise levels K in training (diffusion)
    ddim_steps: int = 10  # DDIM steps at inference (diffusion)
    beta_schedule: str = "cosine"  # DDPM β schedule: cosine | linear (diffusion)
    # the denoiser's target: sample | epsilon | v (a checkpoint from before the setting: sample)
    diffusion_prediction: str = "sample"
    act_kl_weight: float = 10.0  # weight of the CVAE's KL (act); 0: no CVAE
    act_latent_dim: int = 32  # the CVAE's latent z (act)
    # pretraining's auxiliary loss: a head on the camera features predicting aux_dim targets
    # (the privileged object pose), weight aux_weight on its normalised squared error; 0: none
    aux_dim: int = 0
    aux_weight: float = 0.0
    # observations per prediction (Diffusion Policy's n_obs_steps): the last obs_steps frames'
    # camera features and proprioception, oldest first, side by side into the fusion MLP and
    # the proprioception token
    obs_steps: int = 1

    @staticmethod
    def from_json(d: dict) -> ModelConfig:
        """Inverse of ``dataclasses.asdict``; fields missing from older checkpoints default,
        except ``act_kl_weight``: a checkpoint from before the CVAE has none (0)."""
        return ModelConfig(**{"act_kl_weight": 0.0, **d, "cameras": tuple(d["cameras"])})


def images_to_float(images: torch.Tensor) -> torch.Tensor:
    """uint8 (or float in [0, 255]) (B, H, W, 3) -> float32 (B, 3, H, W) in [0, 1]."""
    return images.permute(0, 3, 1, 2).to(torch.float32) / 255.0


class PolicyNet(nn.Module):
    """The VLA in miniature. Inputs are dataset units; see :meth:`encode` for shapes."""

    # the buffers set_normalization fills (the aux pair only with an auxiliary head)
    action_mean: torch.Tensor
    action_std: torch.Tensor
    proprio_mean: torch.Tensor
    proprio_std: torch.Tensor
    aux_mean: torch.Tensor
    aux_std: torch.Tensor
    bottleneck: VIB | NoBottleneck
    expert: ActionHead

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.image_encoders = nn.ModuleDict(
            {k: ConvEncoder(cfg.image_feat_dim, cfg.cnn_width, cfg.keypoint_stride) for k in cfg.cameras}
        )
        self.lang_proj = nn.Linear(cfg.lang_dim, cfg.lang_proj_dim)
        fuse_in = cfg.obs_steps * len(cfg.cameras) * cfg.image_feat_dim + cfg.lang_proj_dim
        self.fuse = mlp(fuse_in, cfg.fused_dim, cfg.fused_dim)
        bottleneck = VIB if cfg.vib else NoBottleneck
        self.bottleneck = bottleneck(cfg.fused_dim, cfg.bottleneck_dim)
        self.vl_token = nn.Linear(cfg.bottleneck_dim, cfg.d_model)
        self.proprio_token = mlp(cfg.obs_steps * cfg.proprio_dim, cfg.d_model, cfg.d_model)
        self.expert = make_head(cfg)  # named "expert" for the flow head's checkpoint keys
        self.aux_head = (mlp(len(cfg.cameras) * cfg.image_feat_dim, cfg.d_model, cfg.aux_dim)
                         if cfg.aux_dim else None)
        self.last_aux: torch.Tensor | None = None  # per-sample auxiliary error, detached
        action_shape = ((cfg.horizon, cfg.action_dim) if cfg.action_norm == "per_offset"
                        else (cfg.action_dim,))
        buffers = [("action", action_shape), ("proprio", (cfg.proprio_dim,))]
        for name, shape in buffers + ([("aux", (cfg.aux_dim,))] if cfg.aux_dim else []):
            self.register_buffer(f"{name}_mean", torch.zeros(shape))
            self.register_buffer(f"{name}_std", torch.ones(shape))

    @property
    def device(self) -> torch.device:
        return self.action_mean.device

    def set_normalization(self, action_mean, action_std, proprio_mean, proprio_std,
                          aux_mean=None, aux_std=None) -> None:
        """Per-dimension stats in dataset units (the actions' (H, A) with ``action_norm =
        "per_offset"``); std is floored at 1e-3 (constant dims -> 0)."""
        pairs = [("action_mean", action_mean), ("action_std", action_std),
                 ("proprio_mean", proprio_mean), ("proprio_std", proprio_std)]
        if aux_mean is not None:
            pairs += [("aux_mean", aux_mean), ("aux_std", aux_std)]
        for name, value in pairs:
            t = torch.as_tensor(value, dtype=torch.float32).reshape(getattr(self, name).shape)
            if name.endswith("std"):
                t = t.clamp_min(1e-3)
            getattr(self, name).copy_(t)

    def encode(
        self,
        images: dict[str, torch.Tensor],
        language: torch.Tensor,
        proprio: torch.Tensor,
        generator: torch.Generator | None = None,
        eps: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """-> context tokens (B, 2, d) and per-sample KL (B,).

        images: camera key -> uint8 (B, H, W, 3), or that camera's encoder features (B, D)
        computed beforehand by :meth:`image_features` (a frozen encoder's cache: the same
        numbers, without the CNN); language: (B, 384) sentence embeddings;
        proprio: (B, P) in dataset units (N·m for torque, rad for joint positions);
        eps: the VIB's ε (B, F_c) if drawn beforehand (else from ``generator``).
        With ``obs_steps`` n > 1 the images are (B, n, H, W, 3) or features (B, n, D) and
        proprio (B, n, P): the last n observations, oldest first.
        """
        return self._context(self._camera_feats(images), language, proprio, generator, eps)

    def _camera_feats(self, images: dict[str, torch.Tensor]) -> list[torch.Tensor]:
        """Per camera its features (B, D), or (B, n, D) for a history of n frames."""
        feats = []
        for k in self.cfg.cameras:
            x = images[k]
            if x.dim() in (2, 3):  # cached features
                feats.append(x)
            elif x.dim() == 5:  # (B, n, S, S, 3): every frame through the encoder
                feats.append(self.camera_feature(k, x.flatten(0, 1)).unflatten(0, x.shape[:2]))
            else:
                feats.append(self.camera_feature(k, x))
        return feats

    def _context(self, camera_feats: list[torch.Tensor], language: torch.Tensor,
                 proprio: torch.Tensor, generator: torch.Generator | None,
                 eps: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        # frames oldest first, each frame its cameras in order, then the instruction: the
        # current frame's block sits just before the language (stages.policy.build)
        vision = torch.stack(camera_feats, dim=-2) if camera_feats[0].dim() == 3 else None
        frames = [vision.flatten(1)] if vision is not None else camera_feats  # (B, n·C·D)
        f = self.fuse(torch.cat([*frames, self.lang_proj(language)], dim=-1))  # (B, F)
        f_c, kl = self.bottleneck(f, generator, eps)  # (B, F_c), (B,)
        p = ((proprio - self.proprio_mean) / self.proprio_std).flatten(1)  # (B, n·P)
        context = torch.stack([self.vl_token(f_c), self.proprio_token(p)], dim=1)  # (B, 2, d)
        return context, kl

    def camera_feature(self, camera: str, images: torch.Tensor) -> torch.Tensor:
        """uint8 (B, H, W, 3) images of ``camera`` -> its encoder's features (B, D)."""
        return self.image_encoders[camera](images_to_float(images))

    @torch.no_grad()
    def image_features(self, images: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Every camera's encoder features (B, D): what :meth:`encode` computes from images,
        for caching when the encoder is frozen (``stages.features``)."""
        return {k: self.camera_feature(k, images[k]) for k in self.cfg.cameras}

    def draw_noise(self, b: int, generator: torch.Generator | None = None) -> dict:
        """Every random draw of one loss evaluation for a batch of ``b``, on the CPU, batch
        first (so one global draw can be sliced between data-parallel ranks)."""
        draws: dict[str, Any] = {"head": self.expert.draw(b, generator)}
        if self.cfg.vib:
            draws["vib"] = torch.randn((b, self.cfg.bottleneck_dim), generator=generator)
        return draws

    def forward(
        self, batch: dict, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> per-sample masked task-error sum (B,), valid steps (B,) and KL (B,).

        The task error is the head's whole loss: for act with its CVAE, kl_weight · KL(z) is
        added to every valid step (so the masked mean is L1 + kl_weight · KL, and the KL is in
        ``task_loss``; ``net.expert.last_kl`` holds it alone); the KL returned is the VIB's.

        batch: "images" {key: uint8 (B, H, W, 3)}, "language" (B, 384), "proprio" (B, P),
        "actions" (B, H, A) dataset units, "mask" (B, H) bool (False on end-of-demo padding),
        optionally "noise" (from :meth:`draw_noise`; drawn from ``generator`` otherwise).
        """
        b = batch["actions"].shape[0]
        noise = batch.get("noise")
        if noise is None:
            noise = self.draw_noise(b, generator)
        dev = self.device
        eps = noise["vib"].to(dev) if "vib" in noise else None
        camera_feats = self._camera_feats(batch["images"])
        context, kl = self._context(camera_feats, batch["language"], batch["proprio"], None, eps)
        actions = (batch["actions"] - self.action_mean) / self.action_std  # (B, H, A)
        head_draws = {k: v.to(dev) for k, v in noise["head"].items()}
        head_draws["mask"] = batch["mask"].to(dev)  # e.g. act's CVAE masks its action tokens
        err = self.expert.error(context, actions, head_draws)  # (B, H), + the head's own KL
        m = batch["mask"].to(err.dtype)
        err_sum, count = (err * m).sum(dim=1), m.sum(dim=1)
        if self.aux_head is not None and "aux" in batch:  # added per valid step: the masked
            target = (batch["aux"].to(dev) - self.aux_mean) / self.aux_std  # mean gains w·aux
            now = [f[:, -1] if f.dim() == 3 else f for f in camera_feats]  # the current frame
            aux = (self.aux_head(torch.cat(now, dim=-1)) - target).square().mean(-1)
            self.last_aux = aux.detach()
            err_sum = err_sum + self.cfg.aux_weight * aux * count
        return err_sum, count, kl

    def loss(
        self, batch: dict, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (task loss: mean error over the valid steps, KL averaged over the batch)."""
        err_sum, count, kl = self(batch, generator)
        return err_sum.sum() / count.sum().clamp_min(1.0), kl.mean()

    @torch.no_grad()
    def sample(
        self,
        images: dict[str, torch.Tensor],
        language: torch.Tensor,
        proprio: torch.Tensor,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """-> action chunk (B, H, A) in dataset units (the VIB uses μ outside training)."""
        context, _ = self.encode(images, language, proprio, generator)
        a = self.expert.sample(context, generator)  # (B, H, A) normalised
        return a * self.action_std + self.action_mean

