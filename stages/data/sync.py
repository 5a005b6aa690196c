"""Resampling of timestamped streams onto the policy clock (pure numpy, no IO).

The raw streams run at their own rates (follower 500 Hz, leader 250 Hz, cameras 30 Hz). The
dataset is sampled on one policy clock ``t_k = t_start + k / rate_hz``:

- continuous signals (joint positions, velocities, torques) are **linearly interpolated**
  between the two source samples around ``t_k`` (:func:`interp_signal`);
- images and discrete signals (gripper command) take the **last sample at or before** ``t_k``
  (zero-order hold, :func:`last_before`): never a sample from the future.

The clock starts at the latest first-sample time of all streams and ends at the earliest
last-sample time of the interpolated streams (:func:`common_window`), so no target time
precedes the first sample of any stream and no interpolation extrapolates.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

_EPS_S = 1e-9  # [s] tolerance for comparing times computed by different additions


def _check_times(t: np.ndarray, name: str) -> np.ndarray:
    t = np.asarray(t, np.float64)
    if t.ndim != 1 or len(t) == 0:
        raise ValueError(f"{name} must be a non-empty 1-D array of times, got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError(f"{name} has non-finite times")
    return t


def _check_source(t_src: np.ndarray) -> np.ndarray:
    t_src = _check_times(t_src, "t_src")
    if not np.all(np.diff(t_src) > 0):
        raise ValueError("t_src must be strictly increasing")
    return t_src


def policy_times(t_start: float, t_end: float, rate_hz: float) -> np.ndarray:
    """The policy clock: ``t_start + k / rate_hz`` for every k with ``t_k <= t_end``.

    t_start, t_end: [s]. rate_hz: [Hz] > 0. Returns float64 [M], M >= 1 when t_end >= t_start.
    """
    if not rate_hz > 0:
        raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
    if t_end < t_start:
        return np.zeros(0, np.float64)
    n = int(np.floor((t_end - t_start) * rate_hz + _EPS_S)) + 1
    return t_start + np.arange(n, dtype=np.float64) / rate_hz


def common_window(
    interpolated: Sequence[np.ndarray], held: Sequence[np.ndarray] = ()
) -> tuple[float, float]:
    """The time span [s] on which every stream has data.

    interpolated: time arrays of streams to interpolate (they bound both ends).
    held: time arrays of zero-order-hold streams (they bound only the start: the last frame is
        held to the end). Returns ``(t_start, t_end)``; ``t_end < t_start`` means no overlap.
    """
    streams = [_check_times(t, "stream times") for t in [*interpolated, *held]]
    if not interpolated:
        raise ValueError("common_window needs at least one interpolated stream")
    t_start = max(float(t[0]) for t in streams)
    t_end = min(float(np.asarray(t)[-1]) for t in interpolated)
    return t_start, t_end


def interp_signal(t_src: np.ndarray, x_src: np.ndarray, t_dst: np.ndarray) -> np.ndarray:
    """Linear interpolation of a sampled signal at new times.

    t_src: [N] strictly increasing [s]. x_src: [N, ...] samples. t_dst: [M] [s], each inside
    ``[t_src[0], t_src[-1]]`` (no extrapolation; raises ``ValueError`` otherwise).
    Returns float64 [M, ...]. Exact for signals linear in t; returns x_src at t_src.
    """
    t_src = _check_source(t_src)
    t_dst = _check_times(t_dst, "t_dst")
    x_src = np.asarray(x_src, np.float64)
    if x_src.shape[:1] != t_src.shape:
        raise ValueError(f"x_src has {x_src.shape[:1]} samples, t_src {t_src.shape}")
    if t_dst.min() < t_src[0] - _EPS_S or t_dst.max() > t_src[-1] + _EPS_S:
        raise ValueError(
            f"t_dst [{t_dst.min()}, {t_dst.max()}] leaves the source span "
            f"[{t_src[0]}, {t_src[-1]}]; interpolation does not extrapolate"
        )
    if len(t_src) == 1:
        return np.repeat(x_src, len(t_dst), axis=0)
    i = np.clip(np.searchsorted(t_src, t_dst, side="right") - 1, 0, len(t_src) - 2)  # (M,)
    w = np.clip((t_dst - t_src[i]) / (t_src[i + 1] - t_src[i]), 0.0, 1.0)  # (M,)
    w = w.reshape(-1, *([1] * (x_src.ndim - 1)))
    return x_src[i] * (1.0 - w) + x_src[i + 1] * w


def last_before(t_src: np.ndarray, t_dst: np.ndarray) -> np.ndarray:
    """Zero-order hold: for each target time, the index of the last source sample at or before it.

    t_src: [N] strictly increasing [s]. t_dst: [M] [s] with ``t_dst >= t_src[0]`` (raises
    ``ValueError`` if a target precedes the first sample). Returns int64 [M] indices into t_src
    with ``t_src[idx] <= t_dst`` (never a sample from the future).
    """
    t_src = _check_source(t_src)
    t_dst = _check_times(t_dst, "t_dst")
    idx = np.searchsorted(t_src, t_dst, side="right") - 1
    if np.any(idx < 0):
        raise ValueError(
            f"target time {t_dst.min()} precedes the first sample at {t_src[0]}; "
            "start the policy clock at the latest first-sample time"
        )
    return idx.astype(np.int64)
