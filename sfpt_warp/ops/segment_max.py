"""Torch op: EdgeConv's max aggregation on the Warp kernels of ``sfpt_kernels.segment_max``.

``segment_max(msg, order, offsets)`` (the messages grouped by receiving row, CSR) equals
``zeros(R, C).scatter_reduce(0, dst, msg, "amax", include_self=False)`` (rows with no message: 0;
``sfpt_warp.reference.segment_max`` is that). What differs is the backward, and the memory it
needs: torch's saves the (M, C) messages and the (R, C) result and, to split the gradient
between tied messages, compares every message with its row's maximum again, counts the ties and
divides (about eight passes over (M, C) tensors: a fifth of a training step's memory traffic
in the EdgeConv backward, ``benchmarks/train_traffic.py``); this one keeps the winner of each
(row, channel) from the forward, an (R, C) int32 tensor, and writes the (M, C) gradient in one
pass. Ties give the whole gradient to the first tied message in the CSR order (torch's gives each
an equal share; both are subgradients with the same sum over the ties).
"""

from __future__ import annotations

import torch

from sfpt_kernels import segment_max as K

from ._bridge import once_differentiable, to_view, warp_stream

_OP = "segment_max"


def _forward(msg: torch.Tensor, order: torch.Tensor, offsets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    rows = offsets.shape[0] - 1
    out = torch.empty(rows, msg.shape[1], device=msg.device, dtype=msg.dtype)
    arg = torch.empty(rows, msg.shape[1], device=msg.device, dtype=torch.int32)
    K.segment_max(to_view(msg), to_view(order), to_view(offsets), to_view(out), to_view(arg),
                  stream=warp_stream(msg.device))
    return out, arg


class _SegmentMax(torch.autograd.Function):
    @staticmethod
    def forward(ctx, msg, order, offsets):
        out, arg = _forward(msg, order, offsets)
        ctx.save_for_backward(order, offsets, arg)
        ctx.n_msg = msg.shape[0]
        ctx.mark_non_differentiable(arg)
        return out, arg

    @staticmethod
    @once_differentiable(f"sfpt_warp.ops.{_OP}")
    def backward(ctx, grad_out, _grad_arg):
        order, offsets, arg = ctx.saved_tensors
        grad_out = grad_out.contiguous()
        grad_msg = torch.empty(ctx.n_msg, grad_out.shape[1], device=grad_out.device, dtype=grad_out.dtype)
        K.segment_max_backward(to_view(grad_out), to_view(order), to_view(offsets), to_view(arg),
                               to_view(grad_msg), stream=warp_stream(grad_out.device))
        return grad_msg, None, None


def segment_max(msg: torch.Tensor, order: torch.Tensor, offsets: torch.Tensor, return_arg: bool = False):
    """Per-row, per-channel maximum of messages grouped by receiving row (CSR).

    Args:
        msg: (M, C) float32 or float64 messages.
        order: (M,) int32 message indices sorted by receiving row, every message once.
        offsets: (R + 1,) int32: row r's messages are ``order[offsets[r]:offsets[r + 1]]``
            (``sfpt_warp.batch.group_by_row`` makes both from the receiving rows).
        return_arg: also return the winners.
    Returns:
        (R, C) maxima (0 for a row with no message), differentiable (first order) w.r.t. ``msg``;
        with ``return_arg`` also the (R, C) int32 winning message indices (-1: no message).
    """
    if msg.dim() != 2 or msg.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"{_OP}: msg must be a (M, C) float32 or float64 tensor, got {tuple(msg.shape)} {msg.dtype}")
    for name, t, n in (("order", order, msg.shape[0]), ("offsets", offsets, None)):
        if t.dim() != 1 or t.dtype != torch.int32 or t.device != msg.device or (n is not None and t.shape[0] != n):
            raise ValueError(f"{_OP}: {name} must be a ({'M' if n is not None else 'R + 1'},) int32 tensor on "
                             f"{msg.device} (M = {msg.shape[0]}), got {tuple(t.shape)} {t.dtype} on {t.device}")
    msg = msg.contiguous()
    if msg.requires_grad and torch.is_grad_enabled():
        out, arg = _SegmentMax.apply(msg, order.contiguous(), offsets.contiguous())
    else:
        out, arg = _forward(msg, order.contiguous(), offsets.contiguous())
    return (out, arg) if return_arg else out
