"""The SFPT network: layers against naive references, size, padding / permutation invariance, gradients."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import roma
import torch
import trimesh

from sfpt_warp.batch import MeshBatch, PairBatch, collate_meshes, collate_pairs
from sfpt_warp.data.sample import Character, PairSample
from sfpt_warp.errors import InputError
from sfpt_warp.losses import LossConfig, total_loss
from sfpt_warp.model import (
    OP_NAMES, SFPT, EdgeConv, MaskedBatchNorm, column_normalise, count_parameters, matrix_to_quaternion, ops_in_use,
    quaternion_to_matrix, set_ops_backend,
)


def _mesh(m):
    v = np.asarray(m.vertices, np.float32)
    v = v - (v.max(0) + v.min(0)) / 2
    return v / (v[:, 1].max() - v[:, 1].min()), np.asarray(m.faces, np.int64)


def _char(name, m) -> Character:
    v, f = _mesh(m)
    return Character(name, v, f, labels=np.clip(((v[:, 1] + 0.5) * 3).astype(np.int64), 0, 2))


def _bend(v: np.ndarray, deg: float) -> np.ndarray:
    """Rotate the upper half (y > 0) about the x axis through the origin by ``deg``: a toy pose."""
    a = np.deg2rad(deg)
    R = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]], np.float32)
    return np.where(v[:, 1:2] > 0, v @ R.T, v).astype(np.float32)


ICO = _char("ico", trimesh.creation.icosphere(1))  # 42 vertices
CYL = _char("cyl", trimesh.creation.cylinder(0.3, 1.0, sections=8))  # 18 vertices
CAP = _char("cap", trimesh.creation.capsule(1.0, 0.3, count=[6, 6]))


def _samples():
    return [PairSample(ICO, _bend(ICO.rest, 30), CYL, _bend(CYL.rest, 30)),
            PairSample(CAP, _bend(CAP.rest, -20), ICO, None)]


def _warm(net: SFPT, batch: PairBatch, steps: int = 2) -> SFPT:
    """A few train-mode forwards so the BatchNorm running statistics are not the identity."""
    net.train()
    with torch.no_grad():
        for _ in range(steps):
            net(batch, cycle=False)
    return net.eval()


def _double(batch: PairBatch) -> PairBatch:
    d = lambda m: replace(m, verts=m.verts.double(), normals=m.normals.double())  # noqa: E731
    return replace(batch, src_rest=d(batch.src_rest), src_posed=d(batch.src_posed), tgt_rest=d(batch.tgt_rest),
                   tgt_posed=batch.tgt_posed.double())


def _repad_mesh(mb: MeshBatch, N2: int) -> MeshBatch:
    """The same meshes padded to N2 ≥ N vertices (graph indices remapped to b * N2 + i)."""
    N = mb.max_verts
    pad = lambda t: torch.cat([t, t.new_zeros((t.shape[0], N2 - N) + t.shape[2:])], 1)  # noqa: E731
    remap = lambda g: (g // N) * N2 + g % N  # noqa: E731
    return replace(mb, verts=pad(mb.verts), normals=pad(mb.normals), mask=pad(mb.mask),
                   nbr_dst=remap(mb.nbr_dst), nbr_src=remap(mb.nbr_src), valid_rows=remap(mb.valid_rows))


def test_parameter_count():
    n = count_parameters(SFPT())
    print(f"SFPT parameters: {n:,}")
    # skinning 478,824 + encoder 555,584 + decoder 117,895 (see docs/model.md)
    assert n == 1_152_303
    assert abs(n - 1.15e6) / 1.15e6 < 0.01


def test_matrix_to_quaternion_matches_roma_including_180_degrees():
    g = torch.Generator().manual_seed(0)
    q = torch.nn.functional.normalize(torch.randn(200, 4, generator=g, dtype=torch.float64), dim=-1)
    axes = torch.nn.functional.normalize(torch.randn(50, 3, generator=g, dtype=torch.float64), dim=-1)
    near_pi = torch.cat([axes * torch.sin(torch.tensor(0.5 * (np.pi - 1e-7))), torch.full((50, 1), np.cos(0.5 * (np.pi - 1e-7)), dtype=torch.float64)], -1)
    exact_pi = torch.tensor([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0.6, 0.8, 0, 0]], dtype=torch.float64)
    q = torch.cat([q, near_pi, exact_pi])
    R = roma.unitquat_to_rotmat(q)  # roma is xyzw as well
    torch.testing.assert_close(quaternion_to_matrix(q), R)
    got = matrix_to_quaternion(R)
    assert torch.all(got[:, 3] >= 0)
    err = torch.minimum((got - q).abs().amax(-1), (got + q).abs().amax(-1))
    assert err.max() < 1e-9
    torch.testing.assert_close(roma.unitquat_to_rotmat(got), R)


def test_matrix_to_quaternion_gradient_matches_finite_differences():
    """Its derivative (through the chosen candidate and the normalisation) in float64, at rotations
    of every branch: small angles (w), and near 180° about x, y and z."""
    g = torch.Generator().manual_seed(3)
    q = torch.nn.functional.normalize(torch.tensor(
        [[0.1, 0.2, 0.1, 0.97], [0.98, 0.1, 0.1, 0.05], [0.1, 0.98, 0.1, 0.05], [0.1, 0.1, 0.98, 0.05]],
        dtype=torch.float64), dim=-1)
    R = roma.unitquat_to_rotmat(q) + 1e-3 * torch.randn(4, 3, 3, generator=g, dtype=torch.float64)
    assert torch.autograd.gradcheck(matrix_to_quaternion, (R.requires_grad_(),))


def test_matrix_to_quaternion_differentiable_after_a_first_call_in_inference_mode():
    """Its cached constant map is an ordinary tensor even when made under ``inference_mode`` (an
    inference tensor cannot be saved for backward: training after an inference call would fail)."""
    from sfpt_warp.model import _shepperd_map

    _shepperd_map.cache_clear()
    R = torch.eye(3, dtype=torch.float64).expand(2, 3, 3).clone()
    with torch.inference_mode():
        matrix_to_quaternion(R)
    R.requires_grad_()
    matrix_to_quaternion(R)[..., :3].sum().backward()
    assert R.grad is not None and torch.isfinite(R.grad).all()


def test_masked_batchnorm_train_equals_batchnorm_on_valid_rows():
    g = torch.Generator().manual_seed(1)
    x = torch.randn(3, 7, 5, generator=g, dtype=torch.float64)
    mask = torch.arange(7)[None] < torch.tensor([7, 2, 4])[:, None]
    x_garbage = torch.where(mask[..., None], x, torch.full_like(x, 1e3))
    ours = MaskedBatchNorm(5).double()
    ref = torch.nn.BatchNorm1d(5).double()
    with torch.no_grad():
        ours.weight.uniform_(0.5, 2.0, generator=g)
        ours.bias.normal_(generator=g)
        ref.weight.copy_(ours.weight)
        ref.bias.copy_(ours.bias)
    for _ in range(3):  # running statistics accumulate the same way
        y = ours(x_garbage, mask)
        y_ref = ref(x[mask])
        torch.testing.assert_close(y[mask], y_ref)
        assert torch.all(y[~mask] == 0)
    torch.testing.assert_close(ours.running_mean, ref.running_mean)
    torch.testing.assert_close(ours.running_var, ref.running_var)
    ours.eval(), ref.eval()
    torch.testing.assert_close(ours(x_garbage, mask)[mask], ref(x[mask]))


def test_masked_batchnorm_all_rows_valid_skips_the_gather_with_the_same_numbers():
    """An unpadded batch (every row valid: ``rows`` covers all of them) takes the path without the
    gather / scatter back; outputs, gradients and running statistics equal torch's BatchNorm1d."""
    g = torch.Generator().manual_seed(3)
    x = torch.randn(2, 5, 4, generator=g, dtype=torch.float64)
    mask = torch.ones(2, 5, dtype=torch.bool)
    rows = torch.arange(10)
    ours, ref = MaskedBatchNorm(4).double(), torch.nn.BatchNorm1d(4).double()
    xa, xb = x.clone().requires_grad_(True), x.clone().requires_grad_(True)
    ya, yb = ours(xa, mask, rows), ref(xb.reshape(-1, 4)).reshape(x.shape)
    w = torch.randn(x.shape, generator=g, dtype=torch.float64)
    (ya * w).sum().backward()
    (yb * w).sum().backward()
    torch.testing.assert_close(ya, yb)
    torch.testing.assert_close(xa.grad, xb.grad)
    torch.testing.assert_close(ours.running_var, ref.running_var)
    ours.eval(), ref.eval()
    torch.testing.assert_close(ours(x, mask, rows), ref(x.reshape(-1, 4)).reshape(x.shape))


def test_edgeconv_matches_naive_max_over_neighbours():
    mb = collate_meshes([(CYL.rest, CYL.faces), (ICO.rest, ICO.faces)])
    conv = EdgeConv(6, 8)
    with torch.no_grad():  # non-trivial BatchNorm statistics, then eval
        conv(mb.features(), mb)
    conv.eval()
    out = conv(mb.features(), mb)
    x, N = mb.features(), mb.max_verts
    for b in range(2):
        n = int(mb.n_verts[b])
        nbrs = {i: {i} for i in range(n)}
        for i, j in mb.edges[b, : int(mb.n_edges[b])].tolist():
            nbrs[i].add(j)
            nbrs[j].add(i)
        for i in range(n):
            xi = x[b, i].expand(len(nbrs[i]), -1)
            xj = x[b, sorted(nbrs[i])]
            expect = conv.mlp(torch.cat([xi, xj - xi], -1)).amax(0)
            torch.testing.assert_close(out[b, i], expect)
        assert torch.all(out[b, n:] == 0)
    assert N == 42


def test_forward_shapes_and_simplex_weights(device):
    batch = collate_pairs(_samples(), device)
    net = SFPT().to(device).train()
    out = net(batch)
    B, Ns, Nt, K = 2, batch.src_rest.max_verts, batch.tgt_rest.max_verts, 40
    assert out.tgt_pred.shape == (B, Nt, 3) and out.cycle_src_pred.shape == (B, Ns, 3)
    assert out.src_weights.shape == (B, Ns, K) and out.tgt_weights.shape == (B, Nt, K)
    assert out.src_centres.shape == (B, K, 3) and out.tgt_centres.shape == (B, K, 3)
    assert out.src_rot.shape == (B, K, 3, 3) and out.src_quat.shape == (B, K, 4)
    assert out.tgt_quat.shape == (B, K, 4) and out.tgt_trans.shape == (B, K, 3)
    m = batch.tgt_rest.mask
    torch.testing.assert_close(out.tgt_weights.sum(-1)[m], torch.ones(int(m.sum()), device=device))
    assert torch.all(out.tgt_weights[~m] == 0) and torch.all(out.tgt_pred[~m] == 0)
    torch.testing.assert_close(out.tgt_quat.norm(dim=-1), torch.ones(B, K, device=device))
    det = torch.linalg.det(out.src_rot)
    torch.testing.assert_close(det, torch.ones_like(det), atol=1e-4, rtol=0)  # proper rotations
    net.eval()
    assert net(batch).cycle_src_pred is None  # no cycle pass at inference


def test_batch_equals_one_by_one_in_eval_mode():
    samples = _samples()
    batch = collate_pairs(samples)
    net = _warm(SFPT(), batch)
    with torch.no_grad():
        out = net(batch)
        for b, s in enumerate(samples):
            one = net(collate_pairs([s]))
            n = len(s.tgt.rest)
            torch.testing.assert_close(out.tgt_pred[b, :n], one.tgt_pred[0], atol=1e-5, rtol=1e-4)
            torch.testing.assert_close(out.tgt_weights[b, :n], one.tgt_weights[0], atol=1e-6, rtol=1e-4)
            torch.testing.assert_close(out.tgt_quat[b], one.tgt_quat[0], atol=1e-5, rtol=1e-4)


def test_cycle_pass_reusing_the_rest_encodings_equals_encoding_again():
    """The cycle pass takes the rest meshes' encodings from the forward pass: in train mode (batch
    statistics) its result and its gradients equal those of a back transfer that encodes them again."""
    batch = _double(collate_pairs(_samples()))
    torch.manual_seed(0)
    net = SFPT().double().train()
    out = net(batch, cycle=True)
    t, s = batch.tgt_rest, batch.src_rest
    again = net.transfer(t, t.with_verts(out.tgt_pred), s,
                         src_skin=(out.tgt_logits, out.tgt_weights, column_normalise(out.tgt_weights, t.mask)),
                         tgt_skin=(out.src_logits, out.src_weights, column_normalise(out.src_weights, s.mask)))
    torch.testing.assert_close(out.cycle_src_pred, again.tgt_pred, atol=1e-12, rtol=1e-10)
    params = [p for p in net.parameters() if p.requires_grad]
    g_reuse = torch.autograd.grad(out.cycle_src_pred.square().sum(), params, retain_graph=True, allow_unused=True)
    g_again = torch.autograd.grad(again.tgt_pred.square().sum(), params, allow_unused=True)
    for (name, _), a, b in zip(net.named_parameters(), g_reuse, g_again):
        if a is None or b is None:
            assert a is None and b is None, name
        else:
            torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-8, msg=name)


def test_extra_padding_changes_nothing_in_train_mode():
    """Train-mode BatchNorm statistics over a padded batch are those of the valid rows only."""
    batch = _double(collate_pairs(_samples()))  # float64: no summation-order noise
    torch.manual_seed(0)
    net_a = SFPT().double().train()
    net_b = SFPT().double().train()
    net_b.load_state_dict(net_a.state_dict())
    s2, t2 = batch.src_rest.max_verts + 9, batch.tgt_rest.max_verts + 5
    padded = replace(batch, src_rest=_repad_mesh(batch.src_rest, s2), src_posed=_repad_mesh(batch.src_posed, s2),
                     tgt_rest=_repad_mesh(batch.tgt_rest, t2),
                     tgt_posed=torch.cat([batch.tgt_posed, torch.zeros(2, 5, 3, dtype=torch.float64)], 1))
    with torch.no_grad():
        a = net_a(batch, cycle=True)
        b = net_b(padded, cycle=True)
    Nt, Ns = batch.tgt_rest.max_verts, batch.src_rest.max_verts
    torch.testing.assert_close(a.tgt_pred, b.tgt_pred[:, :Nt], atol=1e-10, rtol=1e-9)
    torch.testing.assert_close(a.cycle_src_pred, b.cycle_src_pred[:, :Ns], atol=1e-10, rtol=1e-9)
    assert torch.all(b.tgt_pred[:, Nt:] == 0)
    for (name, x), (_, y) in zip(net_a.state_dict().items(), net_b.state_dict().items()):
        torch.testing.assert_close(x, y, atol=1e-10, rtol=1e-9, msg=name)  # running statistics


def test_permuting_target_vertices_permutes_the_output():
    perm = np.random.default_rng(0).permutation(len(ICO.rest))
    inv = np.argsort(perm)
    tgt_p = Character("ico_perm", ICO.rest[perm], inv[ICO.faces], labels=ICO.labels[perm])
    src = CAP
    posed = _bend(src.rest, 40)
    batch = collate_pairs([PairSample(src, posed, ICO, None), PairSample(src, posed, tgt_p, None)])
    net = _warm(SFPT(), batch)
    with torch.no_grad():
        out = net(batch)
    torch.testing.assert_close(out.tgt_pred[1], out.tgt_pred[0][perm], atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(out.tgt_weights[1], out.tgt_weights[0][perm], atol=1e-6, rtol=1e-4)


def test_gradients_reach_every_parameter():
    batch = collate_pairs(_samples())
    torch.manual_seed(0)
    net = SFPT().train()
    total, terms = total_loss(net(batch), batch, LossConfig(), generator=torch.Generator().manual_seed(0))
    total.backward()
    for name, p in net.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


def test_a_few_optimiser_steps_reduce_the_loss():
    sample = PairSample(ICO, _bend(ICO.rest, 45), CAP, _bend(CAP.rest, 45))
    batch = collate_pairs([sample, PairSample(CAP, _bend(CAP.rest, -30), ICO, _bend(ICO.rest, -30))])
    torch.manual_seed(0)
    net = SFPT().train()
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    history = []
    for _ in range(12):
        total, _ = total_loss(net(batch), batch, generator=torch.Generator().manual_seed(0))
        opt.zero_grad()
        total.backward()
        opt.step()
        history.append(total.item())
    print("total loss:", [round(h, 4) for h in history])
    assert min(history[-3:]) < 0.8 * history[0]


def test_ops_resolve_to_warp_and_match_the_reference_backend():
    used = ops_in_use()
    assert set(used) == set(OP_NAMES)
    batch = collate_pairs(_samples())
    net = _warm(SFPT(), batch)
    with torch.no_grad():
        a = net(batch)
        try:
            set_ops_backend("reference")
            assert all(m.startswith("sfpt_warp.reference") for m in ops_in_use().values())
            b = net(batch)
        finally:
            set_ops_backend("auto")
    torch.testing.assert_close(a.tgt_pred, b.tgt_pred, atol=1e-4, rtol=1e-3)
    torch.testing.assert_close(a.src_quat, b.src_quat, atol=1e-4, rtol=1e-3)
    with pytest.raises(ValueError):
        set_ops_backend("nope")


def test_runs_under_bfloat16_autocast():
    """train.py runs the network under autocast: the geometric ops still get one float32 dtype."""
    batch = collate_pairs(_samples())
    torch.manual_seed(0)
    net = SFPT().train()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = net(batch)
    assert out.tgt_pred.dtype == torch.float32 and torch.isfinite(out.tgt_pred).all()
    total, _ = total_loss(out, batch, generator=torch.Generator().manual_seed(0))
    total.backward()
    assert all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None)


def test_masked_batchnorm_fused_path_matches_explicit_formulas_with_gradients():
    """The fused F.batch_norm path (with precomputed rows or a mask) and the explicit formulas
    (used under DDP) give the same outputs, input/parameter gradients and running statistics."""
    g = torch.Generator().manual_seed(2)
    x = torch.randn(2, 6, 4, generator=g, dtype=torch.float64)
    mask = torch.arange(6)[None] < torch.tensor([6, 3])[:, None]
    rows = mask.reshape(-1).nonzero().squeeze(1)
    mods = [MaskedBatchNorm(4).double() for _ in range(3)]
    for m in mods[1:]:
        m.load_state_dict(mods[0].state_dict())
    xs = [x.clone().requires_grad_(True) for _ in range(3)]
    outs = [mods[0](xs[0], mask, rows), mods[1](xs[1], mask),
            mods[2]._explicit(xs[2].reshape(-1, 4), mask).reshape(x.shape)]
    w = torch.randn(x.shape, generator=g, dtype=torch.float64)
    for o in outs:
        (o * w).sum().backward()
    for o, xi, m in zip(outs[1:], xs[1:], mods[1:]):
        torch.testing.assert_close(o, outs[0])
        torch.testing.assert_close(xi.grad, xs[0].grad)
        torch.testing.assert_close(m.weight.grad, mods[0].weight.grad)
        torch.testing.assert_close(m.running_var, mods[0].running_var)
    assert torch.all(outs[0][~mask] == 0) and torch.all(xs[0].grad[~mask] == 0)
    one = MaskedBatchNorm(4).double()  # one valid row: explicit path, variance 0, finite
    y = one(x, torch.zeros(2, 6, dtype=torch.bool).index_fill_(1, torch.tensor([0]), True)[:1].expand(2, 6) & (torch.arange(2)[:, None] == 0))
    assert torch.isfinite(y).all()


def test_anchored_decoder_maps_no_motion_to_identity_and_composes():
    """TransformationDecoder.anchor: zero motion (dz = 0, identity source transforms) gives the
    identity transform on any target code; otherwise the raw output composed with the inverse of
    the raw no-motion output (rotation q_d q_a*, translation t_d - R t_a), checked in float64."""
    from sfpt_warp.model import TransformationDecoder, quaternion_to_matrix

    torch.manual_seed(0)
    dec = TransformationDecoder().double()
    for p in dec.parameters():  # a decoder far from the identity initialisation
        p.data.normal_(0, 0.3)
    B, K = 3, 40
    z = torch.randn(B, K, 128, dtype=torch.float64)
    ident = torch.zeros(B, K, 7, dtype=torch.float64)
    ident[..., 6] = 1
    t_raw, q_raw = dec(torch.zeros(B, K, 128, dtype=torch.float64), z, ident)
    assert (t_raw.norm(dim=-1) > 1e-3).all()  # unanchored: not the identity
    dec.anchor = True
    t0, q0 = dec(torch.zeros(B, K, 128, dtype=torch.float64), z, ident)
    torch.testing.assert_close(t0, torch.zeros_like(t0), atol=1e-12, rtol=0)
    torch.testing.assert_close(q0[..., 3].abs(), torch.ones(B, K, dtype=torch.float64), atol=1e-12, rtol=0)
    dz, T = torch.randn(B, K, 128, dtype=torch.float64), torch.randn(B, K, 7, dtype=torch.float64)
    t, q = dec(dz, z, T)
    dec.anchor = False
    td, qd = dec(dz, z, T)
    Rd, Ra = quaternion_to_matrix(qd), quaternion_to_matrix(q_raw)
    R = Rd @ Ra.transpose(-1, -2)
    torch.testing.assert_close(quaternion_to_matrix(q), R, atol=1e-10, rtol=0)
    torch.testing.assert_close(t, td - (R @ t_raw[..., None])[..., 0], atol=1e-10, rtol=0)
    # as LBS transforms about a centre c: x -> R_d (R_a^T (x - c - t_a)) + c + t_d
    x, c = torch.randn(B, K, 3, dtype=torch.float64), torch.randn(B, K, 3, dtype=torch.float64)
    inv_a = (Ra.transpose(-1, -2) @ (x - c - t_raw)[..., None])[..., 0] + c
    want = (Rd @ (inv_a - c)[..., None])[..., 0] + c + td
    got = (quaternion_to_matrix(q) @ (x - c)[..., None])[..., 0] + c + t
    torch.testing.assert_close(got, want, atol=1e-10, rtol=0)


def test_anchor_flag_travels_with_the_weights(tmp_path):
    """decoder.anchored is saved; weights without it (written before it existed) load unanchored."""
    from sfpt_warp.checkpoint import load_tensors, save_tensors
    from sfpt_warp.transfer import load_model
    from sfpt_warp.weights import DEFAULT_WEIGHTS

    old = {k: v for k, v in load_tensors(DEFAULT_WEIGHTS).items() if k != "decoder.anchored"}
    save_tensors(tmp_path / "old.safetensors", old)  # weights written before the anchor existed
    assert load_model(tmp_path / "old.safetensors").decoder.anchor is False
    assert load_model(DEFAULT_WEIGHTS).decoder.anchor is False
    m = load_model(DEFAULT_WEIGHTS)
    m.decoder.anchor = True
    save_tensors(tmp_path / "a.safetensors", dict(m.state_dict()))
    assert load_model(tmp_path / "a.safetensors").decoder.anchor is True


def _random_decoder():
    from sfpt_warp.model import TransformationDecoder

    torch.manual_seed(1)
    dec = TransformationDecoder().double()
    for p in dec.parameters():  # far from the identity initialisation
        p.data.normal_(0, 0.3)
    return dec


def test_self_correction_formula_and_exact_self_transfer():
    """TransformationDecoder.correction (α_r, α_t): the target's output corrected by the decoder's
    error on the source itself, t = t̂ + α_t (t^s − t̂^s), q = nlerp(1, q^s q̂^s*, α_r) ⊗ q̂ (float64,
    recomputed here); with (1, 1) a source decoded onto itself returns its own transforms exactly."""
    from sfpt_warp.model import quat_mul

    dec = _random_decoder()
    B, K = 2, 40
    g = torch.Generator().manual_seed(0)
    dz, z_t, z_s = (torch.randn(B, K, 128, generator=g, dtype=torch.float64) for _ in range(3))
    T = torch.randn(B, K, 7, generator=g, dtype=torch.float64)
    t_hat, q_hat = dec(dz, z_t, T)
    t_self, q_self = dec(dz, z_s, T)
    t_s, q_s = T[..., :3], T[..., 3:] / T[..., 3:].norm(dim=-1, keepdim=True)
    conj = torch.tensor([-1.0, -1.0, -1.0, 1.0], dtype=torch.float64)
    for a_r, a_t in [(1.0, 1.0), (0.5, 1.0), (0.0, 0.75), (0.3, 0.0)]:
        dec.correction = (a_r, a_t)
        t, q = dec(dz, z_t, T, z_src=z_s)
        torch.testing.assert_close(t, t_hat + a_t * (t_s - t_self), atol=1e-12, rtol=0)
        err = quat_mul(q_s, q_self * conj)
        err = err * torch.where(err[..., 3:] < 0, -1.0, 1.0)
        blend = (1 - a_r) * torch.tensor([0, 0, 0, 1.0], dtype=torch.float64) + a_r * err
        want = quat_mul(blend / blend.norm(dim=-1, keepdim=True), q_hat)
        torch.testing.assert_close(q, want, atol=1e-12, rtol=0)
        assert torch.allclose(q.norm(dim=-1), torch.ones(B, K, dtype=torch.float64), atol=1e-12)
    dec.correction = (1.0, 1.0)
    t, q = dec(dz, z_s, T, z_src=z_s)  # the source onto itself: its own transforms
    torch.testing.assert_close(t, t_s, atol=1e-12, rtol=0)
    torch.testing.assert_close((q * q_s).sum(-1).abs(), torch.ones(B, K, dtype=torch.float64), atol=1e-12, rtol=0)
    # gradients are finite where the decoder's self-error is exactly the identity (nlerp has no kink there)
    dec.correction = (0.5, 1.0)
    dzg = dz.clone().requires_grad_(True)
    t, q = dec(dzg, z_s, torch.cat([t_self, q_self], -1).detach(), z_src=z_s)
    (t.sum() + q.sum()).backward()
    assert torch.isfinite(dzg.grad).all()


def test_self_correction_needs_the_source_code_and_travels_with_the_weights(tmp_path):
    """Off by default (older weights load with (0, 0)); on, the source's rest code is required;
    strengths outside [0, 1] are refused; the setting is saved in the weights."""
    from sfpt_warp.checkpoint import load_tensors, save_tensors
    from sfpt_warp.train import TrainConfig
    from sfpt_warp.transfer import load_model
    from sfpt_warp.weights import DEFAULT_WEIGHTS

    dec = _random_decoder()
    z, T = torch.randn(1, 40, 128, dtype=torch.float64), torch.randn(1, 40, 7, dtype=torch.float64)
    assert dec.correction == (0.0, 0.0)
    dec(z, z, T)  # off: no source code needed
    dec.correction = (0.0, 1.0)
    with pytest.raises(ValueError, match="needs z_src"):
        dec(z, z, T)
    for bad in [(1.5, 0.0), (0.0, -0.1)]:
        with pytest.raises(ValueError, match=r"\[0, 1\]"):
            dec.correction = bad
    with pytest.raises(InputError, match="decoder_correction"):
        TrainConfig(decoder_correction=[1.0])
    m = load_model(DEFAULT_WEIGHTS)
    m.decoder.correction = (0.5, 1.0)
    save_tensors(tmp_path / "c.safetensors", dict(m.state_dict()))
    assert load_model(tmp_path / "c.safetensors").decoder.correction == (0.5, 1.0)
    old = {k: v for k, v in load_tensors(DEFAULT_WEIGHTS).items() if k != "decoder.self_correction"}
    save_tensors(tmp_path / "old.safetensors", old)  # weights written before the correction existed
    assert load_model(tmp_path / "old.safetensors").decoder.correction == (0.0, 0.0)
    assert load_model(DEFAULT_WEIGHTS).decoder.correction == (1.0, 1.0)  # the shipped (stage-4) weights
