"""The joint LBS fit of the part transforms (sfpt_warp.source_fit, on the Warp kernels of
sfpt_kernels.lbs_fit), against float64 references: autograd's Gauss-Newton step, LBS-made poses,
and the plain-torch fit of sfpt_warp.reference.source_fit."""

from __future__ import annotations

import math

import pytest
import torch

from conftest import needs_warp_cpu
from sfpt_warp.model import SFPT, quaternion_to_matrix, with_optional_state
from sfpt_warp.reference import lbs, part_centroids, weighted_procrustes
from sfpt_warp.reference import source_fit as torch_fit
from sfpt_warp.reference.source_fit import moments
from sfpt_warp.source_fit import fit_lbs_transforms, lbs_residual

D = torch.float64


def _case(B=2, N=200, K=5, seed=0, sharp=3.0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(B, N, 3, generator=g, dtype=D) * 0.3
    W = torch.softmax(torch.randn(B, N, K, generator=g, dtype=D) * sharp, -1)
    C = part_centroids(x, W)
    R = quaternion_to_matrix(torch.randn(B, K, 4, generator=g, dtype=D))
    t = torch.randn(B, K, 3, generator=g, dtype=D) * 0.1
    return x, W, C, R, t, g


def _skew(v):
    """(..., 3) → (..., 3, 3) with ``_skew(a) @ b = a × b``."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], -1).unflatten(-1, (3, 3))


def _pose(x, W, C, R, t):
    """The posed mesh by the plain-torch reference LBS (independent of the code under test)."""
    return lbs(x, W, C, R, t)


def test_residual_is_reference_lbs_minus_posed_and_zero_on_padding():
    x, W, C, R, t, g = _case(B=2, N=40, K=4, seed=9)
    p = torch.randn(x.shape, generator=g, dtype=D)
    mask = torch.ones(2, 40, dtype=D)
    mask[1, 25:] = 0
    r = lbs_residual(x, p, W, C, R, t, mask)
    torch.testing.assert_close(r, (lbs(x, W, C, R, t) - p) * mask[..., None])
    assert (r[1, 25:] == 0).all()


def test_moments_match_the_definition():
    x, W, *_ = _case(B=2, N=50, K=4)
    M0, M1, M2 = moments(W, x)
    torch.testing.assert_close(M0, torch.einsum("bnk,bnl->bkl", W, W))
    torch.testing.assert_close(M1, torch.einsum("bnk,bnl,bni->bkli", W, W, x))
    torch.testing.assert_close(M2, torch.einsum("bnk,bnl,bni,bnj->bklij", W, W, x, x))


def test_recovers_the_transforms_that_made_the_pose():
    x, W, C, R_true, t_true, _ = _case()
    p = _pose(x, W, C, R_true, t_true)
    R0, t0 = weighted_procrustes(x, p, W)  # per-part: biased with soft weights
    assert (R0 - R_true).abs().max() > 1e-2
    R, t, info = fit_lbs_transforms(x, p, W, C, R0, t0, iters=8)
    assert (info.mse_final < 1e-20).all() and (info.mse_init > 1e-4).all()
    torch.testing.assert_close(R, R_true, atol=1e-9, rtol=0)
    torch.testing.assert_close(t, t_true, atol=1e-9, rtol=0)


def test_a_half_turn_part_is_recovered():
    x, W, C, R_true, t_true, _ = _case(K=4, sharp=4.0, seed=3)
    R_true[:, 2] = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=D))  # 180° about x
    p = _pose(x, W, C, R_true, t_true)
    R0, t0 = weighted_procrustes(x, p, W)
    R, t, info = fit_lbs_transforms(x, p, W, C, R0, t0, iters=10)
    assert (info.mse_final < 1e-18).all()
    torch.testing.assert_close(R, R_true, atol=1e-8, rtol=0)


def test_one_undamped_step_is_the_gauss_newton_step_of_autograd():
    """The normal equations from the moments equal JᵀJ and Jᵀr of autograd's Jacobian."""
    x, W, C, R_true, t_true, g = _case(B=1, N=60, K=3, seed=5)
    p = _pose(x, W, C, R_true, t_true) + 0.01 * torch.randn(x.shape, generator=g, dtype=D)
    R0, t0 = weighted_procrustes(x, p, W)
    n = x.shape[1]

    def residual(delta):  # δ (K, 6) → r (N·3) / sqrt(n), rotation increments on the left
        d = delta.reshape(-1, 6)
        R = torch.linalg.matrix_exp(_skew(d[:, :3]))[None] @ R0
        r = lbs_residual(x, p, W, C, R, t0 + d[None, :, 3:], torch.ones(1, n, dtype=D))
        return r.reshape(-1) / math.sqrt(n)

    z = torch.zeros(3 * 6, dtype=D)
    J = torch.autograd.functional.jacobian(residual, z)
    step = -torch.linalg.solve(J.T @ J, J.T @ residual(z)).reshape(3, 6)
    R_ref = torch.linalg.matrix_exp(_skew(step[:, :3]))[None] @ R0
    R, t, info = fit_lbs_transforms(x, p, W, C, R0, t0, iters=1, damping=0.0, tol=0.0)
    assert info.accepted.item() == 1
    torch.testing.assert_close(R, R_ref, atol=1e-10, rtol=0)
    torch.testing.assert_close(t, t0 + step[None, :, 3:], atol=1e-10, rtol=0)


def test_energy_never_rises_and_the_prior_holds_the_start():
    x, W, C, R_true, t_true, g = _case(seed=2)
    p = _pose(x, W, C, R_true, t_true) + 0.05 * torch.randn(x.shape, generator=g, dtype=D)  # not representable
    R0, t0 = weighted_procrustes(x, p, W)
    moved = []
    for mu in (0.0, 1.0, 1e4):
        R, t, info = fit_lbs_transforms(x, p, W, C, R0, t0, iters=6, mu=mu)
        assert (info.energy_final <= info.energy_init).all()
        moved.append(((R - R0).abs().max().item(), (t - t0).abs().max().item()))
    assert moved[0][0] > moved[1][0] > moved[2][0] and moved[2][0] < 1e-3 and moved[2][1] < 1e-3
    # without a prior the data term drops; with the prior the data term drops less
    _, _, i0 = fit_lbs_transforms(x, p, W, C, R0, t0, iters=6)
    _, _, i1 = fit_lbs_transforms(x, p, W, C, R0, t0, iters=6, mu=1.0)
    assert (i0.mse_final < i1.mse_final).all() and (i1.mse_final < i1.mse_init).all()


def test_identity_and_an_empty_part_stay_put():
    x, W, C, *_ = _case(K=5)
    W = W.clone()
    W[..., 3] = 0.0
    W = W / W.sum(-1, keepdim=True)
    C = part_centroids(x, W)
    R0 = torch.eye(3, dtype=D).expand(2, 5, 3, 3).clone()
    t0 = torch.zeros(2, 5, 3, dtype=D)
    R, t, info = fit_lbs_transforms(x, x.clone(), W, C, R0, t0, iters=3)
    torch.testing.assert_close(R, R0, atol=1e-12, rtol=0)
    torch.testing.assert_close(t, t0, atol=1e-12, rtol=0)
    # a posed mesh: the empty part has no data and must not move (nor become NaN)
    R_true = quaternion_to_matrix(torch.randn(2, 5, 4, dtype=D, generator=torch.Generator().manual_seed(1)))
    p = _pose(x, W, C, R_true, torch.zeros(2, 5, 3, dtype=D))
    R1, t1 = weighted_procrustes(x, p, W)
    R, t, info = fit_lbs_transforms(x, p, W, C, R1, t1, iters=5)
    assert torch.isfinite(R).all() and torch.isfinite(t).all()
    torch.testing.assert_close(R[:, 3], R1[:, 3], atol=1e-9, rtol=0)
    torch.testing.assert_close(t[:, 3], t1[:, 3], atol=1e-9, rtol=0)


def test_padded_batch_equals_each_mesh_alone_and_float32_in_float32_out():
    x, W, C, R_true, t_true, g = _case(B=2, N=120, K=4, seed=7)
    p = _pose(x, W, C, R_true, t_true) + 0.02 * torch.randn(x.shape, generator=g, dtype=D)
    n = torch.tensor([120, 80])
    x2, p2, W2 = x.clone(), p.clone(), W.clone()
    x2[1, 80:], p2[1, 80:], W2[1, 80:] = 1e3, -1e3, 0.25  # garbage in the padding
    C2 = part_centroids(x2, W2, n_verts=n)
    R0, t0 = weighted_procrustes(x2, p2, W2, n_verts=n)
    R, t, _ = fit_lbs_transforms(x2, p2, W2, C2, R0, t0, n_verts=n, iters=4, mu=0.5)
    for b in range(2):
        m = int(n[b])
        Rb, tb, _ = fit_lbs_transforms(x2[b:b + 1, :m], p2[b:b + 1, :m], W2[b:b + 1, :m], C2[b:b + 1],
                                       R0[b:b + 1], t0[b:b + 1], iters=4, mu=0.5)
        torch.testing.assert_close(R[b:b + 1], Rb, atol=1e-10, rtol=0)
        torch.testing.assert_close(t[b:b + 1], tb, atol=1e-10, rtol=0)
    R32, t32, _ = fit_lbs_transforms(x.float(), p.float(), W.float(), C.float(), R0.float(), t0.float(), iters=2)
    assert R32.dtype == torch.float32 and t32.dtype == torch.float32


def test_one_strength_per_mesh_equals_each_mesh_alone():
    """mu as a (B,) tensor: each mesh fitted with its own prior, as if alone (a zero = no prior)."""
    x, W, C, R_true, t_true, g = _case(B=3, N=90, K=4, seed=11)
    p = _pose(x, W, C, R_true, t_true) + 0.03 * torch.randn(x.shape, generator=g, dtype=D)
    R0, t0 = weighted_procrustes(x, p, W)
    mus = [0.5, 0.0, 0.05]
    R, t, info = fit_lbs_transforms(x, p, W, C, R0, t0, iters=4, mu=torch.tensor(mus), tol=0)  # same steps
    for b, mu in enumerate(mus):
        Rb, tb, ib = fit_lbs_transforms(x[b:b + 1], p[b:b + 1], W[b:b + 1], C[b:b + 1], R0[b:b + 1], t0[b:b + 1],
                                        iters=4, mu=mu, tol=0)
        torch.testing.assert_close(R[b:b + 1], Rb, atol=1e-10, rtol=0)
        torch.testing.assert_close(t[b:b + 1], tb, atol=1e-10, rtol=0)
        torch.testing.assert_close(info.energy_final[b:b + 1], ib.energy_final, atol=0, rtol=1e-8)


def _pieces(n_pieces: int):
    """A mesh of ``n_pieces`` disjoint tubes stacked along +Y (vertices, faces), as a MeshBatch."""
    import numpy as np

    from sfpt_warp.batch import collate_meshes
    from sfpt_warp.evaluate.synthetic import tube_mesh

    v, f = tube_mesh(0.1)
    vs = [np.asarray(v) * [1, 1.0 / n_pieces, 1] + [0, k / n_pieces, 0] for k in range(n_pieces)]
    fs = [np.asarray(f) + k * len(v) for k in range(n_pieces)]
    return collate_meshes([(np.concatenate(vs), np.concatenate(fs))], "cpu")


def test_one_piece_sources_get_their_own_prior_at_inference():
    """SFPT.source_fit_whole: the fit's μ for a source whose largest piece holds >= half of it,
    in eval mode only; travels with the weights; the pieces are counted from the faces."""
    from dataclasses import replace

    from sfpt_warp.batch import largest_piece_fraction, stack_meshes
    from sfpt_warp.model import WHOLE_PIECE

    one, three = _pieces(1), _pieces(3)
    assert largest_piece_fraction(one).tolist() == [1.0]
    assert largest_piece_fraction(three) == pytest.approx([1 / 3])
    assert largest_piece_fraction(stack_meshes([one, three])) == pytest.approx([1.0, 1 / 3])
    assert WHOLE_PIECE == 0.5
    m = SFPT().eval()
    m.source_fit_setting = (4, 0.1)
    assert m.source_fit_whole is None and m._fit_strengths(one, 0.1) == 0.1  # off: one μ for all
    with pytest.raises(ValueError):
        m.source_fit_whole = -0.5
    m.source_fit_whole = 0.02
    both = stack_meshes([one, three])
    assert m._fit_strengths(both, 0.1).tolist() == [0.02, 0.1]
    frames = replace(one, verts=one.verts.expand(3, -1, -1), n_verts=one.n_verts.expand(3))  # frames of one source
    assert m._fit_strengths(frames, 0.1).tolist() == [0.02] * 3
    m.train()
    assert m._fit_strengths(both, 0.1) == 0.1  # training keeps the config's μ
    m2 = SFPT()
    m2.load_state_dict(m.state_dict())
    assert m2.source_fit_whole == 0.02
    assert "source_fit_whole_mu" in with_optional_state({}) and float(with_optional_state({})["source_fit_whole_mu"]) < 0

    # in eval mode the one-piece source's transforms are those of the plain setting with that μ
    g = torch.Generator().manual_seed(3)
    W = torch.softmax(torch.randn(1, one.max_verts, 40, generator=g) * 3, -1)
    posed = one.with_verts(one.verts + 0.02 * torch.randn(one.verts.shape, generator=g))
    m.eval()
    got = m.source_transforms(one, posed, W)
    m.source_fit_whole, m.source_fit_setting = None, (4, 0.02)
    want = m.source_transforms(one, posed, W)
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b, atol=0, rtol=0)


def test_model_setting_travels_with_the_weights_and_lowers_the_source_error():
    from sfpt_warp.batch import collate_meshes
    from sfpt_warp.evaluate.synthetic import tube_mesh

    torch.manual_seed(0)
    m = SFPT().eval()
    assert m.source_fit_setting == (0, 0.0)
    assert "source_fit" in with_optional_state({})
    with pytest.raises(ValueError):
        m.source_fit_setting = (-1, 0.0)
    with pytest.raises(ValueError):
        m.source_fit_setting = (2, -1.0)
    m.source_fit_setting = (4, 0.0)
    m2 = SFPT()
    m2.load_state_dict(m.state_dict())
    assert m2.source_fit_setting == (4, 0.0)

    verts, faces = tube_mesh(0.1)  # a tube along +Y; two parts blended over its middle third
    verts = torch.as_tensor(verts, dtype=torch.float32)
    s_up = torch.sigmoid(verts[:, 1] * 12.0)
    W = torch.zeros(1, len(verts), 40)
    W[0, :, 0], W[0, :, 1] = 1 - s_up, s_up
    C = part_centroids(verts[None], W)
    a = 0.6
    R_true = torch.eye(3).repeat(1, 40, 1, 1)
    R_true[0, 1] = torch.tensor([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    t_true = torch.zeros(1, 40, 3)
    t_true[0, 1, 2] = 0.05
    bend = _pose(verts[None].double(), W.double(), C.double(), R_true.double(), t_true.double()).float()
    rest = collate_meshes([(verts.numpy(), faces)], "cpu")
    posed = collate_meshes([(bend[0].numpy(), faces)], "cpu")
    errs = []
    for setting in ((0, 0.0), (4, 0.0)):
        m.source_fit_setting = setting
        R, t, q, T = m.source_transforms(rest, posed, W)
        r = lbs_residual(rest.verts.double(), posed.verts.double(), W.double(), C.double(), R.double(),
                            t.double(), rest.mask.double())
        errs.append(r.square().sum(-1).mean().item())
        assert T.shape == (1, 40, 7) and torch.isfinite(T).all()
    assert errs[0] > 1e-5 and errs[1] < 1e-3 * errs[0]  # Procrustes per part is biased; the fit is exact


def test_set_inference_options_writes_only_the_settings(tmp_path):
    """benchmarks/set_inference_options.py: the shipped learned tensors and metadata unchanged."""
    import sys
    from pathlib import Path

    from safetensors import safe_open

    from sfpt_warp.checkpoint import load_tensors
    from sfpt_warp.transfer import load_model
    from sfpt_warp.weights import DEFAULT_WEIGHTS

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    try:
        import set_inference_options
    finally:
        sys.path.pop(0)
    out = tmp_path / "w.safetensors"
    assert set_inference_options.main([str(DEFAULT_WEIGHTS), "--source-fit", "3,0.5", "--correction", "0.5,1",
                                       "--upright", "40,80", "--fit-whole", "0.05", "--out", str(out)]) == 0
    m = load_model(out)
    assert m.source_fit_setting == (3, 0.5) and m.decoder.correction == (0.5, 1.0)
    assert m.upright_setting == (40.0, 80.0) and m.source_fit_whole == 0.05
    a, b = load_tensors(DEFAULT_WEIGHTS), load_tensors(out)
    changed = {k for k in b if k not in a or not torch.equal(a[k], b[k])}
    assert changed <= {"source_fit", "decoder.self_correction", "upright", "source_fit_whole_mu"}
    assert set_inference_options.main([str(out), "--fit-whole", "off"]) == 0
    assert load_model(out).source_fit_whole is None
    with safe_open(str(DEFAULT_WEIGHTS), "pt") as f0, safe_open(str(out), "pt") as f1:
        assert f0.metadata() == f1.metadata()


def test_train_config_source_fit_is_validated():
    from sfpt_warp.errors import InputError
    from sfpt_warp.train import TrainConfig

    assert TrainConfig(source_fit=[10, 0.1]).source_fit == [10, 0.1]
    for bad in ([10], [1.5, 0.1], [-1, 0.1], [3, -0.5], [True, 0.1], "10,0.1"):
        with pytest.raises(InputError, match="source_fit"):
            TrainConfig(source_fit=bad)


@needs_warp_cpu
def test_every_device_matches_the_float64_cpu_fit(device):
    """The fit on each test device (float32 in, float64 inside) equals the CPU float64 one."""
    x, W, C, R_true, t_true, g = _case(B=2, N=150, K=6, seed=11)
    p = _pose(x, W, C, R_true, t_true) + 0.02 * torch.randn(x.shape, generator=g, dtype=D)
    R0, t0 = weighted_procrustes(x, p, W)
    n = torch.tensor([150, 90])
    R_ref, t_ref, info_ref = fit_lbs_transforms(x, p, W, C, R0, t0, n_verts=n, iters=5, mu=0.1)
    args = [v.float().to(device) for v in (x, p, W, C, R0, t0)]
    R, t, info = fit_lbs_transforms(*args, n_verts=n.to(device), iters=5, mu=0.1)
    assert R.device.type == torch.device(device).type and R.dtype == torch.float32
    torch.testing.assert_close(R.cpu().double(), R_ref, atol=2e-5, rtol=0)
    torch.testing.assert_close(t.cpu().double(), t_ref, atol=2e-5, rtol=0)
    assert (info.energy_final.cpu() <= info.energy_init.cpu()).all()


@pytest.mark.parametrize("case", ["noisy", "padded_per_mesh_mu", "half_turn", "empty_part", "float32", "no_prior",
                                  "planar_part", "collinear_part"])
def test_equals_the_plain_torch_fit_step_by_step(case, device):
    """Same iterates as the torch reference (einsum normal equations) after 1..4 steps, so each
    step's acceptance, damping and transforms agree, not only the end point (later steps gain
    ~1e-16 of the objective here: their acceptance is decided by rounding)."""
    x, W, C, R_true, t_true, g = _case(B=3, N=160, K=6, seed=21)
    n, mu, dtype = None, 0.1, D
    if case == "half_turn":
        R_true[:, 2] = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=D))
    if case == "empty_part":
        W = W.clone()
        W[..., 4] = 0.0
        W = W / W.sum(-1, keepdim=True)
        C = part_centroids(x, W)
    if case in ("planar_part", "collinear_part"):  # the vertices that part 1 dominates on a plane / a line
        x = x.clone()
        own = W.argmax(-1) == 1
        x[..., 2][own] = 0.05
        if case == "collinear_part":
            x[..., 1][own] = -0.1
        C = part_centroids(x, W)
    p = _pose(x, W, C, R_true, t_true) + 0.02 * torch.randn(x.shape, generator=g, dtype=D)
    if case == "padded_per_mesh_mu":
        n, mu = torch.tensor([160, 100, 37]), torch.tensor([0.0, 0.03, 0.5], dtype=D)
    if case == "float32":
        dtype = torch.float32
    if case == "no_prior":
        mu = 0.0
    R0, t0 = weighted_procrustes(x, p, W, n_verts=n)
    args = [v.to(dtype) for v in (x, p, W, C, R0, t0)]
    for iters in range(1, 5):
        R_ref, t_ref, info_ref = torch_fit.fit_lbs_transforms(*args, n_verts=n, iters=iters, mu=mu, tol=0.0)
        dev = [v.to(device) for v in args]
        R, t, info = fit_lbs_transforms(*dev, n_verts=None if n is None else n.to(device), iters=iters,
                                        mu=mu.to(device) if torch.is_tensor(mu) else mu, tol=0.0)
        assert R.dtype == dtype and R.device.type == torch.device(device).type
        assert info.accepted.cpu().tolist() == info_ref["accepted"].tolist()
        atol = 1e-12 if dtype == D else 1e-6
        torch.testing.assert_close(R.cpu(), R_ref, atol=atol, rtol=0)
        torch.testing.assert_close(t.cpu(), t_ref, atol=atol, rtol=0)
        torch.testing.assert_close(info.energy_final.cpu(), info_ref["energy_final"], atol=0, rtol=1e-10)
        torch.testing.assert_close(info.mse_final.cpu(), info_ref["mse_final"], atol=0, rtol=1e-10)


def test_early_stop_matches_the_torch_fit_and_a_part_collapsed_to_a_point_stays_finite():
    x, W, C, R_true, t_true, _ = _case(B=2, N=120, K=4, seed=4)
    p = _pose(x, W, C, R_true, t_true)  # exactly representable: converges, then stops
    R0, t0 = weighted_procrustes(x, p, W)
    R, t, info = fit_lbs_transforms(x, p, W, C, R0, t0, iters=30, mu=0.0)
    R_ref, t_ref, info_ref = torch_fit.fit_lbs_transforms(x, p, W, C, R0, t0, iters=30, mu=0.0)
    torch.testing.assert_close(R, R_ref, atol=1e-12, rtol=0)
    assert (info.accepted < 30).all() and (info.mse_final < 1e-20).all()
    # the vertices of part 1 all at one point (its rotation is seen only through the blend with
    # its neighbours), undamped: the fit stays finite and never raises the energy
    x2 = x.clone()
    x2[:, W[0].argmax(-1) == 1] = x2[:, :1]
    R, t, info = fit_lbs_transforms(x2, p, W, C, R0, t0, iters=5, mu=0.0, damping=0.0)
    assert torch.isfinite(R).all() and torch.isfinite(t).all()
    assert (info.energy_final <= info.energy_init).all()
