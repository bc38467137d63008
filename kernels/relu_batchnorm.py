"""Training-mode BatchNorm of a ReLU, fused: ``y = γ (r − μ) / √(σ² + ε) + β`` with ``r = max(x, 0)``
and μ, σ² the mean and biased variance of r over the M rows, per channel; and its adjoint.

EdgeConv's message MLP applies ``BatchNorm(ReLU(·))`` to (M × C) messages (M ≈ 7 × the vertices).
Unfused, the ReLU writes r, the BatchNorm reads it twice and writes y, and the backward reads and
writes four more (M × C) tensors; here r is never stored (recomputed from x) and each pass reads
x once:

    forward:   moments (Σ r, Σ r² per channel)            read x
               normalise (y = r · scale + shift)           read x, write y
    backward:  grad moments (Σ g, Σ g · r per channel)     read g, x
               grad input (x > 0: g · k1 + k2 + r · k3)    read g, x, write grad x

with the per-channel coefficients (scale, shift; k1, k2, k3 and the affine gradients) from the
moments by one thread per channel (``forward_coefficients``, ``backward_coefficients``). Column sums: one thread per (block of ``ROWS`` rows, channel), channels fastest, in
float64, then one atomic add per thread into (C,) float64 accumulators (the order of those adds
may differ run to run on a GPU: the last bits of the float64 sums, well below float32 rounding).

Arrays (M rows, C channels; ``Any`` = float32 or float64, one per call):

    x        (M, C) Any       the ReLU's input
    g        (M, C) Any       adjoint of y
    sums     (2, C) float64   accumulators, zeroed by the caller: [Σ r, Σ r²] or [Σ g, Σ g · r]
    coef     (k, C) Any       per-channel coefficients: [scale, shift] or [k1, k2, k3]
    stats    (3, C) float64   [μ, σ² (biased), 1/√(σ² + ε)] of the forward, kept for the backward
    weight, bias, grad_weight, grad_bias   (C,) Any   the affine parameters and their gradients
    y, gx    (M, C) Any       outputs
"""

from __future__ import annotations

from typing import Any

import warp as wp

from ._common import PRECISIONS, launch

wp.set_module_options({"enable_backward": False})

ROWS = 256
"""Rows summed by one thread of the moment kernels."""


@wp.kernel
def moments_kernel(u: wp.array2d(dtype=Any), x: wp.array2d(dtype=Any), relu_u: int,
                   sums: wp.array2d(dtype=wp.float64)):
    """sums[:, c] += [Σ u', Σ u' · r] over a block of rows, r = max(x, 0) and u' = max(u, 0) if
    ``relu_u`` else u: the forward's [Σ r, Σ r²] (u = x) and the backward's [Σ g, Σ g · r] (u = g)."""
    blk, c = wp.tid()
    start = blk * ROWS
    end = wp.min(start + ROWS, x.shape[0])
    zero = type(x[0, 0])(0.0)
    s = wp.float64(0.0)
    q = wp.float64(0.0)
    for i in range(start, end):
        ui = u[i, c]
        if relu_u != 0:
            ui = wp.max(ui, zero)
        s += wp.float64(ui)
        q += wp.float64(ui) * wp.float64(wp.max(x[i, c], zero))
    wp.atomic_add(sums, 0, c, s)
    wp.atomic_add(sums, 1, c, q)


@wp.kernel
def normalise_kernel(x: wp.array2d(dtype=Any), coef: wp.array2d(dtype=Any), y: wp.array2d(dtype=Any)):
    i, c = wp.tid()
    v = x[i, c]
    y[i, c] = wp.max(v, type(v)(0.0)) * coef[0, c] + coef[1, c]


@wp.kernel
def grad_input_kernel(g: wp.array2d(dtype=Any), x: wp.array2d(dtype=Any), coef: wp.array2d(dtype=Any),
                      gx: wp.array2d(dtype=Any)):
    i, c = wp.tid()
    v = x[i, c]
    zero = type(v)(0.0)
    if v > zero:
        gx[i, c] = g[i, c] * coef[0, c] + coef[1, c] + v * coef[2, c]
    else:
        gx[i, c] = zero


@wp.kernel
def forward_coefficients_kernel(sums: wp.array2d(dtype=wp.float64), weight: wp.array(dtype=Any),
                                bias: wp.array(dtype=Any), inv_m: wp.float64, eps: wp.float64,
                                coef: wp.array2d(dtype=Any), stats: wp.array2d(dtype=wp.float64)):
    """Thread c: μ, σ² (biased) and 1/√(σ² + ε) of channel c into stats[0..2, c] (float64), and
    [scale, shift] = [γ/σ', β − μ γ/σ'] into coef."""
    c = wp.tid()
    mean = sums[0, c] * inv_m
    var = wp.max(sums[1, c] * inv_m - mean * mean, wp.float64(0.0))
    invstd = wp.float64(1.0) / wp.sqrt(var + eps)
    scale = wp.float64(weight[c]) * invstd
    stats[0, c] = mean
    stats[1, c] = var
    stats[2, c] = invstd
    coef[0, c] = type(weight[c])(scale)
    coef[1, c] = type(weight[c])(wp.float64(bias[c]) - mean * scale)


@wp.kernel
def backward_coefficients_kernel(sums: wp.array2d(dtype=wp.float64), weight: wp.array(dtype=Any),
                                 stats: wp.array2d(dtype=wp.float64), inv_m: wp.float64,
                                 coef: wp.array2d(dtype=Any), grad_weight: wp.array(dtype=Any),
                                 grad_bias: wp.array(dtype=Any)):
    """Thread c: from [Σ g, Σ g · r] the input gradient's [k1, k2, k3] (gx = k1 g + k2 + k3 r where
    x > 0) and the affine parameters' gradients Σ g x̂ and Σ g."""
    c = wp.tid()
    mean = stats[0, c]
    invstd = stats[2, c]
    s_g = sums[0, c]
    s_gxhat = invstd * (sums[1, c] - mean * s_g)  # Σ g x̂, x̂ = (r − μ) / σ'
    w = wp.float64(weight[c])
    k1 = w * invstd
    k3 = -w * invstd * invstd * s_gxhat * inv_m
    coef[0, c] = type(weight[c])(k1)
    coef[1, c] = type(weight[c])(-k1 * s_g * inv_m - k3 * mean)
    coef[2, c] = type(weight[c])(k3)
    grad_weight[c] = type(weight[c])(s_gxhat)
    grad_bias[c] = type(weight[c])(s_g)


for _s, *_ in PRECISIONS:
    _a = wp.array2d(dtype=_s)
    _v = wp.array(dtype=_s)
    wp.overload(forward_coefficients_kernel, {"weight": _v, "bias": _v, "coef": _a})
    wp.overload(backward_coefficients_kernel, {"weight": _v, "coef": _a, "grad_weight": _v, "grad_bias": _v})
    wp.overload(moments_kernel, {"u": _a, "x": _a})
    wp.overload(normalise_kernel, {"x": _a, "coef": _a, "y": _a})
    wp.overload(grad_input_kernel, {"g": _a, "x": _a, "coef": _a, "gx": _a})


def _blocks(m: int) -> int:
    return (m + ROWS - 1) // ROWS


def moments(x, sums, stream=None) -> None:
    """sums (2, C) float64 += [Σ_i max(x_ic, 0), Σ_i max(x_ic, 0)²] over the rows of x (M, C)."""
    launch(moments_kernel, (_blocks(x.shape[0]), x.shape[1]), [x, x, 1], [sums], device=x.device, stream=stream)


def forward_coefficients(sums, weight, bias, n_rows: int, eps: float, coef, stats, stream=None) -> None:
    """coef (2, C) = [scale, shift] and stats (3, C) float64 = [μ, σ², 1/√(σ² + ε)] from the
    moments ``sums`` (2, C) of ``n_rows`` rows and the affine ``weight``, ``bias`` (C,)."""
    launch(forward_coefficients_kernel, sums.shape[1],
           [sums, weight, bias, wp.float64(1.0 / n_rows), wp.float64(eps)], [coef, stats],
           device=sums.device, stream=stream)


def backward_coefficients(sums, weight, stats, n_rows: int, coef, grad_weight, grad_bias, stream=None) -> None:
    """coef (3, C) = [k1, k2, k3] and the affine gradients (C,) from the gradient moments ``sums``
    (2, C) of ``n_rows`` rows and the forward's ``stats``."""
    launch(backward_coefficients_kernel, sums.shape[1], [sums, weight, stats, wp.float64(1.0 / n_rows)],
           [coef, grad_weight, grad_bias], device=sums.device, stream=stream)


def normalise(x, coef, y, stream=None) -> None:
    """y (M, C) = max(x, 0) · coef[0] + coef[1] (per channel)."""
    launch(normalise_kernel, (x.shape[0], x.shape[1]), [x, coef], [y], device=x.device, stream=stream)


def grad_moments(g, x, sums, stream=None) -> None:
    """sums (2, C) float64 += [Σ_i g_ic, Σ_i g_ic · max(x_ic, 0)]."""
    launch(moments_kernel, (_blocks(x.shape[0]), x.shape[1]), [g, x, 0], [sums], device=x.device, stream=stream)


def grad_input(g, x, coef, gx, stream=None) -> None:
    """gx (M, C) = g · coef[0] + coef[1] + x · coef[2] where x > 0, else 0."""
    launch(grad_input_kernel, (x.shape[0], x.shape[1]), [g, x, coef], [gx], device=x.device, stream=stream)
