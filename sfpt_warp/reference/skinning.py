"""Plain-torch LBS about part centres (oracle and benchmark baseline for ``sfpt_warp.ops.lbs``)."""

from __future__ import annotations

import torch

from ._masks import batched_weights, valid_mask
from .rotations import quat_to_matrix


def lbs(rest: torch.Tensor, weights: torch.Tensor, centres: torch.Tensor, rotations: torch.Tensor,
        translations: torch.Tensor, n_verts: torch.Tensor | None = None) -> torch.Tensor:  # fmt: skip
    """Posed vertices (B, N, 3): v'_i = Σ_k w_ik (R_k (v̄_i − C_k) + C_k + t_k); padded rows 0.

    rest (B, N, 3); weights (N, K) or (B, N, K); centres, translations (B, K, 3);
    rotations (B, K, 3, 3) matrices or (B, K, 4) unit quaternions xyzw; n_verts (B,) or None.
    """
    B, N, _ = rest.shape
    R = quat_to_matrix(rotations) if rotations.shape[-1] == 4 else rotations
    w = batched_weights(weights, B)
    local = rest[:, :, None, :] - centres[:, None, :, :]  # (B, N, K, 3)
    per_part = torch.einsum("bkij,bnkj->bnki", R, local) + (centres + translations)[:, None]
    out = torch.einsum("bnk,bnki->bni", w, per_part)
    mask = valid_mask(n_verts, B, N, rest.device)
    return out * mask[..., None].to(out.dtype)


def topk_weights(weights: torch.Tensor, k: int, renormalise: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """The k largest weights of each vertex: (part_idx int32, weights), each (..., N, k).

    weights (N, K) or (B, N, K). With ``renormalise`` the k kept weights of a row are rescaled
    to the row's original sum (rows on the simplex stay on it). Compute it once per character
    (torch.topk costs more than a dense LBS) and reuse it for every frame.
    """
    k = min(int(k), weights.shape[-1])
    w, idx = weights.topk(k, dim=-1)
    if renormalise:
        w = w * (weights.sum(-1, keepdim=True) / w.sum(-1, keepdim=True).clamp_min(torch.finfo(w.dtype).tiny))
    return idx.to(torch.int32), w


def lbs_sparse(rest: torch.Tensor, part_idx: torch.Tensor, weights: torch.Tensor, centres: torch.Tensor,
               rotations: torch.Tensor, translations: torch.Tensor,
               n_verts: torch.Tensor | None = None) -> torch.Tensor:  # fmt: skip
    """LBS with k influences per vertex (part_idx, weights (N, k) or (B, N, k)): :func:`lbs` with the
    dense weights that are w_ij at (i, part_idx[i, j]) and 0 elsewhere (duplicates add up)."""
    B, N, _ = rest.shape
    n_parts = centres.shape[1]
    w = batched_weights(weights, B)
    idx = batched_weights(part_idx, B).long()
    dense = torch.zeros(B, N, n_parts, dtype=w.dtype, device=w.device).scatter_add(-1, idx, w)
    return lbs(rest, dense, centres, rotations, translations, n_verts)
