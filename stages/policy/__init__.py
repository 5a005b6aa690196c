"""The policy: encoders, language embedding, VIB, flow-matching head, variants, checkpoints.

``stages.policy.variants`` is torch-free; ``load_policy`` / ``Policy`` import torch on first
use; nothing here imports sentence_transformers (see ``language``).
"""

from __future__ import annotations

from stages.policy.variants import POLICIES, VARIANTS, Variant, check_policy, get_variant

__all__ = [
    "POLICIES",
    "VARIANTS",
    "Policy",
    "Variant",
    "check_policy",
    "get_variant",
    "load_policy",
]


def __getattr__(name: str):
    if name in ("Policy", "load_policy"):
        from stages.policy import checkpoint

        return getattr(checkpoint, name)
    raise AttributeError(f"module 'stages.policy' has no attribute {name!r}")
