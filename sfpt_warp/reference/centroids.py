"""Plain-torch part centroids (oracle and benchmark baseline for ``sfpt_warp.ops.part_centroids``)."""

from __future__ import annotations

import torch

from ._masks import batched_weights, valid_mask

EPS = 1e-6


def part_centroids(verts: torch.Tensor, weights: torch.Tensor, n_verts: torch.Tensor | None = None,
                   eps: float = EPS) -> torch.Tensor:  # fmt: skip
    """Part centres C (B, K, 3) = (Σ_i w_ik v_i + ε m) / (Σ_i w_ik + ε) over valid vertices.

    verts (B, N, 3); weights (N, K) or (B, N, K); n_verts (B,) or None (all valid);
    m = mean of the valid vertices of each mesh (0 for a mesh without vertices).
    """
    B, N, _ = verts.shape
    mask = valid_mask(n_verts, B, N, verts.device).to(verts.dtype)  # (B, N)
    w = batched_weights(weights, B) * mask[..., None]  # (B, N, K)
    count = mask.sum(1).clamp(min=1)  # (B,)
    mean = (verts * mask[..., None]).sum(1) / count[:, None]  # (B, 3)
    num = torch.einsum("bnk,bnj->bkj", w, verts) + eps * mean[:, None, :]
    return num / (w.sum(1) + eps)[..., None]
