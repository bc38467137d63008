"""Plain-torch max aggregation per receiving row (oracle and baseline for ``sfpt_warp.ops.segment_max``)."""

from __future__ import annotations

import torch


def segment_max(msg: torch.Tensor, order: torch.Tensor, offsets: torch.Tensor, return_arg: bool = False):
    """Per-row, per-channel maximum of the messages ``msg`` (M, C) grouped by receiving row
    (``order`` (M,), ``offsets`` (R + 1,): CSR, as ``sfpt_warp.batch.group_by_row`` makes them):
    ``scatter_reduce(amax)`` onto zeros, without the zeros (a row with no message gets 0).
    Differentiable; tied messages share the gradient equally (torch's rule). With ``return_arg``
    also the (R, C) int32 winners (the first tied message in ``order``; -1: no message)."""
    R, C = offsets.shape[0] - 1, msg.shape[1]
    counts = (offsets[1:] - offsets[:-1]).long()
    dst = torch.empty(msg.shape[0], dtype=torch.int64, device=msg.device)
    dst[order.long()] = torch.repeat_interleave(torch.arange(R, device=msg.device), counts)
    out = msg.new_zeros(R, C).scatter_reduce(0, dst[:, None].expand(-1, C), msg, reduce="amax", include_self=False)
    if not return_arg:
        return out
    pos = torch.empty_like(dst)
    pos[order.long()] = torch.arange(msg.shape[0], device=msg.device)  # each message's place in ``order``
    won = msg.detach() == out.detach()[dst]
    first = torch.where(won, pos[:, None], torch.full_like(pos[:, None], msg.shape[0]))
    best = torch.full((R, C), msg.shape[0], dtype=torch.int64, device=msg.device)
    best = best.scatter_reduce(0, dst[:, None].expand(-1, C), first, reduce="amin")
    arg = torch.where(best < msg.shape[0], order.long()[best.clamp_max(msg.shape[0] - 1)], -1)
    return out, arg.to(torch.int32)
