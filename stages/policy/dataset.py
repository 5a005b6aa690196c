"""The training set in memory, and (observation at t, action chunk t..t+H−1) windows from it.

The whole split is read once into flat arrays (every demo back to back; images stay uint8), so
drawing a batch is a few fancy-indexing operations: no workers, no per-sample Python.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import torch

from stages.data import schema


@dataclass(frozen=True)
class Demos:
    """N samples of one split, demos concatenated in mask order."""

    images: dict[str, np.ndarray]  # camera key -> uint8 (N, S, S, 3)
    proprio: np.ndarray  # float32 (N, P), the variant's proprioception key
    actions: np.ndarray  # float32 (N, 8)
    demo_end: np.ndarray  # int64 (N,): exclusive end index of the sample's demo
    instruction: np.ndarray  # int64 (N,): index into ``instructions``
    instructions: tuple[str, ...]  # distinct instruction texts, sorted

    def __len__(self) -> int:
        return len(self.actions)

    @property
    def default_instruction(self) -> str:
        """The most frequent instruction over samples (ties: the first in sorted order)."""
        counts = Counter(self.instruction.tolist())
        return self.instructions[max(sorted(counts), key=lambda i: counts[i])]


def _text(value) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


def load_demos(
    path: Path,
    names: tuple[str, ...],
    proprio_key: str,
    instructions: tuple[str, ...] | None = None,
) -> Demos:
    """Read the demos ``names`` (e.g. ``DatasetInfo.train_demos``) of a validated dataset.

    instructions: the vocabulary to index into (e.g. the train split's, for the valid split);
    None builds it from these demos. Instructions outside a given vocabulary map to index 0.
    """
    with h5py.File(path, "r") as f:
        groups = [f[f"{schema.DATA}/{n}"] for n in names]
        lengths = [int(g.attrs["num_samples"]) for g in groups]
        texts = [_text(g.attrs["instruction"]) for g in groups]
        vocab = tuple(sorted(set(texts))) if instructions is None else instructions
        n_total = sum(lengths)
        first = groups[0][schema.OBS]
        images = {
            k: np.empty((n_total, *first[k].shape[1:]), np.uint8) for k in schema.OBS_IMAGE_KEYS
        }
        proprio = np.empty((n_total, schema.OBS_LOWDIM_KEYS[proprio_key]), np.float32)
        actions = np.empty((n_total, schema.ACTION_DIM), np.float32)
        demo_end = np.empty(n_total, np.int64)
        instruction = np.empty(n_total, np.int64)
        start = 0
        for g, n, text in zip(groups, lengths, texts):
            end = start + n
            for k in schema.OBS_IMAGE_KEYS:
                g[schema.OBS][k].read_direct(images[k], dest_sel=np.s_[start:end])
            proprio[start:end] = g[schema.OBS][proprio_key][()]
            actions[start:end] = g[schema.ACTIONS][()]
            demo_end[start:end] = end
            instruction[start:end] = vocab.index(text) if text in vocab else 0
            start = end
    return Demos(images, proprio, actions, demo_end, instruction, vocab)


def random_shift(images: torch.Tensor, pad: int, generator: torch.Generator) -> torch.Tensor:
    """Shift each image by up to ±pad px in x and y, replicating the border (DrQ-style).

    images: uint8 (B, S, S, 3) -> uint8 (B, S, S, 3).
    """
    if pad <= 0:
        return images
    b, h, w, _ = images.shape
    shift = torch.randint(-pad, pad + 1, (b, 2), generator=generator)  # (B, 2) [px]
    rows = (torch.arange(h)[None] + shift[:, :1]).clamp(0, h - 1)  # (B, S)
    cols = (torch.arange(w)[None] + shift[:, 1:]).clamp(0, w - 1)  # (B, S)
    return images[torch.arange(b)[:, None, None], rows[:, :, None], cols[:, None, :]]


def window_batch(
    demos: Demos,
    index: torch.Tensor,
    horizon: int,
    language: torch.Tensor,
    image_shift: int = 0,
    generator: torch.Generator | None = None,
) -> dict:
    """The batch for sample indices ``index`` (B,), in the layout ``FlowPolicyNet.loss`` takes.

    The chunk t..t+H−1 is cut at the demo's end and padded by repeating its last action;
    ``mask`` is False on the padding. language: (num_instructions, 384) embeddings.
    """
    idx = index.numpy()
    steps = idx[:, None] + np.arange(horizon)[None]  # (B, H)
    end = demos.demo_end[idx][:, None]  # (B, 1)
    mask = steps < end  # (B, H)
    steps = np.minimum(steps, end - 1)
    images = {}
    for k, arr in demos.images.items():
        img = torch.from_numpy(arr[idx])  # (B, S, S, 3)
        images[k] = random_shift(img, image_shift, generator) if generator is not None else img
    return {
        "images": images,
        "language": language[torch.from_numpy(demos.instruction[idx])],  # (B, 384)
        "proprio": torch.from_numpy(demos.proprio[idx]),  # (B, P)
        "actions": torch.from_numpy(demos.actions[steps]),  # (B, H, 8)
        "mask": torch.from_numpy(mask),  # (B, H)
    }
