"""Torch op: LBS about part centres on the Warp kernels of ``sfpt_kernels.skinning``."""

from __future__ import annotations

import torch

from sfpt_kernels import skinning as K

from ..reference.rotations import quat_to_matrix
from ._bridge import check_same, counts_or_full, launch_scope, once_differentiable, to_warp
from ._checks import check_shape, weights_3d

_OP = "lbs"

__all__ = ["lbs", "quat_to_matrix"]


def _opt(t: torch.Tensor | None, kind: str):
    return None if t is None else to_warp(t, kind)


class _LBS(torch.autograd.Function):
    @staticmethod
    def forward(ctx, rest, weights3, centres, rotations, translations, n_verts):
        B, K_ = centres.shape[:2]
        rot_kind = "quat" if rotations.shape[-1] == 4 else "mat33"
        linear = torch.empty(B, K_, 3, 3, device=rest.device, dtype=rest.dtype)
        offset = torch.empty(B, K_, 3, device=rest.device, dtype=rest.dtype)
        out = torch.empty_like(rest)
        with launch_scope(rest):
            K.part_affine(to_warp(rotations, rot_kind), to_warp(centres, "vec3"), to_warp(translations, "vec3"),
                          to_warp(linear, "mat33"), to_warp(offset, "vec3"))  # fmt: skip
            K.blend(to_warp(rest, "vec3"), to_warp(weights3), to_warp(linear, "mat33"), to_warp(offset, "vec3"),
                    to_warp(n_verts), to_warp(out, "vec3"))  # fmt: skip
        ctx.save_for_backward(rest, weights3, centres, rotations, n_verts, linear, offset)
        ctx.rot_kind = rot_kind
        return out

    @staticmethod
    @once_differentiable(f"sfpt_warp.ops.{_OP}")
    def backward(ctx, grad_out):
        rest, weights3, centres, rotations, n_verts, linear, offset = ctx.saved_tensors
        need = ctx.needs_input_grad

        def zeros(i, t):
            return torch.zeros_like(t) if need[i] else None

        adj_rest, adj_w, adj_c = zeros(0, rest), zeros(1, weights3), zeros(2, centres)
        adj_r, adj_t = zeros(3, rotations), zeros(4, centres)  # translations have centres' shape
        with launch_scope(rest):
            K.lbs_backward(
                to_warp(grad_out.contiguous(), "vec3"), to_warp(rest, "vec3"), to_warp(weights3),
                to_warp(rotations, ctx.rot_kind), to_warp(centres, "vec3"), to_warp(linear, "mat33"),
                to_warp(offset, "vec3"), to_warp(n_verts),
                adj_rest=_opt(adj_rest, "vec3"), adj_weights=_opt(adj_w, "scalar"),
                adj_rotations=_opt(adj_r, ctx.rot_kind), adj_centres=_opt(adj_c, "vec3"),
                adj_translations=_opt(adj_t, "vec3"),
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
    n = counts_or_full(n_verts, B, N, rest.device, f"{_OP}: n_verts")
    return _LBS.apply(rest.contiguous(), w3, centres.contiguous(), rotations.contiguous(),
                      translations.contiguous(), n)  # fmt: skip
