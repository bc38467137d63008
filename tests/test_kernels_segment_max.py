"""EdgeConv's max aggregation on Warp (sfpt_warp.ops.segment_max) against torch's scatter_reduce
(sfpt_warp.reference.segment_max): values, winners, gradients (exact where no message ties,
finite differences in float64, the tie rule), rows with no message, the grouping, bad input, and
a whole EdgeConv network's training gradients with either op."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sfpt_warp import ops, reference
from sfpt_warp.batch import collate_meshes, group_by_row
from sfpt_warp.errors import InputError
from sfpt_warp.model import GCUStack, set_ops_backend


def _graph(device, R=40, M=300, seed=0, empty=(3, 17)):
    """Random receiving rows for M messages over R rows, rows ``empty`` receiving none."""
    g = torch.Generator().manual_seed(seed)
    allowed = torch.tensor([r for r in range(R) if r not in empty])
    dst = allowed[torch.randint(0, len(allowed), (M,), generator=g)]
    return dst.to(device)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_values_and_winners_equal_torch(device, dtype):
    dst = _graph(device)
    grp = group_by_row(dst, 40)
    msg = torch.randn(300, 19, dtype=dtype, generator=torch.Generator().manual_seed(1)).to(device)
    out, arg = ops.segment_max(msg, grp.order, grp.offsets, return_arg=True)
    ref, ref_arg = reference.segment_max(msg, grp.order, grp.offsets, return_arg=True)
    assert out.dtype == dtype and out.shape == (40, 19) and arg.dtype == torch.int32
    torch.testing.assert_close(out, ref, rtol=0, atol=0)
    torch.testing.assert_close(arg, ref_arg, rtol=0, atol=0)
    assert (out[[3, 17]] == 0).all() and (arg[[3, 17]] == -1).all()  # rows with no message
    # the winner holds the maximum: a hand check against numpy
    m, d = msg.cpu().numpy(), dst.cpu().numpy()
    for r in (0, 5, 39):
        np.testing.assert_array_equal(out[r].cpu().numpy(), m[d == r].max(0))
        np.testing.assert_array_equal(m[arg[r].long().cpu().numpy(), np.arange(19)], m[d == r].max(0))


def test_gradient_equals_torch_without_ties(device):
    dst = _graph(device)
    grp = group_by_row(dst, 40)
    msg = torch.randn(300, 8, dtype=torch.float64, device=device, requires_grad=True)
    go = torch.randn(40, 8, dtype=torch.float64, device=device)
    g_ops, = torch.autograd.grad(ops.segment_max(msg, grp.order, grp.offsets), msg, go)
    g_ref, = torch.autograd.grad(reference.segment_max(msg, grp.order, grp.offsets), msg, go)
    torch.testing.assert_close(g_ops, g_ref, rtol=0, atol=0)
    # one non-zero per (row, channel) with a message, the rest exactly 0
    assert int((g_ops != 0).sum()) == 38 * 8


def test_gradient_matches_finite_differences(device):
    dst = _graph(device, R=9, M=40, empty=(2,))
    grp = group_by_row(dst, 9)
    msg = torch.randn(40, 3, dtype=torch.float64, device=device, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: ops.segment_max(x, grp.order, grp.offsets), (msg,), eps=1e-6, atol=1e-8)


def test_ties_give_the_first_message_the_whole_gradient(device):
    # row 0 gets messages 0, 2, 4 with channel 0 tied at 1.0 (and channel 1 untied); row 1 gets 1, 3
    dst = torch.tensor([0, 1, 0, 1, 0], device=device)
    grp = group_by_row(dst, 2)
    msg = torch.tensor([[0.5, 0.1], [2.0, 0.05], [1.0, 0.3], [2.0, -1.0], [1.0, 0.2]], dtype=torch.float64,
                       device=device, requires_grad=True)
    out, arg = ops.segment_max(msg, grp.order, grp.offsets, return_arg=True)
    assert arg.tolist() == [[2, 2], [1, 1]]  # first tied in the CSR order (stable: original order)
    go = torch.tensor([[1.0, 1.0], [1.0, 1.0]], dtype=torch.float64, device=device)
    g_ops, = torch.autograd.grad(out, msg, go)
    g_ref, = torch.autograd.grad(reference.segment_max(msg, grp.order, grp.offsets), msg, go)
    assert g_ops[:, 0].tolist() == [0.0, 1.0, 1.0, 0.0, 0.0]  # all to the first of each tie
    assert g_ref[:, 0].tolist() == [0.0, 0.5, 0.5, 0.5, 0.5]  # torch splits it
    torch.testing.assert_close(g_ops.sum(0), g_ref.sum(0))  # the same total per row and channel
    torch.testing.assert_close(g_ops[:, 1], g_ref[:, 1])


def test_a_maximum_of_exactly_zero_keeps_its_whole_gradient(device):
    """torch's scatter_reduce(amax, include_self=False) counts the zeros it starts from as a tied
    message when the maximum is exactly 0 and keeps half the gradient there; a message that is
    the only maximum gets all of it here (the derivative of max(0, -1) in its first argument)."""
    grp = group_by_row(torch.tensor([0, 0], device=device), 1)
    msg = torch.tensor([[0.0], [-1.0]], dtype=torch.float64, device=device, requires_grad=True)
    one = torch.ones(1, 1, dtype=torch.float64, device=device)
    g_ops, = torch.autograd.grad(ops.segment_max(msg, grp.order, grp.offsets), msg, one)
    g_ref, = torch.autograd.grad(reference.segment_max(msg, grp.order, grp.offsets), msg, one)
    assert g_ops[:, 0].tolist() == [1.0, 0.0] and g_ref[:, 0].tolist() == [0.5, 0.0]


def test_grouping_and_bad_input(device):
    dst = torch.tensor([2, 0, 2, 1, 0, 2], device=device)
    grp = group_by_row(dst, 4)
    assert grp.order.tolist() == [1, 4, 3, 0, 2, 5] and grp.offsets.tolist() == [0, 2, 3, 6, 6]
    assert grp.order.dtype == grp.offsets.dtype == torch.int32
    if device == "cpu":
        with pytest.raises(InputError, match="outside"):
            group_by_row(torch.tensor([0, 4]), 4)
    msg = torch.zeros(6, 2, device=device)
    with pytest.raises(ValueError, match="msg must be"):
        ops.segment_max(msg.to(torch.int32), grp.order, grp.offsets)
    with pytest.raises(ValueError, match="order must be"):
        ops.segment_max(msg[:5], grp.order, grp.offsets)
    with pytest.raises(ValueError, match="offsets must be"):
        ops.segment_max(msg, grp.order, grp.offsets.long())
    none = group_by_row(torch.zeros(0, dtype=torch.int64, device=device), 3)  # no message at all
    out = ops.segment_max(torch.zeros(0, 2, device=device), none.order, none.offsets)
    assert out.shape == (3, 2) and (out == 0).all()


def _two_meshes():
    import trimesh

    a = trimesh.creation.icosphere(subdivisions=2)
    b = trimesh.creation.capsule(height=1.0, radius=0.3, count=[8, 8])
    return [(np.asarray(a.vertices, np.float32), np.asarray(a.faces)),
            (np.asarray(b.vertices, np.float32) * 0.7, np.asarray(b.faces))]


def _stack_gradients(net, mesh, backend: str):
    set_ops_backend(backend)
    try:
        net.zero_grad()
        y = net(mesh)
        loss = (y * torch.linspace(-1, 1, y.shape[-1], device=y.device, dtype=y.dtype)).square().mean()
        loss.backward()
    finally:
        set_ops_backend("auto")
    return loss.item(), [p.grad.double().clone() for p in net.parameters()]


def _worst(grads, truth) -> float:
    """Largest difference over the parameters, relative to each parameter's largest gradient."""
    return max(float((g - t).abs().max() / t.abs().max()) for g, t in zip(grads, truth) if t.abs().max() > 1e-9)


def test_edgeconv_training_gradients_equal_with_either_op(device, monkeypatch):
    """A GCU stack in training mode (BatchNorm on the messages, whose ReLU zeros tie at the max):
    every parameter's gradient with the Warp ops (this max and the fused ReLU + BatchNorm) equals
    torch's (scatter_reduce, F.relu + F.batch_norm) in float64, and in float32 is as close to
    that float64 truth as torch's float32 (measured: 9e-4 against torch's 5e-2 relative to each
    parameter's largest gradient: the fused BatchNorm sums in float64)."""
    import copy
    import dataclasses

    from sfpt_warp.model import MaskedBatchNorm

    monkeypatch.setattr(MaskedBatchNorm, "fused_devices", ("cpu", "cuda"))  # the fused ReLU + BatchNorm too
    mesh = collate_meshes(_two_meshes(), device)
    mesh64 = dataclasses.replace(mesh, verts=mesh.verts.double(), normals=mesh.normals.double())
    torch.manual_seed(0)
    net = GCUStack().to(device).train()
    net64 = copy.deepcopy(net).double()
    loss_ops, g_ops = _stack_gradients(copy.deepcopy(net64), mesh64, "ops")
    loss_ref, truth = _stack_gradients(copy.deepcopy(net64), mesh64, "reference")
    assert loss_ops == pytest.approx(loss_ref, rel=1e-12) and _worst(g_ops, truth) < 1e-9
    loss32, g32 = _stack_gradients(copy.deepcopy(net), mesh, "ops")
    _, g32_ref = _stack_gradients(copy.deepcopy(net), mesh, "reference")
    assert loss32 == pytest.approx(loss_ref, rel=1e-5)
    assert _worst(g32, truth) <= max(_worst(g32_ref, truth), 5e-3)
