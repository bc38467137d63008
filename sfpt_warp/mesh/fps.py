"""Farthest-point sampling of one point set in numpy (the data pipeline's copy of the loss's FPS).

``sfpt_warp.losses.farthest_point_sampling`` does the same on padded torch batches, one small op
per sample (~10 launches each): on a GPU those launches cost more than the rest of the loss, so
the training collate precomputes the samples here, on the CPU data workers.
"""

from __future__ import annotations

import numpy as np

__all__ = ["farthest_point_indices"]


def farthest_point_indices(points: np.ndarray, n_samples: int) -> np.ndarray:
    """Greedy farthest-point samples starting from point 0.

    Each next sample is the point with the largest squared distance to the samples so far (ties:
    the lowest index, as ``argmax`` picks).
    Args:
        points: (N, 3) positions, N ≥ 0.
        n_samples: S ≥ 0.
    Returns:
        (S,) int64 indices; the first min(N, S) are distinct, entries beyond N are -1.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    out = np.full(n_samples, -1, dtype=np.int64)
    n = min(len(p), n_samples)
    if n == 0:
        return out
    d = np.full(len(p), np.inf)
    cur = 0
    for s in range(n):
        out[s] = cur
        diff = p - p[cur]
        d = np.minimum(d, np.einsum("ij,ij->i", diff, diff))
        cur = int(d.argmax())
    return out
