"""A skin's per-vertex influences: the top k of soft part weights, chosen and refitted so the
k-joint skin reproduces the linear blend skinning with all the weights.

glTF skins carry 4 (or 8) joints per vertex; the network's weights spread over more parts. These
are plain numpy functions on (N, K) weights, part centres C (K, 3) and T frames of part transforms
``v ↦ R_k (v − C_k) + C_k + t_k`` (r (T, K, 3, 3), t (T, K, 3)); ``sfpt_warp.export`` calls them.
"""

from __future__ import annotations

import numpy as np

__all__ = ["FIT_FRAMES", "MAX_SUBSETS", "top_k_weights", "refit_weights", "skin_errors"]


def top_k_weights(weights: np.ndarray, k: int = 4, min_weight: float = 0.0):
    """The k largest weights per vertex, renormalised to sum to 1.

    Args:
        weights: (N, K) non-negative, rows with positive sum.
        k: influences kept per vertex.
        min_weight: weights below this (before renormalisation) are dropped as well.
    Returns:
        idx (N, k) int64 part indices (zero-weight slots hold the vertex's first index),
        w (N, k) float64 renormalised weights, sorted decreasing, rows summing to 1,
        dropped (N,) float64 weight mass removed from each row (relative to the row sum).
    """
    w = np.asarray(weights, dtype=np.float64)
    w = w / w.sum(axis=1, keepdims=True)
    k = min(k, w.shape[1])
    idx = np.argsort(-w, axis=1, kind="stable")[:, :k]
    top = np.take_along_axis(w, idx, axis=1)
    top = np.where(top >= min_weight, top, 0.0)
    top[:, 0] = np.take_along_axis(w, idx[:, :1], axis=1)[:, 0]  # the largest always stays
    kept = top.sum(axis=1)
    dropped = 1.0 - kept
    top = top / kept[:, None]
    idx = np.where(top > 0, idx, idx[:, :1])
    return idx.astype(np.int64), top, np.clip(dropped, 0.0, None)


FIT_FRAMES = 64  # longer animations: the weights are fitted and checked on this many evenly spaced frames


def _full_lbs(v, w, c, r, t) -> tuple[np.ndarray, np.ndarray]:
    """One frame (r (K, 3, 3), t (K, 3)): y (N, 3), the LBS with the full weights w (N, K),
    ``(Σ_k w_k R_k) v + Σ_k w_k o_k``, and the parts' offsets o (K, 3) = ``C_k + t_k − R_k C_k``
    (three products: no (N, K, 3) intermediate)."""
    off = c + t - np.einsum("kij,kj->ki", r, c)
    M = (w @ r.reshape(len(r), 9)).reshape(-1, 3, 3)
    return np.einsum("nij,nj->ni", M, v) + w @ off, off


def _part_moves(v, r, off, idx) -> np.ndarray:
    """(N, k, 3): where the parts idx (N, k) move each vertex, ``R_k v + o_k``, in one frame."""
    return np.einsum("nmij,nj->nmi", r[idx], v) + off[idx]


MAX_SUBSETS = 128  # the refit tries every k-subset of the top 2k parts when there are at most this many


def refit_weights(v, w, c, r, t, idx, w_top, reg: float = 1e-4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Choose and re-fit each vertex's k influences so the truncated skin reproduces the full LBS.

    Dropping the weights beyond the top k and renormalising moves a vertex whose weights are
    spread over many parts (a soft network's are: up to half of the mass beyond the top 4). Here,
    per vertex, the k weights on a set S of parts are solved for by least squares over all T frames
    to land where the full weights put it: ``min_a Σ_t ||Σ_{j∈S} a_j q_j(t) − y(t)||² + λ ||a −
    w_S||²`` with ``Σ_j a_j = 1`` (KKT, one (k+1)² system), then ``a ≥ 0`` (a negative weight is
    dropped and the rest solved again, twice at most, then clipped); ``w_S`` = the full weights on
    S, renormalised, and ``λ = reg · T · h²`` (h: the mesh's height) keeps them near those where the
    frames do not decide (a single pose has 3 equations for k unknowns), so the rig still behaves
    when posed anew. S is the best (least squared error) of every k-subset of the vertex's top 2k
    parts when there are at most :data:`MAX_SUBSETS` (k = 4: 70; else S = the top k), and a vertex
    whose fit ends up worse than truncation keeps the truncated weights.

    Args: v (N, 3), w (N, K) full weights (rows sum to 1), c (K, 3), r (T, K, 3, 3), t (T, K, 3),
    idx (N, k) the top-k parts, w_top (N, k) their truncated weights (0 = empty slot).
    Returns: (N, k) parts, (N, k) their weights (rows sum to 1, ≥ 0; 0 where w_top is 0 when the
    top k are kept) and (N,) the largest distance over the frames between that skin and the full
    LBS (input units).
    """
    from itertools import combinations
    from math import comb

    n, k = idx.shape
    m = min(2 * k, w.shape[1])
    search = m > k and comb(m, k) <= MAX_SUBSETS and bool((w_top > 0).all())
    cand = np.argsort(-w, axis=1, kind="stable")[:, :m] if search else idx
    T = len(t)
    h = max(float(np.ptp(v[:, 1])), 1e-12)
    A = np.zeros((n, cand.shape[1], cand.shape[1]))
    b = np.zeros((n, cand.shape[1]))
    yy = np.zeros(n)
    for f in range(T):  # normal equations, accumulated frame by frame (memory N·2k·3 a frame)
        y, off = _full_lbs(v, w, c, r[f], t[f])
        q = _part_moves(v, r[f], off, cand)
        A += q @ q.transpose(0, 2, 1)
        b += np.einsum("nmi,ni->nm", q, y)
        yy += np.einsum("ni,ni->n", y, y)
    tie = 1e-9 * (yy + 1e-30)  # a subset must be better than the one before by more than rounding
    lam = max(reg, 1e-9) * T * h * h  # a floor keeps every system regular (a part that never moves)
    w_cand = np.take_along_axis(w, cand, axis=1) if search else w_top
    best_j, best_idx, best_a = np.full(n, np.inf), idx.copy(), w_top.copy()
    for subset in combinations(range(cand.shape[1]), k):
        S = list(subset)
        A_s, b_s = A[:, S][:, :, S], b[:, S]
        w0 = w_cand[:, S] / np.maximum(w_cand[:, S].sum(1, keepdims=True), 1e-300)
        a = _constrained_fit(A_s, b_s, w0, lam)
        j = np.einsum("ni,nij,nj->n", a, A_s, a) - 2.0 * (a * b_s).sum(1)  # squared error − ||y||²
        better = j < best_j - tie
        best_j[better], best_idx[better], best_a[better] = j[better], cand[:, S][better], a[better]
    err, err_top = skin_errors(v, w, c, r, t, (best_idx, best_a), (idx, w_top))
    worse = err > err_top  # where clipping undid the fit: the truncated weights stay
    return (np.where(worse[:, None], idx, best_idx), np.where(worse[:, None], w_top, best_a),
            np.where(worse, err_top, err))


def _constrained_fit(A: np.ndarray, b: np.ndarray, w0: np.ndarray, lam: float) -> np.ndarray:
    """(N, k) argmin ``aᵀ A a − 2 bᵀ a + λ ||a − w0||²`` with ``Σ a = 1``, ``a ≥ 0`` (slots where
    w0 is 0 stay 0): KKT solves, a negative weight dropped and the rest solved again (twice at
    most), then clipped and renormalised (w0 where nothing is left)."""
    n, k = w0.shape
    support = w0 > 0
    for _ in range(3):
        M = np.zeros((n, k + 1, k + 1))
        M[:, :k, :k] = 2.0 * (A + lam * np.eye(k))
        M[:, :k, k] = M[:, k, :k] = support
        rhs = np.concatenate([2.0 * (b + lam * w0), np.ones((n, 1))], axis=1)
        off = ~support  # dropped slots: a_j = 0 (identity rows, no part in the constraint)
        M[:, :k, :k] = np.where(off[:, :, None] | off[:, None, :], 0.0, M[:, :k, :k])
        M[:, np.arange(k), np.arange(k)] += off
        rhs[:, :k] = np.where(off, 0.0, rhs[:, :k])
        a = np.linalg.solve(M, rhs[..., None])[:, :k, 0]
        negative = support & (a < 0)
        if not negative.any():
            break
        support = support & ~negative
    a = np.clip(np.where(support, a, 0.0), 0.0, None)
    total = a.sum(1, keepdims=True)
    return np.where(total > 0, a / np.where(total > 0, total, 1.0), w0)


def skin_errors(v, w, c, r, t, *skins) -> list[np.ndarray]:
    """Per skin (idx (N, k) parts, a (N, k) weights): (N,) the largest distance over the frames
    between it and the LBS with the full weights w (N, K); one pass over the frames."""
    errs = [np.zeros(len(v)) for _ in skins]
    for f in range(len(t)):
        y, off = _full_lbs(v, w, c, r[f], t[f])
        for e, (idx, a) in zip(errs, skins):
            skin = np.einsum("nm,nmi->ni", a, _part_moves(v, r[f], off, idx))
            np.maximum(e, np.linalg.norm(skin - y, axis=1), out=e)
    return errs
