"""Edge-length losses: Warp op vs the plain-torch reference, gradients, zero-length edges."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import warp as wp
import warp.autograd

import sfpt_kernels.edges as ked
from sfpt_warp import ops, reference

F64 = torch.float64
EDGES = torch.tensor([[0, 1], [1, 2], [2, 3], [3, 4], [4, 0], [1, 3], [2, 5], [5, 6]])


def random_meshes(B=2, N=7, dtype=F64, device="cpu", seed=0):
    g = torch.Generator().manual_seed(seed)
    rest = torch.randn(B, N, 3, generator=g, dtype=dtype)
    pred = rest + 0.3 * torch.randn(B, N, 3, generator=g, dtype=dtype)
    return pred.to(device), rest.to(device)


def test_hand_made_edge():
    rest = torch.tensor([[[0.0, 0, 0], [1, 0, 0]]], dtype=F64)
    pred = torch.tensor([[[0.0, 0, 0], [0, 3, 0]]], dtype=F64)
    e = torch.tensor([[0, 1]])
    assert ops.edge_length_loss(pred, rest, e).item() == pytest.approx(2.0)
    assert ops.edge_length_loss(pred, rest, e, squared=True).item() == pytest.approx(8.0)


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("squared", [False, True])
@pytest.mark.parametrize("reduction", ["none", "mean", "sum"])
def test_forward_matches_reference(device, dtype, squared, reduction):
    pred, rest = random_meshes(dtype=dtype, device=device)
    n = torch.tensor([8, 5], device=device)
    out = ops.edge_length_loss(pred, rest, EDGES.to(device), n, squared=squared, reduction=reduction)
    ref = reference.edge_length_loss(pred.double(), rest.double(), EDGES.to(device), n, squared, reduction)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(out.double(), ref, atol=tol, rtol=tol)
    if reduction == "none":
        assert out.shape == (2, 8) and torch.all(out[1, 5:] == 0)


def test_mean_is_over_valid_edges(device):
    pred, rest = random_meshes(device=device)
    n = torch.tensor([8, 3], device=device)
    per_edge = ops.edge_length_loss(pred, rest, EDGES, n)
    torch.testing.assert_close(ops.edge_length_loss(pred, rest, EDGES, n, reduction="mean"), per_edge.sum() / 11)


def test_batched_edges_equal_shared_edges(device):
    pred, rest = random_meshes(device=device)
    batched = EDGES.expand(2, -1, -1).to(torch.int32)
    torch.testing.assert_close(ops.edge_length_loss(pred, rest, batched), ops.edge_length_loss(pred, rest, EDGES))


@pytest.mark.parametrize("squared", [False, True])
def test_gradcheck(device, squared):
    pred, rest = random_meshes(device=device)
    pred.requires_grad_(), rest.requires_grad_()
    n = torch.tensor([8, 6], device=device)
    per_mesh_edges = torch.stack([EDGES, EDGES.flip(0)]).to(device)
    assert torch.autograd.gradcheck(
        lambda p, r: ops.edge_length_loss(p, r, per_mesh_edges, n, squared=squared), (pred, rest)
    )


@pytest.mark.parametrize("squared", [False, True])
def test_zero_length_edges_have_finite_gradients(device, squared):
    pred, rest = random_meshes(device=device)
    pred = pred.clone()
    pred[:, 1] = pred[:, 0]  # edge (0, 1) collapsed in the prediction
    rest = rest.clone()
    rest[:, 3] = rest[:, 2]  # edge (2, 3) collapsed in the reference
    pred.requires_grad_(), rest.requires_grad_()
    loss = ops.edge_length_loss(pred, rest, EDGES, reduction="sum", squared=squared)
    gp, gr = torch.autograd.grad(loss, (pred, rest))
    assert torch.isfinite(gp).all() and torch.isfinite(gr).all()
    want = torch.autograd.grad(reference.edge_length_loss(pred, rest, EDGES, squared=squared, reduction="sum"),
                               (pred, rest))  # fmt: skip
    torch.testing.assert_close(gp, want[0])
    torch.testing.assert_close(gr, want[1])


def test_only_pred_requires_grad(device):
    pred, rest = random_meshes(device=device)
    pred.requires_grad_()
    loss = ops.edge_length_loss(pred, rest, EDGES, reduction="mean")
    (gp,) = torch.autograd.grad(loss, pred)
    (want,) = torch.autograd.grad(reference.edge_length_loss(pred, rest, EDGES, reduction="mean"), pred)
    torch.testing.assert_close(gp, want)
    assert rest.grad is None


def test_warp_native_tape_jacobian_matches_finite_differences():
    pred, rest = random_meshes(B=1, N=7, seed=5)
    arrays = [wp.array(pred.numpy(), dtype=wp.vec3d, requires_grad=True, device="cpu"),
              wp.array(rest.numpy(), dtype=wp.vec3d, requires_grad=True, device="cpu")]  # fmt: skip
    edges = wp.array(EDGES.numpy()[None].astype(np.int32), dtype=wp.int32, device="cpu")
    n = wp.array([8], dtype=wp.int32, device="cpu")

    def f(p, r):
        out = wp.zeros((1, 8), dtype=wp.float64, requires_grad=True, device="cpu")
        ked.edge_residuals(p, r, edges, n, out, squared=False)
        return out

    jac = warp.autograd.jacobian(f, inputs=arrays)
    jac_fd = warp.autograd.jacobian_fd(f, inputs=arrays, eps=1e-7)
    assert len(jac) == 2
    for key in jac:
        np.testing.assert_allclose(jac[key].numpy(), jac_fd[key].numpy(), atol=1e-6, rtol=1e-6)


def test_bad_inputs_raise(device):
    pred, rest = random_meshes(device=device)
    with pytest.raises(ValueError, match="outside"):
        ops.edge_length_loss(pred, rest, torch.tensor([[0, 7]]))
    with pytest.raises(ValueError, match="reduction"):
        ops.edge_length_loss(pred, rest, EDGES, reduction="max")
    with pytest.raises(ValueError, match="int32 or int64"):
        ops.edge_length_loss(pred, rest, EDGES.float())
    with pytest.raises(ValueError, match="rest"):
        ops.edge_length_loss(pred, rest[:, :5], EDGES)
    # indices of padded edges are ignored
    bad_tail = torch.cat([EDGES, torch.tensor([[-1, 99]])])
    out = ops.edge_length_loss(pred, rest, bad_tail, torch.tensor([8, 8]))
    assert torch.all(out[:, 8] == 0)
