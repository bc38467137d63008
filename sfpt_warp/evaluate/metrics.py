"""Evaluation metrics for pose transfer, in numpy (float64 internally).

All meshes are in network space (docs/conventions.md): +Y up, +Z front, the target normalised
by its rest mesh (height 1). Distances are reported in **% of the target's rest height**
(``100 * d / h``), with ``h`` measured from the target rest mesh (its Y extent) rather than
assumed to be 1. Inputs may be numpy arrays or torch tensors (moved to the CPU).

Per case:
    * :func:`pmd` -- point-wise mesh distance (mean L2, % of height), optionally centred.
    * :func:`pmd_squared` -- the NPT variant (mean squared distance, (% of height)^2).
    * :func:`edge_length_change` -- mean relative edge-length change vs the rest mesh.
Over a set of characters:
    * :func:`semantic_consistency` -- Pred->GT and GT->Pred part consistency (SFPT paper).
Over a sequence:
    * :func:`jitter` -- mean acceleration error vs ground truth and raw acceleration magnitudes.
Aggregation:
    * :func:`summarize` -- mean / median / std / count of per-case values.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence

import numpy as np

from sfpt_warp.errors import InputError


def _np(x, name: str) -> np.ndarray:
    """Any array-like (numpy, torch, list) -> float64 numpy array."""
    if hasattr(x, "detach"):  # torch tensor, any device
        x = x.detach().cpu().numpy()
    a = np.asarray(x, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name} contains NaN or infinite values")
    return a


def _check_verts(a: np.ndarray, name: str, n: int | None = None) -> None:
    if a.ndim != 2 or a.shape[1] != 3:
        raise InputError(f"{name} must have shape (N, 3), got {a.shape}")
    if n is not None and a.shape[0] != n:
        raise InputError(f"{name} has {a.shape[0]} vertices, expected {n} (same vertex order)")


def rest_height(rest) -> float:
    """Height of a rest mesh: its Y extent ``max(y) - min(y)`` (> 0), in the mesh's units.

    Args:
        rest: (N, 3) rest vertices, +Y up.
    Raises:
        InputError: empty mesh or zero height.
    """
    r = _np(rest, "rest")
    _check_verts(r, "rest")
    if r.shape[0] == 0:
        raise InputError("rest mesh has no vertices")
    h = float(r[:, 1].max() - r[:, 1].min())
    if not h > 0:
        raise InputError("rest mesh has zero height (Y extent); cannot express distances in % of height")
    return h


def _distances(pred, gt, centred: bool) -> np.ndarray:
    """Per-vertex L2 distances ``||p_i - g_i||`` (N,), after subtracting each mesh's mean if centred."""
    p, g = _np(pred, "prediction"), _np(gt, "ground truth")
    _check_verts(g, "ground truth")
    _check_verts(p, "prediction", g.shape[0])
    if centred:
        p = p - p.mean(axis=0)
        g = g - g.mean(axis=0)
    return np.linalg.norm(p - g, axis=1)


def pmd(pred, gt, rest, centred: bool = False) -> float:
    """Point-wise mesh distance in % of the target's rest height.

    ``PMD = 100 / h * (1/N) * sum_i ||p_i - g_i||_2``, ``h`` = :func:`rest_height` of ``rest``.
    Centred: ``p_i`` and ``g_i`` are replaced by ``p_i - mean(p)`` and ``g_i - mean(g)`` (a pure
    translation of the prediction then scores 0).

    Args:
        pred: (N, 3) predicted target vertices.
        gt: (N, 3) ground-truth target vertices, same vertex order.
        rest: (Nr, 3) the target's rest mesh (only its height is used).
        centred: subtract each mesh's vertex mean first.
    Returns:
        PMD in % of height (a mesh of height 1 off by 0.01 everywhere scores 1.0).
    """
    d = _distances(pred, gt, centred)
    return float(100.0 * d.mean() / rest_height(rest))


def pmd_squared(pred, gt, rest, centred: bool = False) -> float:
    """NPT-style PMD: mean squared distance, in (% of height)^2.

    ``PMD2 = (1/N) * sum_i (100 * ||p_i - g_i|| / h)^2`` -- i.e. the mean squared distance on a
    height-1 mesh times 10^4. Note ``PMD2 >= PMD^2`` (Jensen), equality iff all distances equal.

    Args: as :func:`pmd`.
    Returns:
        mean squared distance in (% of height)^2.
    """
    d = _distances(pred, gt, centred)
    return float(np.mean((100.0 * d / rest_height(rest)) ** 2))


def edge_length_change(verts, rest, edges, eps: float = 1e-12) -> float:
    """Mean relative edge-length change of a mesh vs its rest mesh.

    ``E = (1/|E|) * sum_{(i,j)} | ||v_i - v_j|| - ||r_i - r_j|| | / ||r_i - r_j||`` over the edges
    whose rest length exceeds ``eps`` (zero-length rest edges are skipped). A rigid motion scores 0;
    a uniform scale by ``s`` scores ``|s - 1|``. Unitless fraction (x100 for %).

    Args:
        verts: (N, 3) posed vertices (prediction or ground truth).
        rest: (N, 3) rest vertices, same order.
        edges: (E, 2) integer undirected edges (e.g. ``sfpt_warp.mesh.topology.unique_edges``).
    Returns:
        the mean relative change, or NaN when no edge has a positive rest length.
    """
    v, r = _np(verts, "vertices"), _np(rest, "rest")
    _check_verts(r, "rest")
    _check_verts(v, "vertices", r.shape[0])
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    if e.size and (e.min() < 0 or e.max() >= r.shape[0]):
        raise InputError(f"edge index out of range [0, {r.shape[0]})")
    l0 = np.linalg.norm(r[e[:, 0]] - r[e[:, 1]], axis=1)
    l1 = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
    ok = l0 > eps
    if not ok.any():
        return float("nan")
    return float(np.mean(np.abs(l1[ok] - l0[ok]) / l0[ok]))


def jitter(pred_seq, gt_seq, rest) -> dict[str, float]:
    """Temporal jitter of a predicted sequence against its ground truth.

    With the discrete acceleration ``a_t = x_{t+1} - 2 x_t + x_{t-1}`` (per vertex, t = 1..T-2):
        * ``acc_error = 100/h * mean_{t,i} || a_t^pred - a_t^gt ||``
        * ``acc_pred  = 100/h * mean_{t,i} || a_t^pred ||`` (raw jitter of the prediction)
        * ``acc_gt    = 100/h * mean_{t,i} || a_t^gt ||``   (what the motion itself has)
    all in % of the target's rest height per frame^2 (frames, not seconds: multiply by fps^2 for
    per s^2). A constant-velocity error (e.g. a drifting offset) scores acc_error = 0.

    Args:
        pred_seq: (T, N, 3) predicted target vertices per frame, T >= 3, consecutive frames.
        gt_seq: (T, N, 3) ground truth.
        rest: (N, 3) the target's rest mesh (its height).
    """
    p, g = _np(pred_seq, "predicted sequence"), _np(gt_seq, "ground-truth sequence")
    if g.ndim != 3 or g.shape[2] != 3:
        raise InputError(f"ground-truth sequence must have shape (T, N, 3), got {g.shape}")
    if p.shape != g.shape:
        raise InputError(f"predicted sequence shape {p.shape} != ground truth {g.shape}")
    if g.shape[0] < 3:
        raise InputError(f"jitter needs at least 3 frames, got {g.shape[0]}")
    h = rest_height(rest)

    def acc(x):
        return x[2:] - 2.0 * x[1:-1] + x[:-2]

    ap, ag = acc(p), acc(g)
    s = 100.0 / h
    return {
        "acc_error": float(s * np.linalg.norm(ap - ag, axis=2).mean()),
        "acc_pred": float(s * np.linalg.norm(ap, axis=2).mean()),
        "acc_gt": float(s * np.linalg.norm(ag, axis=2).mean()),
    }


def labels_from_weights(weights) -> np.ndarray:
    """Hard part labels: ``argmax_k w_ik`` per vertex. (N, K) -> (N,) int64 (ties: lowest k)."""
    w = _np(weights, "weights")
    if w.ndim != 2 or w.shape[1] == 0:
        raise InputError(f"weights must have shape (N, K), got {w.shape}")
    return np.argmax(w, axis=1).astype(np.int64)


def _correlations(a: np.ndarray, b: np.ndarray) -> dict[int, int]:
    """For each label k of ``a``: the label of ``b`` it overlaps most (most shared vertices).

    Ties go to the lowest label of ``b``. Vertices with a negative label in either are ignored.
    """
    ok = (a >= 0) & (b >= 0)
    a, b = a[ok], b[ok]
    if a.size == 0:
        return {}
    ua, ia = np.unique(a, return_inverse=True)
    ub, ib = np.unique(b, return_inverse=True)
    table = np.zeros((ua.size, ub.size), dtype=np.int64)
    np.add.at(table, (ia, ib), 1)
    best = np.argmax(table, axis=1)  # first max = lowest label of b
    return {int(k): int(ub[j]) for k, j in zip(ua, best)}


def _consistency(a_list: Sequence[np.ndarray], b_list: Sequence[np.ndarray]) -> tuple[float, int]:
    """Consistency of label space ``a`` against ``b`` over characters; returns (score, n_parts).

    For every character c and every part k of ``a`` present in c: ``corr_c(k)`` = the part of ``b``
    that k overlaps most in c. ``score_k = max_g #{c : corr_c(k) = g} / #{c : k present in c}``.
    The result is the mean of ``score_k`` over the parts present in at least one character.
    """
    per_part: dict[int, list[int]] = {}
    for a, b in zip(a_list, b_list):
        for k, g in _correlations(a, b).items():
            per_part.setdefault(k, []).append(g)
    if not per_part:
        return float("nan"), 0
    scores = [Counter(gs).most_common(1)[0][1] / len(gs) for gs in per_part.values()]
    return float(np.mean(scores)), len(scores)


def semantic_consistency(pred_labels: Sequence, gt_labels: Sequence) -> dict[str, float]:
    """Semantic consistency of predicted parts across characters (SFPT paper, Mixamo table).

    Each character c has per-vertex predicted labels (argmax of predicted weights, see
    :func:`labels_from_weights`) and ground-truth labels, all characters sharing one ground-truth
    label space. A predicted part k *correlates* in c with the ground-truth part it overlaps most.

    ``Pred->GT = mean_k  max_g #{c : corr_c(k) = g} / #{c : k non-empty in c}``

    GT->Pred is the same with the roles of predicted and ground-truth labels swapped.
    Choices (not fixed by the paper): a part is only counted in the characters where it is
    non-empty (has at least one labelled vertex), and parts empty in every character are left out
    of the mean; vertices with a negative label (-1 = none) in either labelling are ignored;
    overlap ties go to the lowest label id. The score is invariant to renaming (permuting) either
    label space, and is 1.0 when every part maps to the same counterpart in every character.

    Args:
        pred_labels: per character, (N_c,) integer predicted labels.
        gt_labels: per character, (N_c,) integer ground-truth labels (same vertex order).
    Returns:
        dict with ``pred_to_gt``, ``gt_to_pred`` (in [0, 1], NaN if nothing labelled),
        ``n_characters``, ``n_pred_parts``, ``n_gt_parts``.
    """
    if len(pred_labels) != len(gt_labels):
        raise InputError(f"{len(pred_labels)} predicted labellings vs {len(gt_labels)} ground-truth ones")
    ps, gs = [], []
    for c, (p, g) in enumerate(zip(pred_labels, gt_labels)):
        p = np.asarray(p.detach().cpu() if hasattr(p, "detach") else p).astype(np.int64).ravel()
        g = np.asarray(g.detach().cpu() if hasattr(g, "detach") else g).astype(np.int64).ravel()
        if p.shape != g.shape:
            raise InputError(f"character {c}: {p.size} predicted labels vs {g.size} ground-truth labels")
        ps.append(p)
        gs.append(g)
    p2g, n_p = _consistency(ps, gs)
    g2p, n_g = _consistency(gs, ps)
    return {"pred_to_gt": p2g, "gt_to_pred": g2p, "n_characters": len(ps),
            "n_pred_parts": n_p, "n_gt_parts": n_g}


def summarize(values) -> dict[str, float]:
    """Mean, median, std and count of per-case values (NaNs dropped; all NaN if none left)."""
    v = np.asarray(list(values), dtype=np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"mean": float("nan"), "median": float("nan"), "std": float("nan"), "count": 0}
    return {"mean": float(v.mean()), "median": float(np.median(v)), "std": float(v.std()),
            "count": int(v.size)}
