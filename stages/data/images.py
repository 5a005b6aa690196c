"""Image resizing shared by convert (recorded frames) and eval (live frames).

Both must call :func:`resize_images` so that the policy sees identically processed pixels.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

_BATCH = 256  # frames per block, bounds the float32 working memory


@lru_cache(maxsize=16)
def _area_weights(n_in: int, n_out: int) -> np.ndarray:
    """[n_out, n_in] weights: the fraction of each output pixel covered by each input pixel.

    Output pixel i spans ``[i, i + 1) * n_in / n_out`` in input pixel units; each row sums to 1.
    """
    edges = np.arange(n_out + 1, dtype=np.float64) * (n_in / n_out)
    lo, hi = edges[:-1, None], edges[1:, None]  # (n_out, 1)
    px = np.arange(n_in, dtype=np.float64)[None, :]  # (1, n_in)
    overlap = np.clip(np.minimum(hi, px + 1) - np.maximum(lo, px), 0.0, None)
    w = overlap / overlap.sum(axis=1, keepdims=True)
    w.setflags(write=False)
    return w.astype(np.float32)


def resize_images(frames: np.ndarray, size: int) -> np.ndarray:
    """Resize RGB frames to ``size x size`` by exact area averaging (antialiased, deterministic).

    frames: uint8 [N, H, W, 3] (or one frame [H, W, 3]). size: output side [px] >= 1.
    Returns uint8 [N, size, size, 3] (or [size, size, 3]). Each output pixel is the mean of the
    input area it covers (fractional pixels weighted by their overlap), rounded to nearest.
    Frames already at the size are returned as a copy. Non-square frames are stretched.
    """
    frames = np.asarray(frames)
    single = frames.ndim == 3
    if single:
        frames = frames[None]
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[3] != 3:
        raise ValueError(f"frames must be uint8 [N, H, W, 3], got {frames.dtype} {frames.shape}")
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or size < 1:
        raise ValueError(f"size must be a positive int, got {size!r}")
    n, h, w, _ = frames.shape
    if (h, w) == (size, size):
        out = frames.copy()
    else:
        wh, ww = _area_weights(h, size), _area_weights(w, size)  # (size, H), (size, W)
        out = np.empty((n, size, size, 3), np.uint8)
        for s in range(0, n, _BATCH):
            x = frames[s : s + _BATCH].astype(np.float32)  # (B, H, W, 3)
            x = np.tensordot(wh, x, axes=([1], [1]))  # (size, B, W, 3): one GEMM
            x = np.tensordot(x, ww, axes=([2], [1]))  # (size, B, 3, size)
            x = np.clip(np.rint(x), 0, 255).astype(np.uint8)
            out[s : s + _BATCH] = x.transpose(1, 0, 3, 2)
    return out[0] if single else out
