"""Weighted per-part Procrustes in plain torch: the forward oracle of ``sfpt_warp.ops.weighted_procrustes``.

Same maths as ``sfpt_kernels.procrustes`` (see docs/procrustes.md); the part centres are
:func:`sfpt_warp.reference.centroids.part_centroids` (the centroid op's definition). Autograd
works through it, but ``torch.linalg.svd``'s backward divides by ``s_i^2 - s_j^2`` and is
unstable (inf/NaN) for repeated singular values (isotropic or axisymmetric parts, identity
covariance): use it as a forward oracle; the Warp op's gradients are checked by finite
differences instead.
"""

from __future__ import annotations

import torch

from ._masks import batched_weights, valid_mask
from .centroids import EPS, part_centroids


def part_weights(weights: torch.Tensor, batch: int, hard: bool) -> torch.Tensor:
    """(B, N, K) weights: a shared (N, K) broadcast, replaced by the one-hot first argmax if ``hard``."""
    if hard:
        weights = torch.nn.functional.one_hot(weights.argmax(dim=-1), weights.shape[-1]).to(weights.dtype)
    return batched_weights(weights, batch)


def proper_polar(h: torch.Tensor) -> torch.Tensor:
    """Rotation (det +1) maximising tr(R^T H) for H (..., 3, 3): ``U diag(1, 1, det(U V^T)) V^T``."""
    u, _, vh = torch.linalg.svd(h)
    d = torch.linalg.det(u @ vh)
    ones = torch.ones_like(d)
    return u @ torch.diag_embed(torch.stack([ones, ones, d], dim=-1)) @ vh


def weighted_procrustes(
    X: torch.Tensor,
    Y: torch.Tensor,
    weights: torch.Tensor,
    n_verts: torch.Tensor | None = None,
    hard: bool = False,
    return_centres: bool = False,
    eps: float = EPS,
):
    """Per-part rotations and translations with ``Y_i ~ R_k (X_i - cX_k) + cX_k + t_k``.

    Args:
        X, Y: (B, N, 3) source and target points (padded; rows ``i >= n_verts[b]`` ignored).
        weights: (N, K) or (B, N, K) soft part weights.
        n_verts: (B,) valid rows per mesh, or None (all valid).
        hard: use the one-hot argmax of the weights.
        return_centres: also return the source part centres cX (B, K, 3).

    Returns:
        rotations (B, K, 3, 3) proper, translations (B, K, 3) = cY - cX[, centres (B, K, 3)].
    """
    batch, n, _ = X.shape
    w = part_weights(weights, batch, hard)
    cx = part_centroids(X, w, n_verts, eps)  # the centroid op's definition, shared
    cy = part_centroids(Y, w, n_verts, eps)
    w = w * valid_mask(n_verts, batch, n, X.device).to(X.dtype)[..., None]
    dx = X[:, :, None, :] - cx[:, None, :, :]  # (B, N, K, 3)
    dy = Y[:, :, None, :] - cy[:, None, :, :]
    h = torch.einsum("bnk,bnki,bnkj->bkij", w, dy, dx)
    rotations = proper_polar(h)
    translations = cy - cx
    if return_centres:
        return rotations, translations, cx
    return rotations, translations
