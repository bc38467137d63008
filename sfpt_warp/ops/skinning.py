"""Torch op: LBS about part centres on the Warp kernels of ``sfpt_kernels.skinning``."""

from __future__ import annotations

import torch

from sfpt_kernels import skinning as K

from ..reference.rotations import quat_to_matrix
from ..reference.skinning import topk_weights
from ._bridge import (check_same, checks_are_free, counts_or_none, counts_view, needs_grad, once_differentiable,
                      to_view, warp_stream)  # fmt: skip
from ._checks import check_shape, weights_3d

_OP = "lbs"

__all__ = ["lbs", "lbs_sparse", "quat_to_matrix", "topk_weights"]


def _opt(t: torch.Tensor | None, kind: str):
    return None if t is None else to_view(t, kind)


def _rot_kind(rotations: torch.Tensor) -> str:
    return "quat" if rotations.shape[-1] == 4 else "mat33"


def _forward(rest, weights3, centres, rotations, translations, n_verts):
    """Posed vertices and the per-part affine transforms (linear (B,K,3,3), offset (B,K,3)): 2 launches."""
    B, K_ = centres.shape[:2]
    like = {"device": rest.device, "dtype": rest.dtype}
    linear = torch.empty(B, K_, 3, 3, **like)
    offset = torch.empty(B, K_, 3, **like)
    out = torch.empty_like(rest)
    stream = warp_stream(rest.device)
    affine = _part_affine(rotations, centres, translations, linear, offset, stream)
    K.blend(to_view(rest, "vec3"), to_view(weights3), affine, counts_view(n_verts, rest.device),
            to_view(out, "vec3"), stream=stream)  # fmt: skip
    return out, linear, offset


def _part_affine(rotations, centres, translations, linear, offset, stream):
    """Fill linear (B,K,3,3) and offset (B,K,3); return the packed (B,K,12) affines' view (1 launch)."""
    affine = to_view(torch.empty(*centres.shape[:2], 12, device=centres.device, dtype=centres.dtype), "vec12")
    K.part_affine(to_view(rotations, _rot_kind(rotations)), to_view(centres, "vec3"), to_view(translations, "vec3"),
                  to_view(linear, "mat33"), to_view(offset, "vec3"), affine, stream=stream)  # fmt: skip
    return affine


class _LBS(torch.autograd.Function):
    @staticmethod
    def forward(ctx, rest, weights3, centres, rotations, translations, n_verts):
        out, linear, offset = _forward(rest, weights3, centres, rotations, translations, n_verts)
        ctx.save_for_backward(rest, weights3, centres, rotations, n_verts, linear, offset)
        return out

    @staticmethod
    @once_differentiable(f"sfpt_warp.ops.{_OP}")
    def backward(ctx, grad_out):
        rest, weights3, centres, rotations, n_verts, linear, offset = ctx.saved_tensors
        need = ctx.needs_input_grad
        rot_kind = _rot_kind(rotations)

        def zeros(i, t):
            return torch.zeros_like(t) if need[i] else None

        adj_rest, adj_w, adj_c = zeros(0, rest), zeros(1, weights3), zeros(2, centres)
        adj_r, adj_t = zeros(3, rotations), zeros(4, centres)  # translations have centres' shape
        scratch = None
        if adj_c is not None or adj_r is not None or adj_t is not None:
            bck = (rest.shape[0], K.n_chunks(rest.shape[1]), weights3.shape[2])  # (B, chunks, K)
            like = {"device": rest.device, "dtype": rest.dtype}
            scratch = (to_view(torch.empty(*bck, 3, 3, **like), "mat33"), to_view(torch.empty(*bck, 3, **like), "vec3"))
        K.lbs_backward(
            to_view(grad_out.contiguous(), "vec3"), to_view(rest, "vec3"), to_view(weights3),
            to_view(rotations, rot_kind), to_view(centres, "vec3"), to_view(linear, "mat33"),
            to_view(offset, "vec3"), counts_view(n_verts, rest.device),
            adj_rest=_opt(adj_rest, "vec3"), adj_weights=_opt(adj_w, "scalar"),
            adj_rotations=_opt(adj_r, rot_kind), adj_centres=_opt(adj_c, "vec3"),
            adj_translations=_opt(adj_t, "vec3"), scratch=scratch, stream=warp_stream(rest.device),
        )  # fmt: skip
        return adj_rest, adj_w, adj_c, adj_r, adj_t, None


def lbs(rest: torch.Tensor, weights: torch.Tensor, centres: torch.Tensor, rotations: torch.Tensor,
        translations: torch.Tensor, n_verts: torch.Tensor | None = None) -> torch.Tensor:  # fmt: skip
    """Posed vertices (B, N, 3): v'_i = Σ_k w_ik (R_k (v̄_i − C_k) + C_k + t_k); padded rows are 0.

    rest (B, N, 3); weights (N, K) or (B, N, K); centres, translations (B, K, 3); rotations
    (B, K, 3, 3) matrices (column-vector convention) or (B, K, 4) unit quaternions **xyzw**
    (not re-normalised: the formula for unit quaternions is used, and differentiated, as is);
    n_verts (B,) integer or None. One float dtype (float32/float64) and one device for all.
    Differentiable (first order) w.r.t. every float input.
    """
    check_shape(_OP, "rest", rest, (None, None, 3))
    B, N, _ = rest.shape
    w3 = weights_3d(_OP, weights, B, N)
    K_ = w3.shape[2]
    check_shape(_OP, "centres", centres, (B, K_, 3))
    check_shape(_OP, "translations", translations, (B, K_, 3))
    if rotations.dim() == 3:
        check_shape(_OP, "rotations", rotations, (B, K_, 4))
    else:
        check_shape(_OP, "rotations", rotations, (B, K_, 3, 3))
    check_same({"rest": rest, "weights": w3, "centres": centres, "rotations": rotations,
                "translations": translations}, _OP)  # fmt: skip
    n = counts_or_none(n_verts, B, N, rest.device, f"{_OP}: n_verts")
    args = (rest.contiguous(), w3, centres.contiguous(), rotations.contiguous(), translations.contiguous(), n)
    if not needs_grad(*args[:5]):
        return _forward(*args)[0]
    return _LBS.apply(*args)


# ---------------------------------------------------------------------------------------------
# sparse (top-k) LBS


def _forward_sparse(rest, part_idx3, weights3, centres, rotations, translations, n_verts):
    B, K_ = centres.shape[:2]
    like = {"device": rest.device, "dtype": rest.dtype}
    linear, offset = torch.empty(B, K_, 3, 3, **like), torch.empty(B, K_, 3, **like)
    out = torch.empty_like(rest)
    stream = warp_stream(rest.device)
    affine = _part_affine(rotations, centres, translations, linear, offset, stream)
    K.blend_sparse(to_view(rest, "vec3"), to_view(part_idx3), to_view(weights3), affine,
                   counts_view(n_verts, rest.device), to_view(out, "vec3"), stream=stream)  # fmt: skip
    return out, linear, offset


class _LBSSparse(torch.autograd.Function):
    @staticmethod
    def forward(ctx, rest, part_idx3, weights3, centres, rotations, translations, n_verts):
        out, linear, offset = _forward_sparse(rest, part_idx3, weights3, centres, rotations, translations, n_verts)
        ctx.save_for_backward(rest, part_idx3, weights3, centres, rotations, n_verts, linear, offset)
        return out

    @staticmethod
    @once_differentiable(f"sfpt_warp.ops.{_OP}_sparse")
    def backward(ctx, grad_out):
        rest, part_idx3, weights3, centres, rotations, n_verts, linear, offset = ctx.saved_tensors
        need = ctx.needs_input_grad
        rot_kind = _rot_kind(rotations)

        def zeros(i, t):
            return torch.zeros_like(t) if need[i] else None

        adj_rest, adj_w, adj_c = zeros(0, rest), zeros(2, weights3), zeros(3, centres)
        adj_r, adj_t = zeros(4, rotations), zeros(5, centres)
        scratch = None
        if adj_c is not None or adj_r is not None or adj_t is not None:
            bck = (rest.shape[0], K.n_chunks(rest.shape[1]), centres.shape[1])  # (B, chunks, K)
            like = {"device": rest.device, "dtype": rest.dtype}
            scratch = (to_view(torch.zeros(*bck, 3, 3, **like), "mat33"), to_view(torch.zeros(*bck, 3, **like), "vec3"))
        K.lbs_sparse_backward(
            to_view(grad_out.contiguous(), "vec3"), to_view(rest, "vec3"), to_view(part_idx3), to_view(weights3),
            to_view(rotations, rot_kind), to_view(centres, "vec3"), to_view(linear, "mat33"),
            to_view(offset, "vec3"), counts_view(n_verts, rest.device),
            adj_rest=_opt(adj_rest, "vec3"), adj_weights=_opt(adj_w, "scalar"),
            adj_rotations=_opt(adj_r, rot_kind), adj_centres=_opt(adj_c, "vec3"),
            adj_translations=_opt(adj_t, "vec3"), scratch=scratch, stream=warp_stream(rest.device),
        )  # fmt: skip
        return adj_rest, None, adj_w, adj_c, adj_r, adj_t, None


def lbs_sparse(rest: torch.Tensor, part_idx: torch.Tensor, weights: torch.Tensor, centres: torch.Tensor,
               rotations: torch.Tensor, translations: torch.Tensor,
               n_verts: torch.Tensor | None = None) -> torch.Tensor:  # fmt: skip
    """LBS with k influences per vertex: v'_i = Σ_j w_ij (R_p (v̄_i − C_p) + C_p + t_p), p = part_idx[i, j].

    part_idx (N, k) or (B, N, k) integer part indices in [0, K) and weights of the same shape
    (e.g. from :func:`topk_weights`); the rest as :func:`lbs` (centres, rotations, translations
    with K parts). Equals :func:`lbs` with the dense weights that are w_ij at (i, p) and 0
    elsewhere; costs O(N·k) instead of O(N·K). Differentiable (first order) w.r.t. rest, weights,
    centres, rotations, translations (not the indices). An index outside [0, K) raises where the
    check is free of a device sync (CPU indices, or debug checks); elsewhere the kernels clamp it.
    """
    check_shape(_OP, "rest", rest, (None, None, 3))
    B, N, _ = rest.shape
    w3 = weights_3d(_OP, weights, B, N)
    if not isinstance(part_idx, torch.Tensor) or tuple(part_idx.shape) != tuple(weights.shape):
        got = tuple(part_idx.shape) if isinstance(part_idx, torch.Tensor) else type(part_idx).__name__
        raise ValueError(f"{_OP}_sparse: part_idx must have the weights' shape {tuple(weights.shape)}, got {got}")
    if part_idx.dtype not in (torch.int32, torch.int64):
        raise ValueError(f"{_OP}_sparse: part_idx must be int32 or int64, got {part_idx.dtype}")
    K_ = centres.shape[1] if isinstance(centres, torch.Tensor) and centres.dim() == 3 else -1
    check_shape(_OP, "centres", centres, (B, None, 3))
    check_shape(_OP, "translations", translations, (B, K_, 3))
    check_shape(_OP, "rotations", rotations, (B, K_, 4) if rotations.dim() == 3 else (B, K_, 3, 3))
    check_same({"rest": rest, "weights": w3, "centres": centres, "rotations": rotations,
                "translations": translations}, _OP)  # fmt: skip
    if part_idx.numel() and checks_are_free(part_idx):
        lo, hi = (int(v) for v in torch.aminmax(part_idx))
        if lo < 0 or hi >= K_:
            raise ValueError(f"{_OP}_sparse: part_idx must lie in [0, {K_}), got values in [{lo}, {hi}]")
    idx3 = (part_idx.unsqueeze(0) if part_idx.dim() == 2 else part_idx).to(rest.device, torch.int32).contiguous()
    n = counts_or_none(n_verts, B, N, rest.device, f"{_OP}: n_verts")
    args = (rest.contiguous(), idx3, w3, centres.contiguous(), rotations.contiguous(), translations.contiguous(), n)
    if not needs_grad(args[0], *args[2:6]):
        return _forward_sparse(*args)[0]
    return _LBSSparse.apply(*args)
