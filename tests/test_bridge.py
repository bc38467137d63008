"""The torch <-> Warp bridge: devices, zero-copy views, counts, autograd plumbing of the ops."""

from __future__ import annotations

import pytest
import roma
import torch
import warp as wp

from sfpt_warp import ops, reference
from sfpt_warp.ops import _bridge

F64 = torch.float64


def lbs_inputs(device, dtype=F64, B=2, N=8, K=3):
    g = torch.Generator().manual_seed(1)
    rest = torch.randn(B, N, 3, generator=g, dtype=dtype)
    w = torch.rand(N, K, generator=g, dtype=dtype).softmax(-1)
    c = torch.randn(B, K, 3, generator=g, dtype=dtype)
    q = torch.randn(B, K, 4, generator=g, dtype=dtype)
    t = torch.randn(B, K, 3, generator=g, dtype=dtype)
    return [x.to(device) for x in (rest, w, c, q / q.norm(dim=-1, keepdim=True), t)]


def test_warp_device_mapping():
    assert _bridge.warp_device("cpu").is_cpu
    assert _bridge.warp_device(torch.device("cpu")).alias == "cpu"
    with pytest.raises(ValueError, match="unsupported"):
        _bridge.warp_device("meta")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_warp_device_mapping_cuda():
    n = torch.cuda.device_count()
    assert _bridge.warp_device(f"cuda:{n - 1}").ordinal == n - 1
    assert _bridge.warp_device("cuda").ordinal == torch.cuda.current_device()


@pytest.mark.parametrize(
    "shape,kind,wshape,wdtype",
    [((2, 5), "scalar", (2, 5), wp.float64), ((2, 5, 3), "vec3", (2, 5), wp.vec3d),
     ((4, 3, 3), "mat33", (4,), wp.mat33d), ((2, 3, 4), "quat", (2, 3), wp.quatd)],  # fmt: skip
)
def test_to_warp_is_zero_copy(device, shape, kind, wshape, wdtype):
    t = torch.randn(*shape, dtype=F64, device=device)
    a = _bridge.to_warp(t, kind)
    assert a.shape == wshape and a.dtype == wdtype and a.ptr == t.data_ptr()
    assert not a.requires_grad and t.grad is None
    t.add_(1.0)  # a view: the Warp array sees torch's in-place change
    torch.testing.assert_close(wp.to_torch(a).reshape(shape), t)


def test_to_warp_float32_and_int32(device):
    assert _bridge.to_warp(torch.zeros(3, 3, device=device), "vec3").dtype == wp.vec3f
    assert _bridge.to_warp(torch.zeros(3, 4, device=device), "quat").dtype == wp.quatf
    assert _bridge.to_warp(torch.zeros(3, dtype=torch.int32, device=device)).dtype == wp.int32


def test_to_warp_non_contiguous_is_copied_correctly(device):
    t = torch.randn(3, 5, 2, dtype=F64, device=device).transpose(0, 1)[..., :1].expand(5, 3, 3)
    a = _bridge.to_warp(t, "vec3")
    torch.testing.assert_close(wp.to_torch(a), t.contiguous())


def test_to_warp_rejects_wrong_trailing_shape(device):
    with pytest.raises(ValueError, match="mat33"):
        _bridge.to_warp(torch.zeros(2, 3, 4, device=device), "mat33")
    with pytest.raises(ValueError, match="no Warp dtype"):
        _bridge.to_warp(torch.zeros(2, 3, dtype=torch.float16, device=device), "vec3")


def test_counts_or_full(device):
    full = _bridge.counts_or_full(None, 3, 7, torch.device(device), "n")
    assert full.dtype == torch.int32 and full.tolist() == [7, 7, 7]
    got = _bridge.counts_or_full(torch.tensor([1, 2, 7]), 3, 7, torch.device(device), "n")
    assert got.dtype == torch.int32 and got.device.type == device and got.tolist() == [1, 2, 7]
    with pytest.raises(ValueError, match=r"n must have shape \(3,\)"):
        _bridge.counts_or_full(torch.tensor([1, 2]), 3, 7, torch.device(device), "n")
    with pytest.raises(ValueError, match=r"\[0, 7\]"):
        _bridge.counts_or_full(torch.tensor([1, 2, 8]), 3, 7, torch.device(device), "n")
    with pytest.raises(ValueError, match="integer"):
        _bridge.counts_or_full(torch.tensor([1.0, 2.0, 3.0]), 3, 7, torch.device(device), "n")


def _all_ops(device):
    rest, w, c, q, t = lbs_inputs(device)
    edges = torch.tensor([[0, 1], [1, 2], [2, 3]], device=device)
    return {
        "lbs": (lambda x: ops.lbs(x, w, c, q, t), rest),
        "part_centroids": (lambda x: ops.part_centroids(x, w), rest),
        "edge_length_loss": (lambda x: ops.edge_length_loss(x, rest, edges), rest + 0.1),
    }


@pytest.mark.parametrize("name", ["lbs", "part_centroids", "edge_length_loss"])
def test_double_backward_raises_clear_error(device, name):
    fn, x = _all_ops(device)[name]
    x = x.clone().requires_grad_()
    (g,) = torch.autograd.grad(fn(x).square().sum(), x, create_graph=True)
    with pytest.raises(RuntimeError, match=f"{name}: double backward is not supported"):
        g.sum().backward()


@pytest.mark.parametrize("name", ["lbs", "part_centroids", "edge_length_loss"])
def test_no_grad_and_leaf_grads(device, name):
    fn, x = _all_ops(device)[name]
    x = x.clone().requires_grad_()
    with torch.no_grad():
        out_ng = fn(x)
    assert not out_ng.requires_grad and x.grad is None
    out = fn(x)
    torch.testing.assert_close(out_ng, out.detach())
    (g,) = torch.autograd.grad(out.sum(), x)
    assert x.grad is None  # autograd.grad must not touch .grad; Warp views carry no gradient
    out = fn(x)
    out.sum().backward()
    torch.testing.assert_close(x.grad, g)  # accumulated exactly once


def test_partial_requires_grad_lbs(device):
    rest, w, c, q, t = lbs_inputs(device)
    for i in range(5):
        args = [a.clone() for a in (rest, w, c, q, t)]
        args[i].requires_grad_()
        (g,) = torch.autograd.grad(ops.lbs(*args).square().sum(), args[i])
        (want,) = torch.autograd.grad(reference.lbs(*args).square().sum(), args[i])
        torch.testing.assert_close(g, want)
        assert all(a.grad is None for a in args)


def test_lbs_matrix_and_quaternion_inputs_agree(device):
    rest, w, c, q, t = lbs_inputs(device)
    torch.testing.assert_close(ops.lbs(rest, w, c, q, t), ops.lbs(rest, w, c, roma.unitquat_to_rotmat(q), t))
    torch.testing.assert_close(ops.quat_to_matrix(q), roma.unitquat_to_rotmat(q))


def test_non_contiguous_inputs(device):
    rest, w, c, q, t = lbs_inputs(device)
    rest_nc = rest.transpose(0, 1).contiguous().transpose(0, 1)
    assert not rest_nc.is_contiguous()
    torch.testing.assert_close(ops.lbs(rest_nc, w.T.contiguous().T, c, q, t), ops.lbs(rest, w, c, q, t))


def test_mixed_dtypes_raise(device):
    rest, w, c, q, t = lbs_inputs(device)
    with pytest.raises(ValueError, match="translations has dtype torch.float32"):
        ops.lbs(rest, w, c, q, t.float())
    with pytest.raises(ValueError, match="float32 or float64"):
        ops.part_centroids(rest.half(), w.half())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_runs_on_current_cuda_stream():
    rest, w, c, q, t = [a.requires_grad_() for a in lbs_inputs("cuda", B=4, N=5000, K=40)]
    s = torch.cuda.Stream()
    want = reference.lbs(rest, w, c, q, t)
    with torch.cuda.stream(s):
        out = ops.lbs(rest, w, c, q, t)
        (g,) = torch.autograd.grad(out.sum(), c)
    torch.cuda.current_stream().wait_stream(s)
    torch.testing.assert_close(out, want)
    torch.testing.assert_close(g, torch.autograd.grad(want.sum(), c)[0])
