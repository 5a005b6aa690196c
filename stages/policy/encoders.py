"""Small building blocks: a CNN image encoder with spatial-softmax keypoints, and an MLP; the
digest of a network's encoders and the file of their cached features (``stages.features``).

GroupNorm instead of BatchNorm: the output does not depend on the batch, and training and
inference behave the same (as in Diffusion Policy's ResNet surgery).
"""

from __future__ import annotations

import hashlib
from itertools import pairwise
from pathlib import Path

import torch
from torch import nn
from torch.nn import functional as F


def mlp(in_dim: int, hidden: int, out_dim: int, depth: int = 2) -> nn.Sequential:
    """``depth`` linear layers with GELU between them: in_dim -> hidden ... -> out_dim."""
    dims = [in_dim] + [hidden] * (depth - 1) + [out_dim]
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(pairwise(dims)):
        layers.append(nn.Linear(a, b))
        if i < depth - 1:
            layers.append(nn.GELU())
    return nn.Sequential(*layers)


class SpatialSoftmax(nn.Module):
    """(B, C, H, W) feature maps -> (B, 2C) expected (x, y) of each channel in [-1, 1]."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        attn = F.softmax(x.flatten(2), dim=-1).view(b, c, h, w)  # (B, C, H, W)
        ys = torch.linspace(-1.0, 1.0, h, dtype=x.dtype, device=x.device)
        xs = torch.linspace(-1.0, 1.0, w, dtype=x.dtype, device=x.device)
        ex = (attn.sum(dim=2) * xs).sum(dim=-1)  # (B, C)
        ey = (attn.sum(dim=3) * ys).sum(dim=-1)  # (B, C)
        return torch.cat([ex, ey], dim=-1)  # (B, 2C)


class ConvEncoder(nn.Module):
    """Images (B, 3, H, W) as floats in [0, 1] -> features (B, out_dim).

    Four convolutions, stride 2 each (``stride`` 16: a 6x6 keypoint map at 96 px) or the last
    at stride 1 (``stride`` 8: 12x12 at 96 px, finer keypoints for about twice the
    arithmetic), spatial-softmax keypoints, then a linear layer. Any image size works; the
    weights do not depend on it.
    """

    def __init__(self, out_dim: int = 128, width: int = 32, stride: int = 16):
        super().__init__()
        if stride not in (8, 16):  # stages.policy.config.KEYPOINT_STRIDES
            raise ValueError(f"keypoint stride: expected 8 or 16, got {stride}")
        chans = [3, width // 2, width, 2 * width, 2 * width]
        strides = [2, 2, 2, stride // 8]
        layers: list[nn.Module] = []
        for i, (a, b) in enumerate(pairwise(chans)):
            k = 5 if i == 0 else 3
            layers += [nn.Conv2d(a, b, k, stride=strides[i], padding=k // 2), nn.GroupNorm(8, b),
                       nn.GELU()]
        self.net = nn.Sequential(*layers)
        self.keypoints = SpatialSoftmax()
        self.out = nn.Linear(2 * chans[-1], out_dim)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = self.net(images - 0.5)  # (B, 2W, H/stride, W/stride)
        return self.out(self.keypoints(x))  # (B, out_dim)


# --- frozen encoders' cached features (the features stage writes them, training reads them) ---
FEATURES_FILE = "features.h5"


def features_file(path) -> Path:
    """The feature file of a features artifact (a directory) or the file itself."""
    p = Path(path)
    return p / FEATURES_FILE if p.is_dir() else p


def encoder_digest(net) -> str:
    """sha256 of the image encoders' weights: which frozen encoder a feature file is of."""
    h = hashlib.sha256()
    for name, tensor in sorted(net.image_encoders.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()
