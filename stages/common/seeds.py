"""Seeds: training (collect) and evaluation scenes come from disjoint random streams.

A scene is drawn from ``SeedSequence([SPLIT, seed])``: collect uses ``SPLIT = TRAIN``, evaluate
``SPLIT = EVAL``, so an evaluation scene never repeats a demonstration's, whatever the seeds.
"""

from __future__ import annotations

import numpy as np

from stages.common.errors import BadInput

TRAIN, EVAL = 0, 1
MAX_SEED = 2**32 - 1  # every seed of craft (collect, train, eval) is an unsigned 32-bit number
SCENE, OPERATOR = 0, 1
SPLITS = {"train": TRAIN, "eval": EVAL}


def rng(split: str, seed: int, purpose: int = SCENE) -> np.random.Generator:
    """The generator for one episode's ``purpose`` (scene or operator) in ``split``."""
    return np.random.default_rng(np.random.SeedSequence([SPLITS[split], purpose, int(seed)]))


def check_seed(field: str, seed: object, count: int = 1) -> None:
    """BadInput unless ``seed`` .. ``seed + count - 1`` are integers in [0, MAX_SEED]."""
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise BadInput(f"{field}: expected an integer >= 0, got {seed!r}")
    if seed + max(count, 1) - 1 > MAX_SEED:
        span = f"{seed} + {count - 1}" if count > 1 else str(seed)
        raise BadInput(f"{field}: seeds must be <= {MAX_SEED} (2^32 - 1), got {span}")
