"""EdgeConv's inference path (eval mode, no autograd: last ReLU + BatchNorm after the max) gives the
values of the autograd path, with negative BatchNorm scales, padding, and through the whole SFPT."""

from __future__ import annotations

import numpy as np
import pytest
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


def test_bfloat16_messages_stay_close_to_float32(device):
    """``set_message_precision("bfloat16")``: EdgeConv's per-message product and max in bfloat16
    change a GCU stack's output and the skinning weights by rounding only (not bitwise equal: the
    switch acts), keep float32 outputs, and leave training (autograd) in float32; "float32" is
    exact again."""
    gen = torch.Generator().manual_seed(3)
    net = SFPT()
    _randomise_batchnorms(net, gen)
    net.eval().to(device)
    mb = collate_meshes(_meshes(), device)
    with torch.inference_mode():
        _, W32, _ = net.skinning(mb)
    assert net.set_message_precision("bfloat16") == "bfloat16" and net.message_precision == "bfloat16"
    with torch.inference_mode():
        _, W16, _ = net.skinning(mb)
    assert W16.dtype == torch.float32 and not torch.equal(W16, W32)
    torch.testing.assert_close(W16, W32, rtol=0, atol=2e-3)  # weights in [0, 1]; ~1e-4 seen
    conv = net.skinning.gcu.blocks[2].conv  # 128 → 256 channels
    x = net.skinning.gcu(mb)[..., 64:192].detach()  # its real input: the second block's output
    ref = conv(x, mb).detach()  # autograd path: float32 whatever the setting
    with torch.no_grad():
        fast = conv(x, mb)
    assert fast.dtype == torch.float32
    rel = (fast - ref).norm() / ref.norm()
    assert 0 < rel < 4e-3, rel  # bfloat16 rounding: ~1e-3 seen
    assert net.set_message_precision("float32") == "float32"
    with torch.inference_mode():
        _, W_again, _ = net.skinning(mb)
    torch.testing.assert_close(W_again, W32, rtol=0, atol=0)


def test_message_precision_choice(monkeypatch):
    from sfpt_warp.errors import InputError
    from sfpt_warp.model import cpu_has_amx, message_precision_for

    assert message_precision_for("auto", "cpu") == ("bfloat16" if cpu_has_amx() else "float32")
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: True, raising=False)
    assert cpu_has_amx() and message_precision_for("auto", "cpu") == "bfloat16"
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    assert message_precision_for("auto", "cpu") == "float32"  # a CPU without AMX keeps float32
    monkeypatch.delattr(torch.cpu, "_is_amx_tile_supported")
    assert not cpu_has_amx()  # a torch without the check: float32
    assert message_precision_for("auto", "cuda") == "float32"
    assert message_precision_for("float32", "cpu") == "float32"
    assert message_precision_for("bfloat16", "cuda:0") == "bfloat16"
    with pytest.raises(InputError, match="precision must be one of auto, float32, bfloat16"):
        message_precision_for("fp16", "cpu")
