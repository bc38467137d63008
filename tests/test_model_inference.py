"""EdgeConv's inference path (eval mode, no autograd: last ReLU + BatchNorm after the max) gives the
values of the autograd path, with negative BatchNorm scales, padding, and through the whole SFPT."""

from __future__ import annotations

import numpy as np
import torch
import trimesh

from sfpt_warp.batch import collate_meshes
from sfpt_warp.model import SFPT, EdgeConv, MaskedBatchNorm


def _meshes():
    a, b = trimesh.creation.icosphere(2), trimesh.creation.capsule(1.0, 0.3, count=[6, 6])
    return [(np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.int64)) for m in (a, b)]


def _randomise_batchnorms(module: torch.nn.Module, gen: torch.Generator) -> None:
    """Running statistics and affine parameters away from the identity, half the scales negative."""
    for bn in module.modules():
        if isinstance(bn, MaskedBatchNorm):
            C = bn.num_features
            bn.weight.data = torch.randn(C, generator=gen)  # about half negative
            bn.weight.data[0] = 0.0  # a zero scale too
            bn.bias.data = torch.randn(C, generator=gen)
            bn.running_mean.copy_(torch.randn(C, generator=gen))
            bn.running_var.copy_(torch.rand(C, generator=gen) + 0.1)


def test_edgeconv_inference_path_equals_autograd_path(device):
    gen = torch.Generator().manual_seed(0)
    mb = collate_meshes(_meshes(), device)  # padded: the first mesh has more vertices
    conv = EdgeConv(6, 32)
    _randomise_batchnorms(conv, gen)
    conv.eval().to(device)
    x = mb.features() + 0.1 * torch.randn(mb.features().shape, generator=gen).to(device)
    ref = conv(x, mb)  # grad enabled: the per-message path
    assert ref.requires_grad
    with torch.no_grad():
        fast = conv(x, mb)
    with torch.inference_mode():
        fast2 = conv(x, mb)
    assert (conv.mlp.norms[-1].weight < 0).any()
    torch.testing.assert_close(fast, ref.detach(), rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(fast2, ref.detach(), rtol=1e-6, atol=1e-6)
    pad = ~mb.mask
    assert pad.any() and torch.all(fast[pad] == 0)
    # train mode under no_grad (BatchNorm statistics of the batch) keeps the per-message path
    conv.train()
    with torch.no_grad():
        train_out = conv(x, mb)
    assert not torch.allclose(train_out, fast)


def test_sfpt_skinning_and_encoder_unchanged_by_the_inference_path(device):
    gen = torch.Generator().manual_seed(1)
    net = SFPT()
    _randomise_batchnorms(net, gen)
    net.eval().to(device)
    mb = collate_meshes(_meshes(), device)
    _, W, W_t = net.skinning(mb)
    Z = net.encoder(mb, W_t)
    with torch.inference_mode():
        _, W2, W_t2 = net.skinning(mb)
        Z2 = net.encoder(mb, W_t2)
    torch.testing.assert_close(W2, W.detach(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(Z2, Z.detach(), rtol=1e-5, atol=1e-5)


def test_edgeconv_inference_weights_follow_every_change_of_the_parameters():
    """The folded inference weights are kept between passes and remade whenever a parameter or
    statistic changes (in place, by assignment, by load_state_dict, by a dtype change): every
    pass equals the autograd path of the current parameters."""
    gen = torch.Generator().manual_seed(2)
    mb = collate_meshes(_meshes(), "cpu")
    conv = EdgeConv(6, 16)
    _randomise_batchnorms(conv, gen)
    conv.eval()
    x = mb.features() + 0.1 * torch.randn(mb.features().shape, generator=gen)

    def check(c, xx):
        with torch.no_grad():
            fast = c(xx, mb)
        torch.testing.assert_close(fast, c(xx, mb).detach(), rtol=1e-5, atol=1e-6)
        return fast

    first = check(conv, x)
    kept = conv._folded[1]
    check(conv, x)
    assert conv._folded[1] is kept  # nothing changed: the same tensors
    with torch.no_grad():
        conv.mlp.norms[0].running_var.mul_(3.0)  # in place (an optimiser step or a statistics update)
    assert not torch.allclose(check(conv, x), first)
    conv.mlp.linears[1].weight.data = torch.randn(conv.mlp.linears[1].weight.shape, generator=gen)
    check(conv, x)
    other = EdgeConv(6, 16)
    _randomise_batchnorms(other, gen)
    conv.load_state_dict(other.state_dict())
    torch.testing.assert_close(check(conv, x), check(other.eval(), x), rtol=0, atol=0)
    conv.double()
    assert check(conv, x.double()).dtype == torch.float64
