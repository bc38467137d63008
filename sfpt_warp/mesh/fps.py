"""Farthest-point sampling of one point set in numpy (the data pipeline's copy of the loss's FPS).

``sfpt_warp.losses.farthest_point_sampling`` does the same on padded torch batches, one small op
per sample (~10 launches each): on a GPU those launches cost more than the rest of the loss, so
the training collate precomputes the samples here, on the CPU data workers.
"""

from __future__ import annotations

import numpy as np

__all__ = ["farthest_point_indices", "farthest_point_indices_batch"]


def farthest_point_indices(points: np.ndarray, n_samples: int) -> np.ndarray:
    """Greedy farthest-point samples of one point set, starting from point 0.

    Each next sample is the point with the largest squared distance to the samples so far (ties:
    the lowest index, as ``argmax`` picks).
    Args:
        points: (N, 3) positions, N ≥ 0.
        n_samples: S ≥ 0.
    Returns:
        (S,) int64 indices; the first min(N, S) are distinct, entries beyond N are -1.
    """
    return farthest_point_indices_batch([points], n_samples)[0]


def farthest_point_indices_batch(point_sets, n_samples: int) -> np.ndarray:
    """:func:`farthest_point_indices` of B point sets at once (one vectorised pass per sample).

    Args:
        point_sets: B arrays (N_b, 3).
        n_samples: S ≥ 0.
    Returns:
        (B, S) int64; row b holds min(N_b, S) distinct indices, then -1.
    """
    sets = [np.asarray(p, dtype=np.float64).reshape(-1, 3) for p in point_sets]
    B = len(sets)
    out = np.full((B, n_samples), -1, dtype=np.int64)
    counts = np.array([len(p) for p in sets], dtype=np.int64)
    N = int(counts.max()) if B else 0
    if N == 0 or n_samples == 0:
        return out
    pts = np.zeros((B, N, 3))
    for b, p in enumerate(sets):
        pts[b, : len(p)] = p
    valid = np.arange(N)[None, :] < counts[:, None]
    d = np.where(valid, np.inf, -1.0)  # padding is never the farthest
    cur = np.zeros(B, dtype=np.int64)
    rows = np.arange(B)
    for s in range(min(N, n_samples)):
        live = s < counts
        out[live, s] = cur[live]
        diff = pts - pts[rows, cur][:, None, :]
        d = np.minimum(d, np.where(valid, np.einsum("bij,bij->bi", diff, diff), -1.0))
        cur = d.argmax(1)
    return out
