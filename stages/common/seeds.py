"""Seeds: training (collect) and evaluation scenes come from disjoint random streams.

A scene is drawn from ``SeedSequence([SPLIT, seed])``: collect uses ``SPLIT = TRAIN``, evaluate
``SPLIT = EVAL``, so an evaluation scene never repeats a demonstration's, whatever the seeds.
Every seed is an unsigned 32-bit number (``stages.common.settings.MAX_SEED``).
"""

from __future__ import annotations

import numpy as np

TRAIN, EVAL = 0, 1
SCENE, OPERATOR, PERTURB = 0, 1, 2  # PERTURB: a collect's DART noise (perturb_rad)
SPLITS = {"train": TRAIN, "eval": EVAL}


def rng(split: str, seed: int, purpose: int = SCENE) -> np.random.Generator:
    """The generator for one episode's ``purpose`` (scene, operator, perturbation) in ``split``."""
    return np.random.default_rng(np.random.SeedSequence([SPLITS[split], purpose, int(seed)]))
