"""Evaluation statistics (pure)."""

from __future__ import annotations

import math

Z_95 = 1.959964  # two-sided 95% standard normal quantile


def wilson_interval(successes: int, n: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval for a binomial success rate (Wilson 1927).

    successes: number of successful trials, 0 <= successes <= n. n: trials (n = 0 gives the
    uninformative (0.0, 1.0)). z: normal quantile (1.96 for 95%). Returns (lo, hi) in [0, 1];
    lo is exactly 0 when successes = 0 and hi exactly 1 when successes = n.
    """
    if n < 0 or successes < 0 or successes > n:
        raise ValueError(f"need 0 <= successes <= n, got successes={successes}, n={n}")
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    z2 = z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1.0 - p) / n + z2 / (4 * n * n)) / denom
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return lo, hi
