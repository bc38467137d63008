"""Torch op: weighted per-part Procrustes (proper rotations + translations) on Warp kernels.

Forward and backward are the kernels of ``sfpt_kernels.procrustes`` (closed-form polar-factor
adjoint, stable for repeated singular values); see docs/procrustes.md for the maths and where
the gradient is undefined.
"""

from __future__ import annotations

import torch

from sfpt_kernels import procrustes as K

from ..errors import InputError
from ._bridge import (check_same, counts_or_none, counts_view, needs_grad, once_differentiable, to_view,
                      warp_stream)  # fmt: skip

_OP = "weighted_procrustes"


def _state_tensors(batch: int, n_parts: int, like: torch.Tensor) -> dict[str, torch.Tensor]:
    """Torch-owned storage (torch's allocator and stream) for the forward outputs and intermediates."""

    def e(*shape):
        return torch.empty(*shape, device=like.device, dtype=like.dtype)

    bk = (batch, n_parts)
    return {
        "rotations": e(*bk, 3, 3), "translations": e(*bk, 3), "centres": e(*bk, 3), "centres_y": e(*bk, 3),
        "weight_sums": e(*bk), "svd_u": e(*bk, 3, 3), "svd_s": e(*bk, 3), "svd_v": e(*bk, 3, 3),
        "mean_x": e(batch, 3), "mean_y": e(batch, 3),
    }  # fmt: skip


_KINDS = {"rotations": "mat33", "svd_u": "mat33", "svd_v": "mat33", "weight_sums": "scalar"}


def _warp_state(t: dict[str, torch.Tensor | None], weights_used: torch.Tensor) -> K.ProcrustesState:
    views = {name: None if v is None else to_view(v, _KINDS.get(name, "vec3")) for name, v in t.items()}
    return K.ProcrustesState(**views, weights_used=to_view(weights_used))


def _forward(X, Y, weights3, n_verts, hard: bool, eps: float):
    """The forward state (dict of tensors) and the weights used (one-hot if ``hard``): 2-3 launches."""
    batch, _, _ = X.shape
    state = _state_tensors(batch, weights3.shape[2], X)
    stream = warp_stream(X.device)
    if hard:
        used = torch.empty_like(weights3)
        K.launch_one_hot(to_view(weights3), to_view(used), stream=stream)
    else:
        used = weights3
    K.launch_forward(to_view(X, "vec3"), to_view(Y, "vec3"), to_view(used), counts_view(n_verts, X.device),
                     _warp_state(state, used), eps=eps, record_tape=False, stream=stream)  # fmt: skip
    return state, used


class _WeightedProcrustes(torch.autograd.Function):
    @staticmethod
    def forward(ctx, X, Y, weights3, n_verts, hard: bool, eps: float):
        state, used = _forward(X, Y, weights3, n_verts, hard, eps)
        # the output "centres" goes through save_for_backward (no reference cycle via ctx)
        ctx.save_for_backward(X, Y, used, n_verts, state["centres"])
        ctx.state = {k: v for k, v in state.items() if k not in ("rotations", "translations", "centres")}
        ctx.hard, ctx.eps = hard, eps
        return state["rotations"], state["translations"], state["centres"]

    @staticmethod
    @once_differentiable(_OP)
    def backward(ctx, g_rot, g_trans, g_centres):
        X, Y, used, n_verts, centres = ctx.saved_tensors
        need_xy = ctx.needs_input_grad[0] or ctx.needs_input_grad[1]
        need_w = ctx.needs_input_grad[2] and not ctx.hard
        gx = torch.zeros_like(X) if need_xy else None
        gy = torch.zeros_like(Y) if need_xy else None
        gw = torch.zeros_like(used) if need_w else None
        if need_xy or need_w:
            # the adjoint reads the intermediates only (rotations / translations are not needed)
            ws = _warp_state({"rotations": None, "translations": None, "centres": centres, **ctx.state}, used)
            bk = tuple(centres.shape[:2])
            scratch = (to_view(torch.empty(*bk, 3, 3, device=X.device, dtype=X.dtype), "mat33"),
                       to_view(torch.empty(*bk, 3, device=X.device, dtype=X.dtype), "vec3"),
                       to_view(torch.empty(*bk, 3, device=X.device, dtype=X.dtype), "vec3"))  # fmt: skip
            K.launch_backward(
                to_view(X, "vec3"), to_view(Y, "vec3"), counts_view(n_verts, X.device), ws,
                to_view(g_rot.contiguous(), "mat33"), to_view(g_trans.contiguous(), "vec3"),
                to_view(g_centres.contiguous(), "vec3"),
                to_view(gx, "vec3") if need_xy else None, to_view(gy, "vec3") if need_xy else None,
                to_view(gw) if need_w else None, eps=ctx.eps, scratch=scratch, stream=warp_stream(X.device),
            )  # fmt: skip
        return (
            gx if ctx.needs_input_grad[0] else None,
            gy if ctx.needs_input_grad[1] else None,
            gw,
            None,
            None,
            None,
        )


def _check_inputs(X, Y, weights) -> tuple[int, int, int]:
    if not all(isinstance(t, torch.Tensor) for t in (X, Y, weights)):
        raise InputError(f"{_OP}: X, Y and weights must be torch tensors")
    if X.dim() != 3 or X.shape[-1] != 3:
        raise InputError(f"{_OP}: X must have shape (B, N, 3), got {tuple(X.shape)}")
    if Y.shape != X.shape:
        raise InputError(f"{_OP}: Y has shape {tuple(Y.shape)} but X has {tuple(X.shape)}; they must match")
    batch, n, _ = X.shape
    if weights.dim() not in (2, 3) or weights.shape[-2] != n or (weights.dim() == 3 and weights.shape[0] != batch):
        raise InputError(
            f"{_OP}: weights must have shape (N, K) or (B, N, K) with B={batch}, N={n}; got {tuple(weights.shape)}"
        )
    if weights.shape[-1] < 1 or n < 1:
        raise InputError(f"{_OP}: need at least one vertex and one part, got N={n}, K={weights.shape[-1]}")
    try:
        check_same({"X": X, "Y": Y, "weights": weights}, _OP)
    except ValueError as e:
        raise InputError(str(e)) from None
    return batch, n, weights.shape[-1]


def weighted_procrustes(
    X: torch.Tensor,
    Y: torch.Tensor,
    weights: torch.Tensor,
    n_verts: torch.Tensor | None = None,
    hard: bool = False,
    return_centres: bool = False,
    eps: float = K.EPS,
):
    """Per-part proper rotations and translations fitting ``Y_i ~ R_k (X_i - cX_k) + cX_k + t_k``.

    Args:
        X, Y: (B, N, 3) float32/float64 source and target points, padded (rows
            ``i >= n_verts[b]`` are ignored).
        weights: (N, K) shared or (B, N, K) per-mesh soft part weights (same dtype/device).
        n_verts: (B,) integer valid rows per mesh, or None (all N valid).
        hard: use the one-hot first argmax of the weights per vertex (no gradient to weights).
        return_centres: also return the source part centres cX (B, K, 3).
        eps: centroid regulariser (an empty part gets the mesh mean as its centre).

    Returns:
        rotations (B, K, 3, 3), det +1; translations (B, K, 3) = cY - cX; and, if
        ``return_centres``, centres cX (B, K, 3). Differentiable w.r.t. X, Y and (soft) weights;
        first derivatives only (double backward raises).
    """
    batch, n, _ = _check_inputs(X, Y, weights)
    try:
        counts = counts_or_none(n_verts, batch, n, X.device, "n_verts")
    except ValueError as e:
        raise InputError(f"{_OP}: {e}") from None
    weights3 = weights if weights.dim() == 3 else weights.unsqueeze(0)
    args = (X.contiguous(), Y.contiguous(), weights3.contiguous(), counts, bool(hard), float(eps))
    if needs_grad(*args[:3]):
        rotations, translations, centres = _WeightedProcrustes.apply(*args)
    else:
        state, _ = _forward(*args)
        rotations, translations, centres = state["rotations"], state["translations"], state["centres"]
    if return_centres:
        return rotations, translations, centres
    return rotations, translations
