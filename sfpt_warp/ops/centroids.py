"""Torch op: part centroids on the Warp kernels of ``sfpt_kernels.centroids``."""

from __future__ import annotations

import torch

from sfpt_kernels import centroids as K

from ._bridge import check_same, counts_or_full, launch_scope, once_differentiable, to_warp
from ._checks import check_shape, weights_3d

_OP = "part_centroids"


class _PartCentroids(torch.autograd.Function):
    @staticmethod
    def forward(ctx, verts, weights3, n_verts, eps: float):
        B, _, _ = verts.shape
        centres = torch.empty(B, weights3.shape[2], 3, device=verts.device, dtype=verts.dtype)
        denom = torch.empty(B, weights3.shape[2], device=verts.device, dtype=verts.dtype)
        with launch_scope(verts):
            K.centroids_forward(to_warp(verts, "vec3"), to_warp(weights3), to_warp(n_verts),
                                to_warp(centres, "vec3"), to_warp(denom), eps)  # fmt: skip
        ctx.save_for_backward(verts, weights3, n_verts, centres, denom)
        ctx.eps = eps
        return centres

    @staticmethod
    @once_differentiable(f"sfpt_warp.ops.{_OP}")
    def backward(ctx, grad_centres):
        verts, weights3, n_verts, centres, denom = ctx.saved_tensors
        need_v, need_w = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        adj_v = torch.zeros_like(verts) if need_v else None
        adj_w = torch.zeros_like(weights3) if need_w else None
        with launch_scope(verts):
            K.centroids_backward(
                to_warp(grad_centres.contiguous(), "vec3"), to_warp(verts, "vec3"), to_warp(weights3),
                to_warp(n_verts), to_warp(centres, "vec3"), to_warp(denom),
                None if adj_v is None else to_warp(adj_v, "vec3"), None if adj_w is None else to_warp(adj_w),
                ctx.eps,
            )  # fmt: skip
        return adj_v, adj_w, None, None


def part_centroids(verts: torch.Tensor, weights: torch.Tensor, n_verts: torch.Tensor | None = None,
                   eps: float = K.EPS) -> torch.Tensor:  # fmt: skip
    """Part centres C (B, K, 3) = (Σ_i w_ik v_i + ε m) / (Σ_i w_ik + ε) over the valid vertices.

    verts (B, N, 3) float32/float64; weights (N, K) or (B, N, K), same dtype and device;
    n_verts (B,) integer or None (all N valid). m is each mesh's mean of valid vertices, so an
    empty part gets the mesh mean. Differentiable w.r.t. verts and weights (first order).
    """
    check_shape(_OP, "verts", verts, (None, None, 3))
    B, N, _ = verts.shape
    w3 = weights_3d(_OP, weights, B, N)
    check_same({"verts": verts, "weights": w3}, _OP)
    n = counts_or_full(n_verts, B, N, verts.device, f"{_OP}: n_verts")
    return _PartCentroids.apply(verts.contiguous(), w3, n, float(eps))
