"""The modality-reliance diagnostic: how much do the actions move when one input is swapped?

On n fixed windows, with the same sampling noise for every call:

    base    = π(images_i, language_i, proprio_i)
    proprio = mean_i,h ‖π(images_i, language_i, proprio_j) − base‖₂     j = another window
    images  = mean_i,h ‖π(images_j, language_i, proprio_i) − base‖₂

in normalised action units (each action dimension divided by its dataset std), the norm over
the 8 action dimensions of each chunk step h. A policy that ignores force has proprio ≈ 0; the
CRAFT curriculum should raise proprio relative to images early in training. ``proprio_share``
= proprio / (proprio + images).
"""

from __future__ import annotations

import numpy as np
import torch

from stages.policy.dataset import Demos, window_batch


@torch.no_grad()
def modality_reliance(
    net, demos: Demos, language: torch.Tensor, horizon: int, windows: int = 64, seed: int = 0
) -> dict[str, float]:
    """-> {"proprio", "images", "proprio_share", "windows"} for ``net`` (kept in its mode
    afterwards; evaluated in eval mode, so the VIB passes μ)."""
    n = min(windows, len(demos))
    if n < 2:
        return {"proprio": float("nan"), "images": float("nan"),
                "proprio_share": float("nan"), "windows": n}
    index = torch.from_numpy(np.linspace(0, len(demos) - 1, n).round().astype(np.int64))
    batch = window_batch(demos, index, horizon, language, obs_steps=net.cfg.obs_steps)
    perm = torch.roll(torch.arange(n), n // 2)  # window i borrows from window i + n/2: far apart
    dev = net.device
    images = {k: v.to(dev) for k, v in batch["images"].items()}
    lang, proprio = batch["language"].to(dev), batch["proprio"].to(dev)
    was_training = net.training
    net.eval()

    def act(imgs: dict, prop: torch.Tensor) -> torch.Tensor:
        a = net.sample(imgs, lang, prop, torch.Generator().manual_seed(seed))  # (n, H, A)
        return (a - net.action_mean) / net.action_std

    base = act(images, proprio)
    d_proprio = (act(images, proprio[perm]) - base).norm(dim=-1).mean().item()
    d_images = (act({k: v[perm] for k, v in images.items()}, proprio) - base).norm(dim=-1)
    net.train(was_training)
    d_img = d_images.mean().item()
    total = d_proprio + d_img
    return {
        "proprio": d_proprio,
        "images": d_img,
        "proprio_share": d_proprio / total if total > 0 else float("nan"),
        "windows": n,
    }
