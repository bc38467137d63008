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
