"""Torch op: training-mode BatchNorm of a ReLU on the fused Warp kernels of ``sfpt_kernels.relu_batchnorm``.

``relu_batchnorm(x, weight, bias, eps)`` is ``F.batch_norm(F.relu(x), None, None, weight, bias,
training=True, eps=eps)`` over the rows of x (M, C), returning also the batch mean and biased
variance of ``relu(x)`` (for the caller's running statistics); ``sfpt_warp.reference.relu_batchnorm``
is that. The ReLU's output is never stored: four passes over (M, C) data instead of torch's ~nine
(docs/kernels.md), and one (M, C) tensor kept for the backward (x) as torch keeps one (relu(x)).
"""

from __future__ import annotations

import torch

from sfpt_kernels import relu_batchnorm as K

from ._bridge import once_differentiable, to_view, warp_stream

_OP = "relu_batchnorm"


class _ReluBatchNorm(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, weight, bias, eps: float):
        stream = warp_stream(x.device)
        m, c = x.shape
        sums = torch.zeros(2, c, dtype=torch.float64, device=x.device)
        K.moments(to_view(x), to_view(sums), stream=stream)
        coef = torch.empty(2, c, dtype=x.dtype, device=x.device)
        stats = torch.empty(3, c, dtype=torch.float64, device=x.device)
        K.forward_coefficients(to_view(sums), to_view(weight), to_view(bias), m, eps, to_view(coef),
                               to_view(stats), stream=stream)
        y = torch.empty_like(x)
        K.normalise(to_view(x), to_view(coef), to_view(y), stream=stream)
        ctx.save_for_backward(x, weight, stats)
        mean, var = stats[0].to(x.dtype), stats[1].to(x.dtype)
        ctx.mark_non_differentiable(mean, var)
        return y, mean, var

    @staticmethod
    @once_differentiable(f"sfpt_warp.ops.{_OP}")
    def backward(ctx, gy, _g_mean, _g_var):
        x, weight, stats = ctx.saved_tensors
        stream = warp_stream(x.device)
        gy = gy.contiguous()
        m, c = x.shape
        sums = torch.zeros(2, c, dtype=torch.float64, device=x.device)
        K.grad_moments(to_view(gy), to_view(x), to_view(sums), stream=stream)
        coef = torch.empty(3, c, dtype=x.dtype, device=x.device)
        g_w, g_b = torch.empty_like(weight), torch.empty_like(weight)
        K.backward_coefficients(to_view(sums), to_view(weight), to_view(stats), m, to_view(coef), to_view(g_w),
                                to_view(g_b), stream=stream)
        gx = None
        if ctx.needs_input_grad[0]:
            gx = torch.empty_like(x)
            K.grad_input(to_view(gy), to_view(x), to_view(coef), to_view(gx), stream=stream)
        return gx, g_w if ctx.needs_input_grad[1] else None, g_b if ctx.needs_input_grad[2] else None, None


def relu_batchnorm(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, eps: float = 1e-5):
    """Training-mode BatchNorm (batch statistics, affine) of ``relu(x)``, fused.

    Args:
        x: (M, C) float32 or float64, M >= 2 rows (every row counted).
        weight, bias: (C,) the BatchNorm's affine parameters, x's dtype and device.
        eps: added to the variance.
    Returns:
        y (M, C) in x's dtype, differentiable (first order) w.r.t. x, weight and bias; and the
        batch mean and biased variance (C,) of relu(x) (not differentiable), for running statistics.
    """
    if x.dim() != 2 or x.dtype not in (torch.float32, torch.float64) or x.shape[0] < 2:
        raise ValueError(f"{_OP}: x must be a (M >= 2, C) float32 or float64 tensor, got {tuple(x.shape)} {x.dtype}")
    for name, t in (("weight", weight), ("bias", bias)):
        if t.shape != (x.shape[1],) or t.device != x.device or t.dtype != x.dtype:
            raise ValueError(f"{_OP}: {name} must be a ({x.shape[1]},) {x.dtype} tensor on {x.device}, got "
                             f"{tuple(t.shape)} {t.dtype} on {t.device}")
    return _ReluBatchNorm.apply(x.contiguous(), weight.contiguous(), bias.contiguous(), float(eps))
