"""A skin's per-vertex influences and its joints' motion: the top k of soft part weights, chosen
and refitted, and (optionally) the joints' rigid motion refitted with them, so that a k-joint skin
reproduces the wanted meshes (by default the linear blend skinning with all the weights).

glTF skins carry 4 (or 8) joints per vertex; the network's weights spread over more parts. These
are plain numpy functions on (N, K) weights, part centres C (K, 3) and T frames of part transforms
``v ↦ R_k (v − C_k) + C_k + t_k`` (r (T, K, 3, 3), t (T, K, 3)); ``sfpt_warp.export`` calls them.
Inside, a part's transform is kept as its motion ``v ↦ R_k v + o_k`` (``o_k = C_k + t_k − R_k C_k``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["FIT_FRAMES", "MAX_SUBSETS", "ROUNDS", "SkinFit", "fit_frames", "top_k_weights", "refit_weights",
           "fit_skin", "skin_errors"]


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


FIT_FRAMES = 64  # longer animations: the weights are fitted on this many evenly spaced frames
MAX_SUBSETS = 128  # the refit tries every k-subset of the top 2k parts when there are at most this many
ROUNDS = 15  # fit_skin: rounds of (joint motions, then weights)
WORST_FRAMES = 16  # fit_skin: a longer clip's frames the weights-only skin lands farthest on join the fit
SEARCH_EVERY = 3  # fit_skin: every third round the weights' parts are chosen anew (else only re-solved)
MINIMAX_POWER = 2.0  # fit_skin: a vertex counts (its error / the mean error)^this much in the motion fit
ANCHOR_WEIGHT = 0.1  # fit_skin: weight of each of a joint's 6 anchor points (a vertex of weight a: a²)
BETWEEN_ROUNDS = 30  # fit_skin: motion rounds (at most) of a frame between the fitted ones that needs them
STALE_ROUNDS = 3  # fit_skin: ... ended when the worst of their frames has not come 0.1 % closer in this many
MOTION_VERTICES = 4000  # fit_skin: larger meshes fit the joints' motions on this many of their vertices
ANCHOR_RADIUS = 0.05  # fit_skin: the anchor points' distance from the part centre, × the mesh's height


def fit_frames(n_frames: int) -> np.ndarray:
    """The frames the weights are fitted on: all of them, or :data:`FIT_FRAMES` evenly spaced."""
    return np.unique(np.linspace(0, n_frames - 1, min(n_frames, FIT_FRAMES)).round().astype(int))


def _offsets(c, r, t) -> np.ndarray:
    """(T, K, 3) the parts' motion offsets ``o_k = C_k + t_k − R_k C_k`` (``v ↦ R_k v + o_k``)."""
    return c + t - np.einsum("tkij,kj->tki", r, c)


def _full_lbs(v, w, r, off) -> np.ndarray:
    """(N, 3) one frame (r (K, 3, 3), off (K, 3)) of the LBS with the full weights w (N, K):
    ``(Σ_k w_k R_k) v + Σ_k w_k o_k`` (two products: no (N, K, 3) intermediate). (T, N, 3) for
    T frames (r (T, K, 3, 3), off (T, K, 3)): one product ``[w_k v, w_k] (N, 4K) · [R_k | o_k]
    (4K, 3T)`` for all of them (a view of a vertex-major (N, T, 3) array)."""
    if r.ndim == 3:
        M = (w @ r.reshape(len(r), 9)).reshape(-1, 3, 3)
        return np.einsum("nij,nj->ni", M, v) + w @ off
    n_frames, K = off.shape[:2]
    motion = np.concatenate([r, off[..., None]], axis=-1)  # (T, K, 3, 4)
    X = (w[:, :, None] * np.concatenate([v, np.ones((len(v), 1))], axis=1)[:, None, :]).reshape(len(v), 4 * K)
    out = (X @ motion.transpose(1, 3, 0, 2).reshape(4 * K, 3 * n_frames)).reshape(len(v), n_frames, 3)
    return np.swapaxes(out, 0, 1)


def _skin(v, r, off, idx, a) -> np.ndarray:
    """(N, 3) one frame of the k-influence skin (parts idx (N, k), weights a (N, k)), or (T, N, 3)
    for T frames (as :func:`_full_lbs`): the LBS of its weights scattered into (N, K) (two matrix
    products, faster than gathering k moves)."""
    n, K = len(v), r.shape[-3]
    dense = np.bincount((np.arange(n)[:, None] * K + idx).ravel(), a.ravel(), n * K).reshape(n, K)
    return _full_lbs(v, dense, r, off)


class _Targets:
    """The meshes a skin should reproduce on the frames ``frames``, handed out in chunks: the
    given (T, N, 3) targets, or the LBS of the full weights w with the parts' motions (r, off)
    computed when asked for (a long animation of a large mesh is never held whole)."""

    def __init__(self, v, w, r, off, targets=None, frames=None):
        self.v, self.w, self.r, self.off = v, w, r, off
        self.given = None if targets is None else np.asarray(targets, dtype=np.float64)
        self.frames = np.arange(len(off)) if frames is None else np.asarray(frames)

    def __len__(self) -> int:
        return len(self.frames)

    def chunk(self, lo: int, hi: int) -> np.ndarray:
        """(hi − lo, N, 3) the meshes of this sequence's frames lo … hi − 1."""
        return self.at(self.frames[lo:hi]).stack()

    def at(self, frames) -> "_Targets":
        """The same targets on the frames ``frames`` (indices into the whole animation)."""
        return _Targets(self.v, self.w, self.r, self.off, self.given, frames)

    def stack(self) -> np.ndarray:
        """(len, N, 3) all of them in one array."""
        if self.given is not None:
            return self.given[self.frames]
        return _full_lbs(self.v, self.w, self.r[self.frames], self.off[self.frames])


def _choose_weights(v, w, y, r, off, idx, a, lam, search: bool) -> tuple[np.ndarray, np.ndarray]:
    """Per vertex, the k weights (and with ``search`` the k parts) that best land the skin on the
    frames y (T (N, 3) meshes: an array or ``_Targets``) with the parts' motions (r (T, K, 3, 3), off (T, K, 3)):
    ``min_a Σ_t ||Σ_{j∈S} a_j q_j(t) − y(t)||² + λ ||a − w_S||²`` with ``Σ a = 1``, ``a ≥ 0``
    (:func:`_constrained_fit`); S = the current parts idx (N, k), or with ``search`` the best of
    every k-subset of the vertex's top 2k parts (when at most :data:`MAX_SUBSETS`; callers search
    only where no slot was left empty on purpose, by ``min_weight``). A vertex keeps
    its current (idx, a) unless a new fit lands it closer (least squares over the frames).
    ``w_S``: the full weights on S renormalised (slots where a is 0 stay empty when not searching)."""
    from itertools import combinations
    from math import comb

    n, k = idx.shape
    m = min(2 * k, w.shape[1])
    search = search and m > k and comb(m, k) <= MAX_SUBSETS
    cand = np.argsort(-w, axis=1, kind="stable")[:, :m] if search else idx
    ((A, b), (A_now, b_now)), yy = _normal_equations(v, y, r, off, [cand, idx])
    j_now = np.einsum("ni,nij,nj->n", a, A_now, a) - 2.0 * (a * b_now).sum(1)  # the current skin's, − ||y||²
    tie = 1e-9 * (yy + 1e-30)  # a fit must be better than what it replaces by more than rounding
    if search:
        w_cand = np.take_along_axis(w, cand, axis=1)
    else:
        w_cand = np.where(a > 0, np.take_along_axis(w, idx, axis=1) + 1e-300, 0.0)
    best_j, best_idx, best_a = j_now, idx.copy(), a.copy()
    for subset in combinations(range(cand.shape[1]), k):
        S = list(subset)
        A_s, b_s = A[:, S][:, :, S], b[:, S]
        w0 = w_cand[:, S] / np.maximum(w_cand[:, S].sum(1, keepdims=True), 1e-300)
        a_s = _constrained_fit(A_s, b_s, w0, lam)
        j = np.einsum("ni,nij,nj->n", a_s, A_s, a_s) - 2.0 * (a_s * b_s).sum(1)
        better = j < best_j - tie
        best_j[better], best_idx[better], best_a[better] = j[better], cand[:, S][better], a_s[better]
    return best_idx, best_a


def _chunks(y, rows=None):
    """(frames (t,), meshes (t, N, 3)) of the targets y (a ``_Targets`` or a (T, N, 3) array),
    :data:`FIT_FRAMES` frames at a time (memory ~N·3 a frame), restricted to ``rows`` when given."""
    for lo in range(0, len(y), FIT_FRAMES):
        fr = np.arange(lo, min(lo + FIT_FRAMES, len(y)))
        yc = y.chunk(lo, lo + len(fr)) if isinstance(y, _Targets) else np.asarray(y[lo:lo + len(fr)])
        yield fr, (yc if rows is None else yc[:, rows])


def _normal_equations(v, y, r, off, sets) -> tuple[list[tuple[np.ndarray, np.ndarray]], np.ndarray]:
    """The least-squares terms of every vertex's blend over the frames y (T (N, 3) meshes: an
    array or ``_Targets``) with the parts' motions (r (T, K, 3, 3), off (T, K, 3)): per part set S (N, m) of
    ``sets``, A (N, m, m) = ``Σ_t q_j(t) · q_l(t)`` and b (N, m) = ``Σ_t q_j(t) · y(t)`` where
    ``q_j(t) = R_j v + o_j`` (j, l ∈ S); and yy (N,) = ``Σ_t ||y(t)||²``.
    With ``M_j(t) = [R_j | o_j]`` and ``ṽ = (v, 1)``: ``q_j · q_l = ṽᵀ (Σ_t M_jᵀ M_l) ṽ`` and
    ``q_j · y = (Σ_t yᵀ M_j) ṽ`` — a (K, K, 4, 4) sum over the frames and one matrix product
    (N, 3T) · (3T, 4K), not T passes over (N, m, 3) moves."""
    n, K = len(v), off.shape[1]
    vh = np.concatenate([v, np.ones((n, 1))], axis=1)
    G = np.zeros((K, K, 4, 4))
    B = np.zeros((n, K, 4))
    yy = np.zeros(n)
    for fr, yc in _chunks(y):
        M = np.concatenate([r[fr], off[fr][..., None]], axis=-1)  # (t, K, 3, 4)
        G += np.einsum("tjia,tlib->jlab", M, M)
        B += (np.swapaxes(yc, 0, 1).reshape(n, -1) @ M.transpose(0, 2, 1, 3).reshape(-1, 4 * K)).reshape(n, K, 4)
        yy += np.einsum("tni,tni->n", yc, yc)
    b_all = np.einsum("nka,na->nk", B, vh)  # (N, K)
    G_flat = G.transpose(2, 3, 0, 1).reshape(16, K * K)
    out = []
    for S in sets:
        m = S.shape[1]
        A = np.empty((n, m, m))
        pair = (S[:, :, None] * K + S[:, None, :]).reshape(n, m * m)
        for lo in range(0, n, 2048):  # ṽᵀ G_jl ṽ for every part pair, a block of vertices at a time
            hi = min(lo + 2048, n)
            vv = (vh[lo:hi, :, None] * vh[lo:hi, None, :]).reshape(hi - lo, 16)
            A[lo:hi] = np.take_along_axis(vv @ G_flat, pair[lo:hi], axis=1).reshape(hi - lo, m, m)
        out.append((A, np.take_along_axis(b_all, S, axis=1)))
    return out, yy


def _regulariser(v, n_frames: int, reg: float) -> float:
    """λ = reg · T · h² (h: the mesh's height; a floor keeps every system regular)."""
    h = max(float(np.ptp(v[:, 1])), 1e-12)
    return max(reg, 1e-9) * n_frames * h * h


def refit_weights(v, w, c, r, t, idx, w_top, reg: float = 1e-4, targets=None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Choose and re-fit each vertex's k influences so the truncated skin reproduces the full LBS
    (or ``targets``), the parts' transforms kept.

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
    idx (N, k) the top-k parts, w_top (N, k) their truncated weights (0 = empty slot); targets:
    optional (T, N, 3) meshes to reproduce instead of the full-weight LBS.
    Returns: (N, k) parts, (N, k) their weights (rows sum to 1, ≥ 0; 0 where w_top is 0 when the
    top k are kept) and (N,) the largest distance over the frames between that skin and the
    targets (input units).
    """
    off = _offsets(c, r, t)
    y = _Targets(v, w, r, off, targets)
    best_idx, best_a = _choose_weights(v, w, y, r, off, idx, w_top, _regulariser(v, len(t), reg),
                                       search=bool((w_top > 0).all()))
    err, err_top = skin_errors(v, w, c, r, t, (best_idx, best_a), (idx, w_top), targets=targets)
    worse = err > err_top  # where clipping undid the fit: the truncated weights stay
    return (np.where(worse[:, None], idx, best_idx), np.where(worse[:, None], w_top, best_a),
            np.where(worse, err_top, err))


def _constrained_fit(A: np.ndarray, b: np.ndarray, w0: np.ndarray, lam: float) -> np.ndarray:
    """(N, k) argmin ``aᵀ A a − 2 bᵀ a + λ ||a − w0||²`` with ``Σ a = 1``, ``a ≥ 0`` (slots where
    w0 is 0 stay 0). The equality-constrained minimum is ``x₁ − μ x₂`` with ``(A + λI) x₁ = b +
    λ w0``, ``(A + λI) x₂ = 1`` and μ setting the sum to 1 (the KKT system, eliminated); a negative
    weight is dropped and the rest solved again (twice at most), then clipped and renormalised (w0
    where nothing is left). A (N, k, k) symmetric positive semi-definite, λ > 0."""
    n, k = w0.shape
    support = w0 > 0
    eye = np.eye(k)

    def solve(rows):
        sup = support[rows]
        keep = sup[:, :, None] & sup[:, None, :]
        M = np.where(keep, A[rows] + lam * eye, eye)  # a dropped slot: an identity row, a zero right side
        rhs = np.stack([np.where(sup, b[rows] + lam * w0[rows], 0.0), sup.astype(np.float64)], axis=2)
        x = _spd_solve(M, rhs)
        x1, x2 = x[..., 0], x[..., 1]
        mu = (x1.sum(1) - 1.0) / np.where(sup.any(1), x2.sum(1), 1.0)
        return x1 - mu[:, None] * x2

    a = solve(slice(None))
    for _ in range(2):  # only the systems with a negative weight are solved again
        rows = np.nonzero((support & (a < 0)).any(1))[0]
        if len(rows) == 0:
            break
        support[rows] &= a[rows] >= 0
        a[rows] = solve(rows)
    support &= a >= 0
    a = np.clip(np.where(support, a, 0.0), 0.0, None)
    total = a.sum(1, keepdims=True)
    return np.where(total > 0, a / np.where(total > 0, total, 1.0), w0)


def _spd_solve(M: np.ndarray, B: np.ndarray) -> np.ndarray:
    """X = M⁻¹ B for a batch of small symmetric positive definite M (N, k, k), B (N, k, m):
    Cholesky written out over the k ≤ 8 rows, each step one array operation on the batch (for
    thousands of tiny systems, far faster than a LAPACK call per matrix)."""
    k = M.shape[-1]
    L = np.zeros_like(M)
    for j in range(k):
        d = M[:, j, j] - np.einsum("ni,ni->n", L[:, j, :j], L[:, j, :j])
        L[:, j, j] = np.sqrt(np.maximum(d, 1e-300))
        L[:, j + 1:, j] = (M[:, j + 1:, j] - np.einsum("nri,ni->nr", L[:, j + 1:, :j], L[:, j, :j])) / L[:, j, j, None]
    Y = np.zeros_like(B)
    for j in range(k):  # L Y = B
        Y[:, j] = (B[:, j] - np.einsum("ni,nim->nm", L[:, j, :j], Y[:, :j])) / L[:, j, j, None]
    X = np.zeros_like(B)
    for j in reversed(range(k)):  # Lᵀ X = Y
        X[:, j] = (Y[:, j] - np.einsum("ni,nim->nm", L[:, j + 1:, j], X[:, j + 1:])) / L[:, j, j, None]
    return X


def skin_errors(v, w, c, r, t, *skins, targets=None) -> list[np.ndarray]:
    """Per skin (idx (N, k) parts, a (N, k) weights): (N,) the largest distance over the frames
    between it, moved by the parts' transforms (r, t), and the targets (T, N, 3) (default: the LBS
    with the full weights w (N, K)); one pass over the frames."""
    off = _offsets(c, r, t)
    return [per_vertex for per_vertex, _ in _errors(v, r, off, _Targets(v, w, r, off, targets), skins)]


def _errors(v, r, off, y, skins, rows=None) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per skin (idx, a) moved by the motions (r, off): its largest distance to the targets y (a
    ``_Targets``, one mesh per frame of r; restricted to ``rows`` when given) per vertex (N,) and
    per frame (T,), in one pass over the frames."""
    out = [(np.zeros(len(v)), np.zeros(len(y))) for _ in skins]
    for fr, yc in _chunks(y, rows):  # one product per chunk of frames
        for (per_vertex, per_frame), (idx, a) in zip(out, skins):
            d = np.linalg.norm(_skin(v, r[fr], off[fr], idx, a) - yc, axis=-1)
            np.maximum(per_vertex, d.max(0), out=per_vertex)
            per_frame[fr] = d.max(1)
    return out


def _closer_per_frame(v, first, second, y, skin, rows=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The skin (idx, a) moved by two sets of motions ((r, off) each) and compared with the
    targets y (a ``_Targets``; restricted to ``rows`` when given) frame by frame, in one pass:
    (T,) True where ``second`` lands closer at the frame's worst vertex; with each frame's closer
    motions, (N,) each vertex's largest distance over the frames and (T,) each frame's largest."""
    per_vertex, pick, per_frame = np.zeros(len(v)), np.zeros(len(y), dtype=bool), np.zeros(len(y))
    for fr, yc in _chunks(y, rows):
        d1, d2 = (np.linalg.norm(_skin(v, r[fr], off[fr], *skin) - yc, axis=-1) for r, off in (first, second))
        pick[fr] = d2.max(1) < d1.max(1)
        closer = np.where(pick[fr][:, None], d2, d1)
        np.maximum(per_vertex, closer.max(0), out=per_vertex)
        per_frame[fr] = closer.max(1)
    return pick, per_vertex, per_frame


# ------------------------------------------------------------------------ the joints' motion


def _kabsch(W, sp, sq, S):
    """Weighted rigid fits batched over frames from their moments: W (T,) > 0 the weights' sums,
    sp, sq (T, 3) the weighted sums of the points p and of their targets q, S (T, 3, 3) the
    weighted sum of p qᵀ → R (T, 3, 3) proper rotations, o (T, 3) minimising ``Σ w ||R p + o − q||²``
    (Kabsch on ``H = S − sp sqᵀ / W``; the reflection fixed by the sign of the last singular
    vector). Moments about points near the data keep H free of cancellation."""
    pb, qb = sp / W[:, None], sq / W[:, None]
    H = S - sp[:, :, None] * qb[:, None, :]
    U, _, Vt = np.linalg.svd(H)
    V = np.swapaxes(Vt, -1, -2)
    d = np.sign(np.linalg.det(V @ np.swapaxes(U, -1, -2)))
    d = np.where(d == 0, 1.0, d)
    R = (V * np.concatenate([np.ones((len(d), 2)), d[:, None]], 1)[:, None, :]) @ np.swapaxes(U, -1, -2)
    return R, qb - np.einsum("tij,tj->ti", R, pb)


def _move(p, r, o) -> np.ndarray:
    """(n, T, 3) the points p (n, 3) moved by T motions (r (T, 3, 3), o (T, 3)), vertex-major,
    as one matrix product."""
    n_frames = len(r)
    return (p @ r.transpose(2, 0, 1).reshape(3, 3 * n_frames)).reshape(len(p), n_frames, 3) + o


def _fit_motions(v, idx, a, y, r, off, anchors, rho) -> tuple[np.ndarray, np.ndarray]:
    """One sweep of the joints' rigid motions for fixed influences (parts idx (N, k), weights
    a (N, k)), batched over the frames y (T, N, 3): part by part (Gauss–Seidel, as in Le & Deng's
    SSDR), the motion of part j minimises ``Σ_i ρ_i ||a_ij (R_j v_i + o_j) − q_i||²`` where q_i =
    y_i − (the skin's other parts) — a weighted rigid fit of v_i onto q_i / a_ij with weights
    ρ_i a_ij² (so the moments need ``ρ a q``, no division) — plus the part's anchors (P (K, 6, 3)
    points and Q (T, K, 6, 3) where the network's transform puts them, weight
    :data:`ANCHOR_WEIGHT` each), which hold a part its vertices do not pin down near the network's
    motion. ρ (T, N): the vertices' weights in the fit. The moments are taken about the anchors'
    centres (the part centre, and where the network moves it).
    Returns the new (r (T, K, 3, 3), off (T, K, 3)); parts no vertex uses keep theirs."""
    r, off = r.copy(), off.copy()
    n_frames, K = off.shape[:2]
    # vertex-major (N, T, …): a part's rows are gathered as contiguous blocks
    s = np.ascontiguousarray(np.swapaxes(_skin(v, r, off, idx, a), 0, 1))  # the skin now
    y_rows = np.ascontiguousarray(np.swapaxes(y, 0, 1))
    rho_rows = np.ascontiguousarray(rho.T)
    anchor_p, anchor_q = anchors
    used = a > 0
    for j in range(K):
        rows, slot = np.nonzero((idx == j) & used)
        if len(rows) == 0:
            continue
        aj, p = a[rows, slot], v[rows]
        p0, q0 = anchor_p[j].mean(0), anchor_q[:, j].mean(1)  # (3,), (T, 3)
        mine = _move(p, r[:, j], off[:, j])  # (n, T, 3)
        q = y_rows[rows] - s[rows] + aj[:, None, None] * mine
        z = rho_rows[rows] * aj[:, None]  # (n, T): the fit's weights ρ a² over a
        wts = z * aj[:, None]
        pc, qa, pa = p - p0, anchor_q[:, j] - q0[:, None], anchor_p[j] - p0
        W = wts.sum(0) + 6 * ANCHOR_WEIGHT
        sp = wts.T @ pc + ANCHOR_WEIGHT * pa.sum(0)
        zq = z[:, :, None] * q  # Σ wts · (q / a) terms
        sq = zq.sum(0) - (W - 6 * ANCHOR_WEIGHT)[:, None] * q0 + ANCHOR_WEIGHT * qa.sum(1)
        S = ((pc.T @ zq.reshape(len(rows), 3 * n_frames)).reshape(3, n_frames, 3).transpose(1, 0, 2)
             - (wts.T @ pc)[:, :, None] * q0[:, None, :] + ANCHOR_WEIGHT * np.einsum("ai,taj->tij", pa, qa))
        r_j, o_c = _kabsch(W, sp, sq, S)
        o_j = q0 + o_c - r_j @ p0
        s[rows] += aj[:, None, None] * (_move(p, r_j, o_j) - mine)
        r[:, j], off[:, j] = r_j, o_j
    return r, off


def _anchors(c, r, off, h) -> tuple[np.ndarray, np.ndarray]:
    """Each part's 6 anchor points, ±:data:`ANCHOR_RADIUS` · h along the axes from its centre
    (K, 6, 3), and where the parts' transforms (r, off) move them (T, K, 6, 3)."""
    e = np.concatenate([np.eye(3), -np.eye(3)]) * ANCHOR_RADIUS * h
    P = c[:, None, :] + e[None]
    return P, np.einsum("tkij,knj->tkni", r, P) + off[:, :, None]


def _minimax_weights(err: np.ndarray) -> np.ndarray:
    """(T, N) the vertices' weights in the next motion fit from their errors (T, N): the worst
    count most (iteratively reweighted least squares towards the largest error)."""
    return (err / max(float(err.mean()), 1e-300) + 1e-3) ** MINIMAX_POWER


@dataclass
class SkinFit:
    """What :func:`fit_skin` found.

    Attributes:
        parts: (N, k) int64 each vertex's parts; weights: (N, k) float64 (rows sum to 1, ≥ 0).
        rotations: (T, K, 3, 3), translations: (T, K, 3): the joints' transforms, about the part
            centres like the input's (``v ↦ R (v − C) + C + t``).
        errors: (N,) the largest distance over all T frames between the skin and the targets.
        motion_fitted: False where the fitted motions did no better than the weights alone
            (then the input transforms are returned).
    """

    parts: np.ndarray
    weights: np.ndarray
    rotations: np.ndarray
    translations: np.ndarray
    errors: np.ndarray
    motion_fitted: bool


def fit_skin(v, w, c, r, t, idx, w_top, reg: float = 1e-4, targets=None, rounds: int = ROUNDS) -> SkinFit:
    """Fit a k-influence skin and its joints' rigid motion together to reproduce the targets.

    A skinning decomposition in the manner of SSDR (Le & Deng 2012), started from the network:
    :func:`refit_weights` first (the weights for the network's transforms, on at most
    :data:`FIT_FRAMES` evenly spaced frames; a longer clip's :data:`WORST_FRAMES` frames that skin
    lands farthest on then join them), then ``rounds`` rounds of (1) every joint's rigid
    motion in every fitted frame for the current weights (:func:`_fit_motions`; the vertices
    weighted by their error squared relative to the mean, so the worst vertices pull hardest —
    the aim is the largest error, not the mean), (2) the weights for those motions, their parts
    chosen anew every :data:`SEARCH_EVERY` rounds (a vertex's parts and weights change only when
    they land it closer). The remaining frames of a longer animation start from the nearest fitted
    frame's correction of the network's motion (or the network's, where that lands closer: a cut),
    and those that then land farther than the worst fitted frame get :data:`BETWEEN_ROUNDS`
    motion rounds with the final weights (each keeping its best), in chunks of :data:`FIT_FRAMES`. A mesh of more than
    :data:`MOTION_VERTICES` vertices fits the motions on that many of them (spread evenly over its
    surface: :func:`_motion_vertices`), then every vertex's weights once for them. Each joint's motion is
    held near the network's by 6 anchor points where its vertices do not decide it (a part
    moving only a few vertices, or none: those keep the network's transform), and it remains a
    rotation and a translation (engines take no shear, and a rig should pose anew).
    The motions differ from the network's part transforms (the joints' animation is part of the
    fit); if the result lands no closer at its worst vertex and frame than the weights-only refit,
    that refit is returned instead (``motion_fitted`` False).

    Args: as :func:`refit_weights` (targets: optional (T, N, 3) meshes to reproduce, default the
    LBS with the full weights); rounds: 0 = the weights-only refit.
    Returns: a :class:`SkinFit`.
    """
    n_frames = len(t)
    off0 = _offsets(c, r, t)
    tg = _Targets(v, w, r, off0, targets)
    fit = fit_frames(n_frames)
    parts0, a0, _ = refit_weights(v, w, c, r[fit], t[fit], idx, w_top, reg,
                                  targets=None if targets is None else tg.at(fit).stack())
    ((err0, per),) = _errors(v, r, off0, tg, [(parts0, a0)])
    if rounds <= 0:
        return SkinFit(parts0, a0, r, t, err0, False)
    if n_frames > len(fit):  # a long clip: its worst frames join the evenly spaced ones
        others = np.setdiff1d(np.arange(n_frames), fit)
        fit = np.union1d(fit, others[np.argsort(-per[others], kind="stable")[:WORST_FRAMES]])
    h = max(float(np.ptp(v[:, 1])), 1e-12)
    anchor_p, anchor_q = _anchors(c, r, off0, h)
    searchable = bool((w_top > 0).all())
    sub = _motion_vertices(v)  # the vertices the motions are fitted on
    v_s, w_s = v[sub], w[sub]

    def rounds_on(frames, parts, a, choose: bool, start=None, n_rounds: int = rounds):
        """``n_rounds`` rounds on the frames and the vertices ``sub`` (parts, a: theirs): the
        motions (from ``start``, default the network's), then (choose) the weights; returns the
        best motions and weights of all the rounds, the start included (the reweighting does not
        promise to descend): with the weights fitted too (``choose``), the round whose worst
        vertex and frame lands closest; with the weights fixed, each frame its best motions, the
        rounds ended early once the worst of those bests has not come 0.1 % closer in
        :data:`STALE_ROUNDS` rounds."""
        y = tg.at(frames).stack()[:, sub]
        rf, of = (r[frames], off0[frames]) if start is None else start
        lam = _regulariser(v, len(frames), reg)
        best = None
        for i in range(n_rounds + 1):
            worst = np.linalg.norm(_skin(v_s, rf, of, parts, a) - y, axis=-1)
            per_frame = worst.max(1)
            if choose:
                if best is None or per_frame.max() < best[0].max():
                    best = per_frame, rf, of, parts, a
            elif best is None:
                best, stale = (per_frame, rf, of, parts, a), 0
            else:
                keep = best[0] <= per_frame
                stale = stale + 1 if np.minimum(best[0], per_frame).max() > (1 - 1e-3) * best[0].max() else 0
                best = (np.minimum(best[0], per_frame), np.where(keep[:, None, None, None], best[1], rf),
                        np.where(keep[:, None, None], best[2], of), parts, a)
            if i == n_rounds or (not choose and stale >= STALE_ROUNDS):
                return best[1:]
            rf, of = _fit_motions(v_s, parts, a, y, rf, of, (anchor_p, anchor_q[frames]), _minimax_weights(worst))
            if choose:
                parts, a = _choose_weights(v_s, w_s, y, rf, of, parts, a, lam,
                                           search=searchable and i % SEARCH_EVERY == SEARCH_EVERY - 1)

    r_out, off_out = r.copy(), off0.copy()
    r_out[fit], off_out[fit], parts_s, a_s = rounds_on(fit, parts0[sub], a0[sub], choose=True)
    parts, a = parts0.copy(), a0.copy()
    parts[sub], a[sub] = parts_s, a_s
    if len(sub) < len(v):  # every vertex's weights for the fitted motions (the fitted ones kept where best)
        parts, a = _choose_weights(v, w, tg.at(fit), r_out[fit], off_out[fit], parts, a,
                                   _regulariser(v, len(fit), reg), search=searchable)
    rest = np.setdiff1d(np.arange(n_frames), fit)
    # the other frames: the nearest fitted frame's correction of the network's motion carried
    # over (or the network's own where that lands closer: a cut in the clip), then, where a frame
    # still lands farther than the worst fitted frame, rounds of its motions for the final weights
    near = fit[np.abs(rest[:, None] - fit[None]).argmin(1)]
    turn = np.einsum("tkij,tklj->tkil", r_out[near], r[near])  # R_fit R_net^T at the nearest fitted frame
    carried_r = turn @ r[rest]
    carried_o = np.einsum("tkij,tkj->tki", turn, off0[rest] - off0[near]) + off_out[near]
    sub_skin = (parts[sub], a[sub])
    better, _, e_rest = _closer_per_frame(v_s, (r[rest], off0[rest]), (carried_r, carried_o), tg.at(rest),
                                          sub_skin, sub)
    r_out[rest] = np.where(better[:, None, None, None], carried_r, r[rest])
    off_out[rest] = np.where(better[:, None, None], carried_o, off0[rest])
    goal = _errors(v_s, r_out[fit], off_out[fit], tg.at(fit), [sub_skin], sub)[0][1].max()
    todo = rest[e_rest > goal]
    for start in range(0, len(todo), FIT_FRAMES):
        fr = todo[start:start + FIT_FRAMES]
        r_out[fr], off_out[fr], _, _ = rounds_on(fr, parts[sub], a[sub], False, (r_out[fr], off_out[fr]),
                                                 BETWEEN_ROUNDS)
    # per frame, the fitted motions only where they beat the network's (with the final weights)
    net, err, _ = _closer_per_frame(v, (r_out, off_out), (r, off0), tg, (parts, a))
    r_out[net], off_out[net] = r[net], off0[net]
    if err.max() >= err0.max():
        return SkinFit(parts0, a0, r, t, err0, False)
    t_out = off_out - c + np.einsum("tkij,kj->tki", r_out, c)
    return SkinFit(parts, a, r_out, t_out, err, True)


def _motion_vertices(v: np.ndarray) -> np.ndarray:
    """The vertices the joints' motions are fitted on: all of them up to
    :data:`MOTION_VERTICES`; beyond, an even spread over the surface — the first vertex of each
    occupied cell of a cubic grid whose cell is sized to leave between 0.8 and 1 times that many
    cells (the motions are K · T rigid fits: a few thousand vertices decide them; every vertex's
    weights are fitted afterwards). Even in space, not in index or in error: a mesh's detail
    (hands, face, a kitbashed piece) is dense in vertices, and a subset that follows the density
    or the weights-only fit's worst vertices leaves the large parts' motions to a few (the 24k-vertex
    Mesh2Motion human's walk: 3.21 % → 1.13 % at the worst vertex, docs/export.md)."""
    n = len(v)
    if n <= MOTION_VERTICES:
        return np.arange(n)
    lo = v.min(0)
    size = max(float(np.ptp(v, axis=0).max()), 1e-12) / 10
    best = None
    for _ in range(40):
        _, first = np.unique(np.floor((v - lo) / size).astype(np.int64), axis=0, return_index=True)
        if len(first) <= MOTION_VERTICES and (best is None or len(first) > len(best)):
            best = first
        if 0.8 * MOTION_VERTICES <= len(first) <= MOTION_VERTICES:
            break
        size *= (len(first) / (0.9 * MOTION_VERTICES)) ** 0.5  # occupied cells of a surface ∝ size⁻²
    return np.sort(best) if best is not None else np.linspace(0, n - 1, MOTION_VERTICES).round().astype(np.int64)
