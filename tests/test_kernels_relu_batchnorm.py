"""The fused training-mode BatchNorm of a ReLU (sfpt_warp.ops.relu_batchnorm) against torch
(sfpt_warp.reference.relu_batchnorm): values, batch statistics, gradients (torch's and finite
differences in float64), channels whose ReLU is off everywhere or constant, MaskedBatchNorm's
running statistics with it, and bad input."""

from __future__ import annotations

import pytest
import torch

from sfpt_warp import ops, reference
from sfpt_warp.model import MaskedBatchNorm


def _inputs(device, dtype, M=1000, C=21, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = (torch.randn(M, C, generator=g) * torch.linspace(0.1, 3.0, C) + torch.linspace(-1, 1, C)).to(dtype)
    x[:, 3] = -torch.rand(M, generator=g).to(dtype) - 0.1  # ReLU off on every row: r = 0, variance 0
    x[:, 7] = 0.25  # constant: variance 0
    w = (torch.rand(C, generator=g) + 0.5).to(dtype)
    w[5] = -0.7  # a negative scale
    b = torch.randn(C, generator=g).to(dtype)
    return x.to(device), w.to(device), b.to(device)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_values_statistics_and_gradients_equal_torch(device, dtype):
    x, w, b = _inputs(device, dtype)
    tol = {"rtol": 1e-5, "atol": 2e-5} if dtype == torch.float32 else {"rtol": 1e-10, "atol": 1e-10}
    xs = [t.clone().requires_grad_(True) for t in (x, w, b)]
    xr = [t.clone().requires_grad_(True) for t in (x, w, b)]
    y, mean, var = ops.relu_batchnorm(*xs, eps=1e-5)
    y_ref, mean_ref, var_ref = reference.relu_batchnorm(*xr, eps=1e-5)
    assert y.dtype == dtype and mean.shape == var.shape == (21,)
    torch.testing.assert_close(y, y_ref, **tol)
    torch.testing.assert_close(mean, mean_ref, **tol)
    torch.testing.assert_close(var, var_ref, **tol)
    # off everywhere: exactly 0 (r = 0); constant: 0 up to the rounding of a parallel mean (CUDA: ~1e-18)
    assert var[3] == 0 and abs(float(var[7])) < 1e-12 and torch.allclose(y[:, 3], b[3].expand(1000))  # off: y = β
    gy = torch.randn(1000, 21, generator=torch.Generator().manual_seed(3)).to(device=device, dtype=dtype)
    grads = torch.autograd.grad(y, xs, gy)
    grads_ref = torch.autograd.grad(y_ref, xr, gy)
    for name, g, g_ref in zip(("x", "weight", "bias"), grads, grads_ref):
        # float32: to rounding of each channel's largest gradient (a low-variance channel's are ~1e3)
        scale = g_ref.abs().amax(0) if g_ref.dim() == 2 else g_ref.abs()
        assert ((g - g_ref).abs() <= tol["atol"] + tol["rtol"] * scale).all(), name
    assert (grads[0][:, 3] == 0).all()  # no gradient through a ReLU that is off


def test_gradients_match_finite_differences(device):
    x, w, b = _inputs(device, torch.float64, M=40, C=8)
    args = [t.requires_grad_(True) for t in (x, w, b)]
    assert torch.autograd.gradcheck(lambda *a: ops.relu_batchnorm(*a)[0], args, eps=1e-6, atol=1e-7)


def test_masked_batchnorm_relu_forward_updates_running_statistics_like_torch(device, monkeypatch):
    monkeypatch.setattr(MaskedBatchNorm, "fused_devices", ("cpu", "cuda"))  # the fused op on every device
    torch.manual_seed(0)
    fused, plain = MaskedBatchNorm(21).to(device), MaskedBatchNorm(21).to(device)
    with torch.no_grad():
        for bn in (fused, plain):
            bn.weight.uniform_(0.5, 1.5)
            bn.bias.normal_()
    plain.load_state_dict(fused.state_dict())
    x, _, _ = _inputs(device, torch.float32)
    lin = torch.nn.Linear(21, 21).to(device)  # so the input needs a gradient, as in training
    for _ in range(3):
        y_f = fused.relu_forward(lin(x))
        y_p = plain(torch.relu(lin(x)))
        torch.testing.assert_close(y_f, y_p, rtol=1e-5, atol=2e-5)
    for key in ("running_mean", "running_var"):
        torch.testing.assert_close(getattr(fused, key), getattr(plain, key), rtol=1e-5, atol=1e-6)
    assert int(fused.num_batches_tracked) == int(plain.num_batches_tracked) == 3
    class _NoOps:  # the plain path must not reach the fused op
        def __getattr__(self, name):
            raise AssertionError(f"OPS.{name} called")

    monkeypatch.setattr("sfpt_warp.model.OPS", _NoOps())
    monkeypatch.setattr(MaskedBatchNorm, "fused_devices", ())
    torch.testing.assert_close(fused.train().relu_forward(lin(x)), plain.train()(torch.relu(lin(x))),
                               rtol=1e-5, atol=2e-5)
    fused.eval()  # eval mode: the running statistics, the plain path
    torch.testing.assert_close(fused.relu_forward(x), plain.eval()(torch.relu(x)))


def test_bad_input(device):
    x, w, b = _inputs(device, torch.float32, M=10, C=8)
    with pytest.raises(ValueError, match="M >= 2"):
        ops.relu_batchnorm(x[:1], w, b)
    with pytest.raises(ValueError, match="M >= 2"):
        ops.relu_batchnorm(x.half(), w, b)
    with pytest.raises(ValueError, match="weight must be a"):
        ops.relu_batchnorm(x, w[:3], b)
