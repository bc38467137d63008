"""Plain-torch edge-length losses (oracle and baseline for ``sfpt_warp.ops.edge_length_loss``)."""

from __future__ import annotations

import torch

from ._masks import valid_mask


def _lengths(x: torch.Tensor, edges: torch.Tensor, squared: bool) -> torch.Tensor:
    """Edge lengths (B, E) (or squared lengths) of x (B, N, 3) for edges (B, E, 2)."""
    xi = torch.gather(x, 1, edges[..., 0:1].expand(-1, -1, 3))
    xj = torch.gather(x, 1, edges[..., 1:2].expand(-1, -1, 3))
    sq = ((xi - xj) ** 2).sum(-1)
    if squared:
        return sq
    # safe norm: gradient 0 (not NaN) at zero-length edges
    nonzero = sq > 0
    return torch.where(nonzero, torch.sqrt(torch.where(nonzero, sq, torch.ones_like(sq))), torch.zeros_like(sq))


def edge_length_loss(pred: torch.Tensor, rest: torch.Tensor, edges: torch.Tensor,
                     n_edges: torch.Tensor | None = None, squared: bool = False,
                     reduction: str = "none") -> torch.Tensor:  # fmt: skip
    """Per-edge | len(x̂_i − x̂_j) − len(x_i − x_j) | with len = ‖·‖ (or ‖·‖² if ``squared``).

    pred, rest (B, N, 3); edges (E, 2) or (B, E, 2) integer; n_edges (B,) or None.
    reduction: 'none' -> (B, E) with padded edges 0; 'mean' -> mean over valid edges;
    'sum' -> sum over valid edges.
    """
    B = pred.shape[0]
    edges = torch.as_tensor(edges).to(device=pred.device, dtype=torch.long)  # edges may live on another device
    if edges.dim() == 2:
        edges = edges.unsqueeze(0).expand(B, -1, -1)
    mask = valid_mask(n_edges, B, edges.shape[1], pred.device)
    edges = torch.where(mask[..., None], edges, torch.zeros_like(edges))
    res = (_lengths(pred, edges, squared) - _lengths(rest, edges, squared)).abs() * mask.to(pred.dtype)
    if reduction == "none":
        return res
    if reduction == "sum":
        return res.sum()
    if reduction == "mean":
        return res.sum() / mask.sum().clamp(min=1).to(res.dtype)
    raise ValueError(f"reduction must be 'none', 'mean' or 'sum', got {reduction!r}")
