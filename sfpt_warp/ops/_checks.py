"""Argument checks shared by the ops (clear ValueErrors naming the op and the argument)."""

from __future__ import annotations

import torch


def check_shape(op: str, name: str, t: torch.Tensor, shape: tuple) -> None:
    """Raise ValueError unless ``t.shape`` matches ``shape`` (None entries match any size)."""
    if not isinstance(t, torch.Tensor):
        raise ValueError(f"{op}: {name} must be a torch.Tensor, got {type(t).__name__}")
    ok = t.dim() == len(shape) and all(s is None or s == d for s, d in zip(shape, t.shape))
    if not ok:
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{op}: {name} must have shape {want}, got {tuple(t.shape)}")


def weights_3d(op: str, weights: torch.Tensor, batch: int, n: int) -> torch.Tensor:
    """Weights (N, K) or (B, N, K) as a contiguous (1, N, K) or (B, N, K) tensor."""
    if not isinstance(weights, torch.Tensor) or weights.dim() not in (2, 3):
        got = tuple(weights.shape) if isinstance(weights, torch.Tensor) else type(weights).__name__
        raise ValueError(f"{op}: weights must have shape (N, K) or (B, N, K), got {got}")
    expected = (n,) if weights.dim() == 2 else (batch, n)
    if tuple(weights.shape[:-1]) != expected:
        raise ValueError(f"{op}: weights of shape {tuple(weights.shape)} do not match B={batch}, N={n}")
    w3 = weights.unsqueeze(0) if weights.dim() == 2 else weights
    if w3.shape[2] < 1:
        raise ValueError(f"{op}: weights need at least one part (K >= 1)")
    return w3.contiguous()
