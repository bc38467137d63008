"""LBS about part centres: Warp op vs the plain-torch reference, gradients, degenerate cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
import roma
import torch
import warp as wp
import warp.autograd
from hypothesis import given, settings
from hypothesis import strategies as st

import sfpt_kernels.skinning as ksk
from sfpt_warp import ops, reference

F64 = torch.float64


def random_inputs(B=2, N=12, K=4, dtype=F64, device="cpu", shared=False, quat=False, seed=0):
    """rest, weights (rows on the simplex), centres, rotations, translations."""
    g = torch.Generator().manual_seed(seed)
    rest = torch.randn(B, N, 3, generator=g, dtype=dtype)
    w = torch.rand(*((N, K) if shared else (B, N, K)), generator=g, dtype=dtype)
    w = w / w.sum(-1, keepdim=True)
    centres = torch.randn(B, K, 3, generator=g, dtype=dtype)
    q = torch.randn(B, K, 4, generator=g, dtype=dtype)
    q = q / q.norm(dim=-1, keepdim=True)
    rot = q if quat else roma.unitquat_to_rotmat(q)
    t = torch.randn(B, K, 3, generator=g, dtype=dtype)
    return [x.to(device) for x in (rest, w, centres, rot, t)]


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("quat", [False, True])
@pytest.mark.parametrize("shared", [False, True])
def test_forward_matches_reference(device, dtype, quat, shared):
    args = random_inputs(dtype=dtype, device=device, shared=shared, quat=quat)
    n = torch.tensor([12, 7], device=device)
    out = ops.lbs(*args, n_verts=n)
    ref = reference.lbs(*[a.double() for a in args], n_verts=n)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    assert out.dtype == dtype and out.device.type == device
    torch.testing.assert_close(out.double(), ref, atol=tol, rtol=tol)
    assert torch.all(out[1, 7:] == 0)


def test_quaternion_convention_matches_roma(device):
    q = torch.randn(5, 4, dtype=F64)
    q = q / q.norm(dim=-1, keepdim=True)
    torch.testing.assert_close(reference.quat_to_matrix(q), roma.unitquat_to_rotmat(q))
    # a +90° turn about +Y (xyzw) takes +Z to +X: v' = R v
    s = math.sqrt(0.5)
    r = reference.quat_to_matrix(torch.tensor([0.0, s, 0.0, s], dtype=F64))
    torch.testing.assert_close(r @ torch.tensor([0.0, 0.0, 1.0], dtype=F64), torch.tensor([1.0, 0.0, 0.0], dtype=F64))


@pytest.mark.parametrize("quat", [False, True])
@pytest.mark.parametrize("shared", [False, True])
def test_gradcheck_all_inputs(device, quat, shared):
    args = [a.requires_grad_() for a in random_inputs(B=2, N=10, K=3, device=device, shared=shared, quat=quat)]
    n = torch.tensor([10, 6], device=device)
    assert torch.autograd.gradcheck(lambda *a: ops.lbs(*a, n_verts=n), args)


def test_gradients_match_reference_over_several_chunks(device):
    # N > CHUNK exercises the two-pass per-part reduction; compare all gradients to torch autograd.
    N = ksk.CHUNK * 2 + 37
    args = [a.requires_grad_() for a in random_inputs(B=2, N=N, K=5, device=device, quat=True, seed=3)]
    n = torch.tensor([N, ksk.CHUNK + 5], device=device)
    g = torch.randn(2, N, 3, dtype=F64, device=device)
    got = torch.autograd.grad(ops.lbs(*args, n_verts=n), args, g)
    want = torch.autograd.grad(reference.lbs(*args, n_verts=n), args, g)
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-10)


def test_identity_rotation_is_translation(device):
    rest, w, c, _, t = random_inputs(device=device)
    eye = torch.eye(3, dtype=F64, device=device).expand(2, 4, 3, 3)
    quat_id = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=F64, device=device).expand(2, 4, 4)
    want = rest + torch.einsum("bnk,bkj->bnj", w, t)
    torch.testing.assert_close(ops.lbs(rest, w, c, eye, t), want)
    torch.testing.assert_close(ops.lbs(rest, w, c, quat_id, t), want)


def test_half_turn_quaternion(device):
    # q = (0, 0, 1, 0): 180° about +Z maps (x, y, z) -> (-x, -y, z) about the part centre
    rest, _, c, _, _ = random_inputs(B=1, N=6, K=1, device=device)
    w = torch.ones(6, 1, dtype=F64, device=device)
    q = torch.tensor([[[0.0, 0.0, 1.0, 0.0]]], dtype=F64, device=device)
    out = ops.lbs(rest, w, c, q, torch.zeros_like(c))
    local = rest - c
    want = torch.stack([-local[..., 0], -local[..., 1], local[..., 2]], -1) + c
    torch.testing.assert_close(out, want)
    q.requires_grad_()
    assert torch.autograd.gradcheck(lambda q_: ops.lbs(rest, w, c, q_, torch.zeros_like(c)), (q,))


def test_padded_batch_equals_meshes_one_by_one(device):
    rest, w, c, r, t = random_inputs(B=3, N=11, K=4, device=device)
    counts = [11, 4, 1]
    out = ops.lbs(rest, w, c, r, t, n_verts=torch.tensor(counts, device=device))
    for b, n in enumerate(counts):
        single = ops.lbs(rest[b : b + 1, :n], w[b : b + 1, :n], c[b : b + 1], r[b : b + 1], t[b : b + 1])
        torch.testing.assert_close(out[b : b + 1, :n], single)
        assert torch.all(out[b, n:] == 0)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), K=st.integers(1, 6))
def test_rigid_motion_of_all_parts_is_rigid_motion_of_mesh(seed, K):
    # R_k = R, C_k + t_k − R C_k = o for every part => v' = R v + o whatever the weights (rows sum to 1)
    rest, w, c, _, _ = random_inputs(B=1, N=9, K=K, seed=seed)
    g = torch.Generator().manual_seed(seed + 1)
    q = torch.randn(4, generator=g, dtype=F64)
    R = roma.unitquat_to_rotmat(q / q.norm())
    o = torch.randn(3, generator=g, dtype=F64)
    t = o - c + torch.einsum("ij,bkj->bki", R, c)
    out = ops.lbs(rest, w, c, R.expand(1, K, 3, 3), t)
    torch.testing.assert_close(out, rest @ R.T + o)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_one_hot_weights_give_per_part_rigid_transforms(seed):
    rest, _, c, r, t = random_inputs(B=2, N=10, K=4, seed=seed)
    labels = torch.randint(0, 4, (10,), generator=torch.Generator().manual_seed(seed))
    w = torch.nn.functional.one_hot(labels, 4).to(F64)
    out = ops.lbs(rest, w, c, r, t)
    Rl, cl, tl = r[:, labels], c[:, labels], t[:, labels]
    want = torch.einsum("bnij,bnj->bni", Rl, rest - cl) + cl + tl
    torch.testing.assert_close(out, want)


def test_float32_cpu_gradient_close_to_float64(device):
    args64 = [a.requires_grad_() for a in random_inputs(device=device, quat=True)]
    args32 = [a.detach().float().requires_grad_() for a in args64]
    g32 = torch.autograd.grad(ops.lbs(*args32).square().sum(), args32)
    g64 = torch.autograd.grad(ops.lbs(*args64).square().sum(), args64)
    for a, b in zip(g32, g64):
        torch.testing.assert_close(a.double(), b, atol=1e-4, rtol=1e-4)


def test_warp_native_tape_jacobian_matches_finite_differences():
    """sfpt_kernels.skinning.lbs inside a wp.Tape: tape Jacobians equal central differences."""
    rest, w, c, q, t = random_inputs(B=1, N=5, K=2, quat=True, seed=7)
    arrays = [
        wp.array(rest.numpy(), dtype=wp.vec3d, requires_grad=True, device="cpu"),
        wp.array(w.numpy(), dtype=wp.float64, requires_grad=True, device="cpu"),
        wp.array(c.numpy(), dtype=wp.vec3d, requires_grad=True, device="cpu"),
        wp.array(q.numpy(), dtype=wp.quatd, requires_grad=True, device="cpu"),
        wp.array(t.numpy(), dtype=wp.vec3d, requires_grad=True, device="cpu"),
    ]
    n = wp.array([5], dtype=wp.int32, device="cpu")

    def f(rest_, w_, c_, q_, t_):
        out = wp.zeros((1, 5), dtype=wp.vec3d, requires_grad=True, device="cpu")
        ksk.lbs(rest_, w_, c_, q_, t_, n, out)
        return out

    jac = wp.autograd.jacobian(f, inputs=arrays)
    jac_fd = wp.autograd.jacobian_fd(f, inputs=arrays, eps=1e-6)
    assert set(jac) == set(jac_fd) and len(jac) == 5
    for key in jac:
        np.testing.assert_allclose(jac[key].numpy(), jac_fd[key].numpy(), atol=1e-6, rtol=1e-6)


def test_bad_shapes_raise(device):
    rest, w, c, r, t = random_inputs(device=device)
    with pytest.raises(ValueError, match="centres"):
        ops.lbs(rest, w, c[:, :2], r, t)
    with pytest.raises(ValueError, match="weights"):
        ops.lbs(rest, w[:, :5], c, r, t)
    with pytest.raises(ValueError, match="rotations"):
        ops.lbs(rest, w, c, r[..., :2], t)
    with pytest.raises(ValueError, match="dtype"):
        ops.lbs(rest, w.float(), c, r, t)


@pytest.mark.parametrize("shared", [False, True])
def test_tiled_blend_matches_reference(device, shared):
    """The shared-memory tiled blend (the CUDA default) agrees with the reference, on CPU too,
    over several tiles with a partial last tile and padded meshes."""
    B, N, K = 3, 2 * ksk.TILE + 13, 7
    rest, w, c, r, t = random_inputs(B=B, N=N, K=K, device=device, shared=shared)
    n = torch.tensor([N, ksk.TILE - 5, 0], dtype=torch.int32, device=device)
    from sfpt_warp.ops import _bridge as br

    w3 = (w[None] if shared else w).contiguous()
    linear = torch.empty(B, K, 3, 3, dtype=F64, device=device)
    offset = torch.empty(B, K, 3, dtype=F64, device=device)
    affine = torch.empty(B, K, 12, dtype=F64, device=device)
    ksk.part_affine(br.to_warp(r, "mat33"), br.to_warp(c, "vec3"), br.to_warp(t, "vec3"),
                    br.to_warp(linear, "mat33"), br.to_warp(offset, "vec3"), br.to_warp(affine, "vec12"))  # fmt: skip
    torch.testing.assert_close(affine.view(B, K, 3, 4), torch.cat([linear, offset[..., None]], -1))
    outs = {}
    for tiled in (False, True):
        out = torch.full_like(rest, float("nan"))
        ksk.blend(br.to_warp(rest, "vec3"), br.to_warp(w3), br.to_warp(affine, "vec12"), br.to_warp(n),
                  br.to_warp(out, "vec3"), stream=br.warp_stream(rest.device), tiled=tiled)  # fmt: skip
        outs[tiled] = out
    want = reference.lbs(rest, w, c, r, t, n)
    torch.testing.assert_close(outs[True], want, atol=1e-12, rtol=1e-12)
    torch.testing.assert_close(outs[True], outs[False], atol=1e-13, rtol=1e-13)


# ---------------------------------------------------------------------------------------------
# sparse (top-k) LBS


def sparse_inputs(B=2, N=12, K=6, k=3, dtype=F64, device="cpu", shared=False, quat=False, seed=0):
    rest, w, c, r, t = random_inputs(B=B, N=N, K=K, dtype=dtype, device=device, shared=shared, quat=quat, seed=seed)
    idx, wk = ops.topk_weights(w, k)
    return rest, idx, wk, c, r, t


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("quat", [False, True])
@pytest.mark.parametrize("shared", [False, True])
def test_sparse_forward_matches_reference(device, dtype, quat, shared):
    rest, idx, wk, c, r, t = sparse_inputs(dtype=dtype, device=device, shared=shared, quat=quat)
    n = torch.tensor([12, 7], device=device)
    out = ops.lbs_sparse(rest, idx, wk, c, r, t, n)
    want = reference.lbs_sparse(*(a.double() if a.is_floating_point() else a for a in (rest, idx, wk, c, r, t)), n)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(out.double(), want, atol=tol, rtol=tol)
    assert torch.all(out[1, 7:] == 0)


def test_sparse_with_all_parts_is_the_dense_lbs(device):
    rest, w, c, r, t = random_inputs(B=2, N=9, K=5, device=device)
    idx = torch.arange(5, dtype=torch.int32, device=device).expand(2, 9, 5)
    torch.testing.assert_close(ops.lbs_sparse(rest, idx, w, c, r, t), ops.lbs(rest, w, c, r, t), atol=1e-13, rtol=0)


def test_topk_weights_keep_the_largest_and_renormalise():
    w = torch.tensor([[0.1, 0.5, 0.15, 0.25], [0.7, 0.1, 0.1, 0.1]], dtype=F64)
    idx, wk = ops.topk_weights(w, 2)
    assert idx.dtype == torch.int32 and idx[0].tolist() == [1, 3] and idx[1, 0] == 0 and idx[1, 1] in (1, 2, 3)
    torch.testing.assert_close(wk.sum(-1), torch.ones(2, dtype=F64))
    torch.testing.assert_close(wk[0], torch.tensor([0.5, 0.25], dtype=F64) / 0.75)


@pytest.mark.parametrize("quat", [False, True])
@pytest.mark.parametrize("shared", [False, True])
def test_sparse_gradcheck_all_inputs(device, quat, shared):
    rest, idx, wk, c, r, t = sparse_inputs(B=2, N=7, K=4, k=2, device=device, shared=shared, quat=quat, seed=3)
    leaves = [a.clone().requires_grad_() for a in (rest, wk, c, r, t)]
    n = torch.tensor([7, 5], device=device)

    def f(rest_, w_, c_, r_, t_):
        return ops.lbs_sparse(rest_, idx, w_, c_, r_, t_, n)

    assert torch.autograd.gradcheck(f, leaves)


def test_sparse_gradients_match_reference_over_several_chunks(device):
    N = ksk.CHUNK * 2 + 11
    rest, idx, wk, c, r, t = sparse_inputs(B=2, N=N, K=6, k=3, device=device, seed=5)
    leaves = [a.clone().requires_grad_() for a in (rest, wk, c, r, t)]
    n = torch.tensor([N, ksk.CHUNK + 3], device=device)
    g = torch.randn(2, N, 3, dtype=F64, device=device)
    got = torch.autograd.grad((ops.lbs_sparse(leaves[0], idx, *leaves[1:], n) * g).sum(), leaves)
    want = torch.autograd.grad((reference.lbs_sparse(leaves[0], idx, *leaves[1:], n) * g).sum(), leaves)
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-10)


def test_sparse_bad_inputs_raise(device):
    rest, idx, wk, c, r, t = sparse_inputs(device=device)
    with pytest.raises(ValueError, match="part_idx must lie in"):
        ops.lbs_sparse(rest, torch.full_like(idx, 6).cpu(), wk, c, r, t)
    with pytest.raises(ValueError, match="part_idx must have"):
        ops.lbs_sparse(rest, idx[..., :2], wk, c, r, t)
    with pytest.raises(ValueError, match="int32 or int64"):
        ops.lbs_sparse(rest, idx.float(), wk, c, r, t)
