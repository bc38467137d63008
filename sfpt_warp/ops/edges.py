"""Torch op: edge-length losses on the Warp kernels of ``sfpt_kernels.edges``."""

from __future__ import annotations

import torch

from sfpt_kernels import edges as K

from ._bridge import check_same, counts_or_full, launch_scope, once_differentiable, to_warp
from ._checks import check_shape

_OP = "edge_length_loss"
_REDUCTIONS = ("none", "mean", "sum")


class _EdgeResiduals(torch.autograd.Function):
    @staticmethod
    def forward(ctx, pred, rest, edges, n_edges, squared: bool):
        out = torch.empty(pred.shape[0], edges.shape[1], device=pred.device, dtype=pred.dtype)
        with launch_scope(pred):
            K.edge_residual_forward(to_warp(pred, "vec3"), to_warp(rest, "vec3"), to_warp(edges),
                                    to_warp(n_edges), squared, to_warp(out))  # fmt: skip
        ctx.save_for_backward(pred, rest, edges, n_edges)
        ctx.squared = squared
        return out

    @staticmethod
    @once_differentiable(f"sfpt_warp.ops.{_OP}")
    def backward(ctx, grad_out):
        pred, rest, edges, n_edges = ctx.saved_tensors
        adj_p = torch.zeros_like(pred) if ctx.needs_input_grad[0] else None
        adj_r = torch.zeros_like(rest) if ctx.needs_input_grad[1] else None
        with launch_scope(pred):
            K.edge_residual_backward(
                to_warp(grad_out.contiguous()), to_warp(pred, "vec3"), to_warp(rest, "vec3"), to_warp(edges),
                to_warp(n_edges), ctx.squared,
                None if adj_p is None else to_warp(adj_p, "vec3"), None if adj_r is None else to_warp(adj_r, "vec3"),
            )  # fmt: skip
        return adj_p, adj_r, None, None, None


def _check_edges(edges: torch.Tensor, n_edges: torch.Tensor, batch: int, n: int, device) -> torch.Tensor:
    """Edges as a contiguous int32 (1|B, E, 2) tensor on ``device``; valid indices must be in [0, N)."""
    if not isinstance(edges, torch.Tensor) or edges.dim() not in (2, 3) or edges.shape[-1] != 2:
        got = tuple(edges.shape) if isinstance(edges, torch.Tensor) else type(edges).__name__
        raise ValueError(f"{_OP}: edges must have shape (E, 2) or (B, E, 2), got {got}")
    if edges.dtype not in (torch.int32, torch.int64):
        raise ValueError(f"{_OP}: edges must be int32 or int64, got {edges.dtype}")
    e3 = edges.unsqueeze(0) if edges.dim() == 2 else edges
    if e3.shape[0] not in (1, batch):
        raise ValueError(f"{_OP}: edges batch size {e3.shape[0]} does not match B={batch}")
    e3 = e3.to(device)
    counts = n_edges if e3.shape[0] == batch else n_edges.max(dim=0, keepdim=True).values
    valid = torch.arange(e3.shape[1], device=device)[None, :] < counts[:, None]
    bad = ((e3 < 0) | (e3 >= n)).any(-1) & valid
    if bool(bad.any()):
        raise ValueError(f"{_OP}: edges hold vertex indices outside [0, {n}) (N = number of vertices)")
    return e3.to(torch.int32).contiguous()


def edge_length_loss(pred: torch.Tensor, rest: torch.Tensor, edges: torch.Tensor,
                     n_edges: torch.Tensor | None = None, squared: bool = False,
                     reduction: str = "none") -> torch.Tensor:  # fmt: skip
    """Edge-length residuals | len(x̂_i − x̂_j) − len(x_i − x_j) |, len = ‖·‖ or ‖·‖² (``squared``).

    pred, rest (B, N, 3) float32/float64 on one device; edges (E, 2) shared or (B, E, 2), int32 or
    int64; n_edges (B,) or None (all E valid). reduction: 'none' -> (B, E), padded edges 0;
    'mean' -> mean over the valid edges of the batch; 'sum' -> their sum. Differentiable (first
    order) w.r.t. pred and rest; the gradient of a zero-length edge's length is taken as 0.
    """
    if reduction not in _REDUCTIONS:
        raise ValueError(f"{_OP}: reduction must be one of {_REDUCTIONS}, got {reduction!r}")
    check_shape(_OP, "pred", pred, (None, None, 3))
    check_shape(_OP, "rest", rest, tuple(pred.shape))
    check_same({"pred": pred, "rest": rest}, _OP)
    B, N, _ = pred.shape
    n_e = edges.shape[-2] if isinstance(edges, torch.Tensor) and edges.dim() >= 2 else 0
    n = counts_or_full(n_edges, B, n_e, pred.device, f"{_OP}: n_edges")
    e3 = _check_edges(edges, n, B, N, pred.device)
    per_edge = _EdgeResiduals.apply(pred.contiguous(), rest.contiguous(), e3, n, bool(squared))
    if reduction == "none":
        return per_edge
    total = per_edge.sum()
    if reduction == "sum":
        return total
    return total / n.sum().clamp(min=1).to(total.dtype)
