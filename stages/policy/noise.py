"""The sampling noise of a batch: one generator for the whole batch, or one per row.

A batch of independent episodes (``craft eval``'s trials in lockstep,
:func:`stages.policy.checkpoint.predict_batch`) draws each row's noise from that episode's own
generator, so a row gets the numbers its generator would give it alone: an episode's noise does
not depend on which episodes share its batch, nor on its place in it.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

# one generator for the batch (None: torch's global one), or one per row
Generators = torch.Generator | Sequence[torch.Generator] | None


def normal(shape: tuple[int, ...], generator: Generators,
           dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Standard normal noise of ``shape`` (B, ...), on the CPU: ``torch.randn`` from one
    generator, or row i drawn alone (shape (1, ...)) from ``generator[i]``."""
    if generator is None or isinstance(generator, torch.Generator):
        return torch.randn(tuple(shape), generator=generator, dtype=dtype)
    if len(generator) != shape[0]:
        raise ValueError(f"{len(generator)} generators for a batch of {shape[0]} rows")
    return torch.cat([torch.randn((1, *shape[1:]), generator=g, dtype=dtype)
                      for g in generator])
