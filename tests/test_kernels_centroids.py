"""Part centroids: Warp op vs the plain-torch reference, gradients, degenerate cases."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import warp as wp
import warp.autograd
from hypothesis import given, settings
from hypothesis import strategies as st

import sfpt_kernels.centroids as kce
from sfpt_warp import ops, reference

F64 = torch.float64


def random_inputs(B=2, N=12, K=4, dtype=F64, device="cpu", shared=False, seed=0):
    g = torch.Generator().manual_seed(seed)
    verts = torch.randn(B, N, 3, generator=g, dtype=dtype)
    w = torch.rand(*((N, K) if shared else (B, N, K)), generator=g, dtype=dtype)
    return verts.to(device), (w / w.sum(-1, keepdim=True)).to(device)


def test_hand_made_centroid(device):
    verts = torch.tensor([[[0.0, 0, 0], [2, 0, 0], [0, 4, 0]]], dtype=F64, device=device)
    w = torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]], dtype=F64, device=device)
    c = ops.part_centroids(verts, w)
    torch.testing.assert_close(c[0, 0], torch.tensor([1.0, 0, 0], dtype=F64, device=device), atol=1e-5, rtol=0)
    torch.testing.assert_close(c[0, 1], torch.tensor([0.0, 4, 0], dtype=F64, device=device), atol=1e-5, rtol=0)


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("shared", [False, True])
def test_forward_matches_reference(device, dtype, shared):
    verts, w = random_inputs(dtype=dtype, device=device, shared=shared)
    n = torch.tensor([12, 5], device=device)
    out = ops.part_centroids(verts, w, n)
    ref = reference.part_centroids(verts.double(), w.double(), n)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    assert out.shape == (2, 4, 3) and out.dtype == dtype
    torch.testing.assert_close(out.double(), ref, atol=tol, rtol=tol)


@pytest.mark.parametrize("shared", [False, True])
def test_gradcheck(device, shared):
    verts, w = random_inputs(B=2, N=10, K=3, device=device, shared=shared)
    verts.requires_grad_(), w.requires_grad_()
    n = torch.tensor([10, 7], device=device)
    assert torch.autograd.gradcheck(lambda v, w_: ops.part_centroids(v, w_, n), (verts, w))


def test_gradients_match_reference_over_several_chunks(device):
    N = kce.CHUNK * 2 + 11
    verts, w = random_inputs(B=2, N=N, K=5, device=device, seed=4)
    verts.requires_grad_(), w.requires_grad_()
    n = torch.tensor([N, kce.CHUNK - 3], device=device)
    g = torch.randn(2, 5, 3, dtype=F64, device=device)
    out = ops.part_centroids(verts, w, n)
    torch.testing.assert_close(out, reference.part_centroids(verts, w, n), atol=1e-12, rtol=1e-12)
    got = torch.autograd.grad(out, (verts, w), g)
    want = torch.autograd.grad(reference.part_centroids(verts, w, n), (verts, w), g)
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-10)


def test_empty_part_gets_mesh_mean(device):
    verts, w = random_inputs(device=device)
    w = w.clone()
    w[..., 1] = 0.0
    n = torch.tensor([12, 4], device=device)
    c = ops.part_centroids(verts, w, n)
    torch.testing.assert_close(c[0, 1], verts[0].mean(0))
    torch.testing.assert_close(c[1, 1], verts[1, :4].mean(0))


def test_empty_part_gradients_are_finite_and_match_reference(device):
    # (finite differences are useless here: dC/dw = (v − C)/ε is ~1e6, so compare with autograd)
    verts, w = random_inputs(device=device)
    w = w.clone()
    w[..., 1] = 0.0
    verts.requires_grad_(), w.requires_grad_()
    n = torch.tensor([12, 4], device=device)
    got = torch.autograd.grad(ops.part_centroids(verts, w, n).sum(), (verts, w))
    want = torch.autograd.grad(reference.part_centroids(verts, w, n).sum(), (verts, w))
    for a, b in zip(got, want):
        assert torch.isfinite(a).all()
        torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-9)


def test_single_vertex_mesh(device):
    verts, w = random_inputs(B=1, N=1, K=3, device=device)
    verts.requires_grad_()
    c = ops.part_centroids(verts, w)
    torch.testing.assert_close(c, verts.detach().expand(1, 3, 3))
    (grad,) = torch.autograd.grad(c.sum(), verts)
    torch.testing.assert_close(grad, torch.full_like(verts, 3.0))  # dC_k/dv = I for each of K = 3 parts


def test_padded_batch_equals_meshes_one_by_one(device):
    verts, w = random_inputs(B=3, N=9, K=4, device=device)
    counts = [9, 3, 1]
    c = ops.part_centroids(verts, w, torch.tensor(counts, device=device))
    for b, n in enumerate(counts):
        torch.testing.assert_close(c[b : b + 1], ops.part_centroids(verts[b : b + 1, :n], w[b : b + 1, :n]))


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), shift=st.lists(st.floats(-10, 10), min_size=3, max_size=3))
def test_translation_equivariance(seed, shift):
    verts, w = random_inputs(B=1, N=8, K=3, seed=seed)
    s = torch.tensor(shift, dtype=F64)
    torch.testing.assert_close(ops.part_centroids(verts + s, w), ops.part_centroids(verts, w) + s)


def test_warp_native_tape_jacobian_matches_finite_differences():
    verts, w = random_inputs(B=2, N=4, K=2, shared=True, seed=2)
    arrays = [
        wp.array(verts.numpy(), dtype=wp.vec3d, requires_grad=True, device="cpu"),
        wp.array(w.numpy()[None], dtype=wp.float64, requires_grad=True, device="cpu"),
    ]
    n = wp.array([4, 3], dtype=wp.int32, device="cpu")

    def f(v, w_):
        out = wp.zeros((2, 2), dtype=wp.vec3d, requires_grad=True, device="cpu")
        kce.part_centroids(v, w_, n, out)
        return out

    jac = warp.autograd.jacobian(f, inputs=arrays)
    jac_fd = warp.autograd.jacobian_fd(f, inputs=arrays, eps=1e-6)
    assert len(jac) == 2
    for key in jac:
        np.testing.assert_allclose(jac[key].numpy(), jac_fd[key].numpy(), atol=1e-6, rtol=1e-6)


def test_bad_inputs_raise(device):
    verts, w = random_inputs(device=device)
    with pytest.raises(ValueError, match="weights"):
        ops.part_centroids(verts, w[:, :3])
    with pytest.raises(ValueError, match="n_verts"):
        ops.part_centroids(verts, w, torch.tensor([13, 2]))
    with pytest.raises(ValueError, match="verts"):
        ops.part_centroids(verts[..., :2], w)
