"""Torch op: part centroids on the Warp kernels of ``sfpt_kernels.centroids``."""

from __future__ import annotations

import torch

from sfpt_kernels import centroids as K

from ._bridge import (check_same, counts_or_none, counts_view, needs_grad, once_differentiable, rows_view,
                      to_view, warp_stream)  # fmt: skip
from ._checks import check_shape, weights_3d

_OP = "part_centroids"


def _forward(verts, weights3, n_verts, eps: float):
    """Centres (B, K, 3) and denominators (B, K): 2 launches, torch-allocated outputs and scratch."""
    B, N, _ = verts.shape
    n_parts = weights3.shape[2]
    like = {"device": verts.device, "dtype": verts.dtype}
    centres = torch.empty(B, n_parts, 3, **like)
    denom = torch.empty(B, n_parts, **like)
    c = K.n_chunks(N)
    scratch = (to_view(torch.empty(B, c, n_parts, 3, **like), "vec3"), to_view(torch.empty(B, c, n_parts, **like)),
               to_view(torch.empty(B, c, 3, **like), "vec3"))  # fmt: skip
    rows = rows_view(weights3) if verts.device.type == "cpu" and n_parts <= K.ROWS_MAX_PARTS else None
    K.centroids_forward(to_view(verts, "vec3"), to_view(weights3), counts_view(n_verts, verts.device),
                        to_view(centres, "vec3"), to_view(denom), eps, scratch=scratch,
                        stream=warp_stream(verts.device), weight_rows=rows)  # fmt: skip
    return centres, denom


class _PartCentroids(torch.autograd.Function):
    @staticmethod
    def forward(ctx, verts, weights3, n_verts, eps: float):
        centres, denom = _forward(verts, weights3, n_verts, eps)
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
        K.centroids_backward(
            to_view(grad_centres.contiguous(), "vec3"), to_view(verts, "vec3"), to_view(weights3),
            counts_view(n_verts, verts.device), to_view(centres, "vec3"), to_view(denom),
            None if adj_v is None else to_view(adj_v, "vec3"), None if adj_w is None else to_view(adj_w),
            ctx.eps, stream=warp_stream(verts.device),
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
    n = counts_or_none(n_verts, B, N, verts.device, f"{_OP}: n_verts")
    if not needs_grad(verts, w3):
        return _forward(verts.contiguous(), w3, n, float(eps))[0]
    return _PartCentroids.apply(verts.contiguous(), w3, n, float(eps))
