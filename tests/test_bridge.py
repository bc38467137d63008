"""The torch <-> Warp bridge: devices, zero-copy views, counts, autograd plumbing of the ops."""

from __future__ import annotations

import numpy as np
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


# ---------------------------------------------------------------------------------------------
# per-call overhead: launches, syncs, counts and edge checks without a host round trip


class _CountLaunches:
    """Counts ``wp.launch`` and ``wp.launch_tiled`` calls (the kernel files call them by attribute)
    while active. ``wp.launch_tiled`` forwards to Warp's internal launch, not to the ``wp.launch``
    attribute, so each kernel is counted once (the tiled LBS blend, CUDA's default, included)."""

    def __enter__(self):
        self.count, self._orig = 0, (wp.launch, wp.launch_tiled)

        def counting(f):
            def wrapped(*a, **kw):
                self.count += 1
                return f(*a, **kw)
            return wrapped

        wp.launch, wp.launch_tiled = counting(self._orig[0]), counting(self._orig[1])
        return self

    def __exit__(self, *exc):
        wp.launch, wp.launch_tiled = self._orig


def _op_calls(device):
    rest, w, c, q, t = lbs_inputs(device, B=2, N=8, K=3)
    y = rest + 0.1
    edges = torch.tensor([[0, 1], [1, 2], [2, 3]], device=device)
    return {
        "part_centroids": (lambda x: ops.part_centroids(x, w), 2, 1),  # grad w.r.t. verts only
        "lbs": (lambda x: ops.lbs(x, w, c, q, t), 2, 1),  # backward w.r.t. rest only: 1 launch
        "edge_length_loss": (lambda x: ops.edge_length_loss(x, rest, edges), 1, 1),
        "weighted_procrustes": (lambda x: ops.weighted_procrustes(x, y, w)[0], 2, 2),
    }, rest


@pytest.mark.parametrize("name", ["part_centroids", "lbs", "edge_length_loss", "weighted_procrustes"])
def test_launches_per_call(device, name):
    calls, rest = _op_calls(device)
    fn, n_fwd, n_bwd = calls[name]
    x = rest.clone().requires_grad_()
    with _CountLaunches() as fwd:
        out = fn(x)
    with _CountLaunches() as bwd:
        out.sum().backward()
    assert (fwd.count, bwd.count) == (n_fwd, n_bwd)


def test_lbs_backward_launches_only_what_is_needed(device):
    rest, w, c, q, t = [a.clone().requires_grad_() for a in lbs_inputs(device)]
    with _CountLaunches() as all_inputs:
        ops.lbs(rest, w, c, q, t).sum().backward()
    assert all_inputs.count == 2 + 4  # forward: transforms + blend; backward: rest, weights, 2 per-part passes


def test_overloads_resolved_once_and_never_added(device):
    import sfpt_kernels.centroids as kce

    before = {k: len(k.overloads) for k in (kce.centroid_partials_kernel, kce.centroid_finish_kernel)}
    for dtype in (torch.float32, F64):
        v = torch.randn(2, 5, 3, dtype=dtype, device=device)
        ops.part_centroids(v, torch.rand(5, 3, dtype=dtype, device=device))
    assert {k: len(k.overloads) for k in before} == before  # the declared float32/float64 pair only


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_no_host_sync_on_cuda():
    rest, w, c, q, t = [a.requires_grad_() for a in lbs_inputs("cuda", B=2, N=8, K=3)]
    n = torch.tensor([8, 5], device="cuda")
    edges = torch.tensor([[0, 1], [1, 2], [2, 3]], device="cuda")
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        cen = ops.part_centroids(rest, w, n)
        rot, tr = ops.weighted_procrustes(rest, rest + 0.1, w, n)
        posed = ops.lbs(rest, w, cen, rot, tr, n)
        loss = ops.edge_length_loss(posed, rest, edges, n.clamp(max=3), reduction="mean") + posed.square().mean()
        torch.autograd.grad(loss, (rest, w))
    finally:
        torch.cuda.set_sync_debug_mode("default")


def test_debug_checks_switch():
    previous = _bridge.set_debug_checks(True)
    try:
        assert _bridge.debug_checks() and _bridge.checks_are_free(torch.zeros(1, device="meta"))
        _bridge.set_debug_checks(False)
        assert not _bridge.checks_are_free(torch.zeros(1, device="meta"))
        assert _bridge.checks_are_free(torch.zeros(1), None)
    finally:
        _bridge.set_debug_checks(previous)


def test_kernels_clamp_counts_instead_of_reading_out_of_bounds():
    """Unchecked counts (what a CUDA op passes without debug checks) are clamped to [0, N]."""
    import sfpt_kernels.centroids as kce
    import sfpt_kernels.skinning as ksk

    rest, w, c, q, t = lbs_inputs("cpu", B=3, N=8, K=3)
    wv = wp.from_torch(rest, dtype=wp.vec3d)
    ww = wp.from_torch(w[None].contiguous())

    def centres(counts):
        out, denom = wp.zeros((3, 3), dtype=wp.vec3d), wp.zeros((3, 3), dtype=wp.float64)
        kce.centroids_forward(wv, ww, counts, out, denom)
        return out.numpy()

    def posed(counts):
        out = wp.zeros((3, 8), dtype=wp.vec3d)
        ksk.lbs(wv, ww, wp.from_torch(c, dtype=wp.vec3d), wp.from_torch(q, dtype=wp.quatd),
                wp.from_torch(t, dtype=wp.vec3d), counts, out)  # fmt: skip
        return out.numpy()

    wild = wp.array([8 + 1000, -5, 4], dtype=wp.int32)
    clamped = wp.array([8, 0, 4], dtype=wp.int32)
    all_valid = wp.empty(0, dtype=wp.int32)  # size 0 = every row valid
    for f in (centres, posed):
        torch.testing.assert_close(torch.from_numpy(f(wild)), torch.from_numpy(f(clamped)))
        torch.testing.assert_close(torch.from_numpy(f(all_valid)), torch.from_numpy(f(wp.full(3, 8, dtype=wp.int32))))
    assert np.all(posed(wild)[1] == 0)


def test_edge_kernel_skips_and_flags_out_of_range_edges():
    import sfpt_kernels.edges as ked

    pred, rest = (torch.randn(1, 4, 3, dtype=F64) for _ in range(2))
    edges = torch.tensor([[[0, 1], [2, 9], [-1, 3], [2, 3]]], dtype=torch.int64)
    wp_p, wp_r = wp.from_torch(pred, dtype=wp.vec3d), wp.from_torch(rest, dtype=wp.vec3d)
    out, bad = wp.zeros((1, 4), dtype=wp.float64), wp.zeros(1, dtype=wp.int32)
    ked.edge_residual_forward(wp_p, wp_r, wp.from_torch(edges), wp.empty(0, dtype=wp.int32), False, out, bad)
    want = reference.edge_length_loss(pred, rest, torch.tensor([[0, 1], [0, 0], [0, 0], [2, 3]]))
    want[:, 1:3] = 0
    torch.testing.assert_close(torch.from_numpy(out.numpy()), want)
    assert bad.numpy()[0] == 1
    adj = wp.zeros((1, 4), dtype=wp.vec3d)
    ked.edge_residual_backward(wp.ones((1, 4), dtype=wp.float64), wp_p, wp_r, wp.from_torch(edges),
                               wp.empty(0, dtype=wp.int32), False, adj_pred=adj)  # fmt: skip
    assert np.isfinite(adj.numpy()).all()  # no write outside the 4 vertices, bad edges ignored
    good = torch.tensor([[[0, 1], [2, 3]]], dtype=torch.int32)
    adj_good = wp.zeros((1, 4), dtype=wp.vec3d)
    ked.edge_residual_backward(wp.ones((1, 2), dtype=wp.float64), wp_p, wp_r, wp.from_torch(good),
                               wp.empty(0, dtype=wp.int32), False, adj_pred=adj_good)  # fmt: skip
    np.testing.assert_allclose(adj.numpy(), adj_good.numpy())
