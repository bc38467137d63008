"""Torch op: edge-length losses on the Warp kernels of ``sfpt_kernels.edges``."""

from __future__ import annotations

import torch

from sfpt_kernels import edges as K

from ._bridge import (checks_are_free, check_same, counts_or_none, counts_view, debug_checks, needs_grad,
                      once_differentiable, to_view, warp_stream)  # fmt: skip
from ._checks import check_shape

_OP = "edge_length_loss"
_REDUCTIONS = ("none", "mean", "sum")
_BAD_EDGES = f"{_OP}: edges hold vertex indices outside [0, {{n}}) (N = number of vertices)"


def _forward(pred, rest, edges, n_edges, squared: bool):
    """Per-edge residuals (B, E): 1 launch. On CPU (or with debug checks) the kernel's out-of-range
    flag is read back and raises ValueError; elsewhere such edges give 0 and no gradient."""
    out = torch.empty(pred.shape[0], edges.shape[1], device=pred.device, dtype=pred.dtype)
    bad = torch.zeros(1, dtype=torch.int32, device=pred.device) if checks_are_free(pred) else None
    K.edge_residual_forward(to_view(pred, "vec3"), to_view(rest, "vec3"), to_view(edges),
                            counts_view(n_edges, pred.device), squared, to_view(out),
                            None if bad is None else to_view(bad), stream=warp_stream(pred.device))  # fmt: skip
    if bad is not None and int(bad[0]):  # CPU: free; CUDA: only with debug checks (a sync)
        raise ValueError(_BAD_EDGES.format(n=pred.shape[1]))
    return out


class _EdgeResiduals(torch.autograd.Function):
    @staticmethod
    def forward(ctx, pred, rest, edges, n_edges, squared: bool):
        out = _forward(pred, rest, edges, n_edges, squared)
        ctx.save_for_backward(pred, rest, edges, n_edges)
        ctx.squared = squared
        return out

    @staticmethod
    @once_differentiable(f"sfpt_warp.ops.{_OP}")
    def backward(ctx, grad_out):
        pred, rest, edges, n_edges = ctx.saved_tensors
        adj_p = torch.zeros_like(pred) if ctx.needs_input_grad[0] else None
        adj_r = torch.zeros_like(rest) if ctx.needs_input_grad[1] else None
        K.edge_residual_backward(
            to_view(grad_out.contiguous()), to_view(pred, "vec3"), to_view(rest, "vec3"), to_view(edges),
            counts_view(n_edges, pred.device), ctx.squared,
            None if adj_p is None else to_view(adj_p, "vec3"), None if adj_r is None else to_view(adj_r, "vec3"),
            stream=warp_stream(pred.device),
        )  # fmt: skip
        return adj_p, adj_r, None, None, None


def _host_check_edges(e3: torch.Tensor, n_edges: torch.Tensor | None, n: int) -> None:
    """Raise ValueError if a valid edge of ``e3`` (1|B, E, 2) has an index outside [0, n).

    Used where the edges live on the CPU but the op runs on CUDA (checking them there costs no
    sync); ``n_edges`` (B,) or None (all valid), on the CPU.
    """
    bad = (e3 < 0) | (e3 >= n)
    bad = bad.any(-1)
    if n_edges is not None:
        counts = n_edges if e3.shape[0] == n_edges.shape[0] else n_edges.max(dim=0, keepdim=True).values
        bad &= torch.arange(e3.shape[1])[None, :] < counts[:, None]
    if bool(bad.any()):
        raise ValueError(_BAD_EDGES.format(n=n))


def _check_edges(edges, n_edges, batch: int, n: int, device: torch.device) -> torch.Tensor:
    """Edges as a contiguous int32/int64 (1|B, E, 2) tensor on ``device``.

    Index ranges are checked where that is free of a device sync: by the kernel on CPU, here on
    the host for CPU edges going to a CUDA op (with CPU or no counts), by the kernel with debug
    checks on. Elsewhere an out-of-range valid edge gives residual 0 and no gradient.
    """
    if not isinstance(edges, torch.Tensor) or edges.dim() not in (2, 3) or edges.shape[-1] != 2:
        got = tuple(edges.shape) if isinstance(edges, torch.Tensor) else type(edges).__name__
        raise ValueError(f"{_OP}: edges must have shape (E, 2) or (B, E, 2), got {got}")
    if edges.dtype not in (torch.int32, torch.int64):
        raise ValueError(f"{_OP}: edges must be int32 or int64, got {edges.dtype}")
    e3 = edges.unsqueeze(0) if edges.dim() == 2 else edges
    if e3.shape[0] not in (1, batch):
        raise ValueError(f"{_OP}: edges batch size {e3.shape[0]} does not match B={batch}")
    if device.type != "cpu" and e3.device.type == "cpu" and not debug_checks():
        if n_edges is None or n_edges.device.type == "cpu":
            _host_check_edges(e3, n_edges, n)
    return e3.to(device).contiguous()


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
    n_given = torch.as_tensor(n_edges) if n_edges is not None else None
    n = counts_or_none(n_given, B, n_e, pred.device, f"{_OP}: n_edges")
    e3 = _check_edges(edges, n_given, B, N, pred.device)
    args = (pred.contiguous(), rest.contiguous(), e3, n, bool(squared))
    per_edge = _EdgeResiduals.apply(*args) if needs_grad(pred, rest) else _forward(*args)
    if reduction == "none":
        return per_edge
    total = per_edge.sum()
    if reduction == "sum":
        return total
    if n is None:
        return total / max(B * n_e, 1)
    return total / n.sum().clamp(min=1).to(total.dtype)
