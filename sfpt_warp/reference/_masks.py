"""Padding masks shared by the plain-torch references."""

from __future__ import annotations

import torch


def valid_mask(counts: torch.Tensor | None, batch: int, size: int, device: torch.device) -> torch.Tensor:
    """Boolean mask (B, size): True where index < counts[b] (all True when counts is None)."""
    if counts is None:
        return torch.ones(batch, size, dtype=torch.bool, device=device)
    counts = torch.as_tensor(counts, device=device)
    return torch.arange(size, device=device)[None, :] < counts.reshape(batch, 1)


def batched_weights(weights: torch.Tensor, batch: int) -> torch.Tensor:
    """Weights (N, K) or (B, N, K) as (B, N, K) (a broadcast view, no copy)."""
    if weights.dim() == 2:
        return weights.unsqueeze(0).expand(batch, *weights.shape)
    return weights
