"""Tests of sfpt_warp.refine: loss decrease (against a float64 plain-torch recomputation), no drift at
an exact rigid solution, edge repair on a corrupted hand-made case, early stopping, padded batches,
errors, and one real anny pair (noisy ground-truth transforms) where PMD must drop."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from sfpt_warp.errors import InputError
from sfpt_warp.evaluate.metrics import edge_length_change, pmd
from sfpt_warp.evaluate.synthetic import tube_mesh
from sfpt_warp.mesh.topology import unique_edges
from sfpt_warp.reference import edge_length_loss as ref_edges
from sfpt_warp.reference import lbs as ref_lbs
from sfpt_warp.reference.rotations import quat_to_matrix
from sfpt_warp.refine import delta_quat, quat_mul, refine_transforms

F64 = torch.float64


def _tube(n_rings=16, n_seg=8, radius=0.06):
    """Tube along Y (height 1) with 3 parts: lower [.., -0.15), middle [-0.15, 0.15), upper; 1-ring blends."""
    v, f = tube_mesh(radius, n_rings, n_seg)
    e = unique_edges(f)
    y = v[:, 1]
    lab = np.where(y < -0.15, 0, np.where(y < 0.15, 1, 2))
    w = np.eye(3)[lab]
    acc = w.copy()  # one smoothing pass: soft weights at the part boundaries
    np.add.at(acc, e[:, 0], w[e[:, 1]])
    np.add.at(acc, e[:, 1], w[e[:, 0]])
    w = acc / acc.sum(1, keepdims=True)
    return v, f, e, w


def _inputs(device, dtype=F64):
    v, f, e, w = _tube()
    rest = torch.tensor(v, dtype=dtype, device=device)[None]
    weights = torch.tensor(w, dtype=dtype, device=device)[None]
    centres = torch.einsum("bnk,bnc->bkc", weights, rest) / weights.sum(1)[..., None]
    edges = torch.tensor(e, device=device)[None]
    return rest, weights, centres, edges, f


def _identity(B, K, device, dtype=F64):
    q = torch.zeros(B, K, 4, dtype=dtype, device=device)
    q[..., 3] = 1
    return q, torch.zeros(B, K, 3, dtype=dtype, device=device)


def _loss64(rest, w, c, q, t, edges, q0, t0, w_prior, w_edge):
    """The refinement loss recomputed independently in float64 with the plain-torch reference ops."""
    r, w, c = rest.double(), w.double(), c.double()
    posed = ref_lbs(r, w, c, q.double(), t.double())
    anchor = ref_lbs(r, w, c, q0.double(), t0.double())
    prior = (posed - anchor).abs().sum(-1).mean(1)
    edge = ref_edges(posed, r, edges).mean(1)
    return w_prior * prior + w_edge * edge


def test_quaternion_helpers_match_matrices():
    g = torch.Generator().manual_seed(0)
    a = torch.nn.functional.normalize(torch.randn(5, 4, generator=g, dtype=F64), dim=-1)
    b = torch.nn.functional.normalize(torch.randn(5, 4, generator=g, dtype=F64), dim=-1)
    torch.testing.assert_close(quat_to_matrix(quat_mul(a, b)), quat_to_matrix(a) @ quat_to_matrix(b))
    d = torch.tensor([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [0.0, -2.0, 0.0]], dtype=F64)
    q = delta_quat(d)
    torch.testing.assert_close(q.norm(dim=-1), torch.ones(3, dtype=F64))
    angle = 2 * torch.atan2(q[:, :3].norm(dim=-1), q[:, 3])
    torch.testing.assert_close(angle, 2 * torch.atan(d.norm(dim=-1) / 2))


def test_lowers_the_loss_it_reports(device):
    rest, w, c, edges, _ = _inputs(device)
    q0, t0 = _identity(1, 3, device)
    t0[0, 1, 0] = 0.03  # the middle part slides sideways: two torn boundaries
    q, t, info = refine_transforms(rest, w, c, q0, t0, edges, steps=150, w_edge=50.0, tol=0)
    before = _loss64(rest, w, c, q0, t0, edges, q0, t0, 1.0, 50.0)
    after = _loss64(rest, w, c, q, t, edges, q0, t0, 1.0, 50.0)
    torch.testing.assert_close(info.loss_init.cpu(), before.cpu(), rtol=1e-6, atol=1e-9)
    torch.testing.assert_close(info.loss_final.cpu(), after.cpu(), rtol=1e-6, atol=1e-9)
    assert float(after) < 0.8 * float(before)
    assert int(info.steps[0]) == 150 and len(info.history) == 150
    assert q.device == rest.device and torch.allclose(q.norm(dim=-1), torch.ones((), dtype=F64, device=device))


def test_edge_term_repairs_a_corrupted_case(device):
    """Truth: the straight tube (identity). Corrupt the middle part (rotation + slide); refinement
    must lower the edge distortion and the distance to the truth."""
    rest, w, c, edges, f = _inputs(device)
    q0, t0 = _identity(1, 3, device)
    ang = math.radians(12)
    q0[0, 1] = torch.tensor([0, 0, math.sin(ang / 2), math.cos(ang / 2)], dtype=F64)
    t0[0, 1] = torch.tensor([0.02, 0.01, 0.0], dtype=F64)
    q, t, info = refine_transforms(rest, w, c, q0, t0, edges, w_edge=20.0)
    lbs_np = lambda q_, t_: ref_lbs(rest, w, c, q_, t_)[0].cpu().numpy()  # noqa: E731
    r_np, e_np = rest[0].cpu().numpy(), edges[0].cpu().numpy()
    corrupted, refined = lbs_np(q0, t0), lbs_np(q, t)
    assert edge_length_change(refined, r_np, e_np) < 0.5 * edge_length_change(corrupted, r_np, e_np)
    assert pmd(refined, r_np, r_np) < 0.7 * pmd(corrupted, r_np, r_np)
    assert float(info.terms_final["edge"][0]) < 0.5 * float(info.terms_init["edge"][0])


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_exact_rigid_solution_does_not_drift(device, dtype):
    """All parts share one rigid motion: edges are preserved exactly, prior and pseudo are 0 at the
    start, so the refined transforms must be the initial ones."""
    rest, w, c, edges, _ = _inputs(device, dtype)
    axis = torch.nn.functional.normalize(torch.tensor([0.3, 1.0, -0.2], dtype=dtype), dim=0)
    qr = torch.cat([axis * math.sin(0.4), torch.tensor([math.cos(0.4)], dtype=dtype)]).to(device)
    q0 = qr.expand(1, 3, 4).clone()
    R = quat_to_matrix(qr)
    shift = torch.tensor([0.1, -0.05, 0.2], dtype=dtype, device=device)
    # same rigid motion x -> R x + shift about every centre: t_k = R c_k + shift - c_k
    t0 = (c @ R.T + shift - c).contiguous()
    q, t, info = refine_transforms(rest, w, c, q0, t0, edges, source=(q0.clone(), t0.clone()), steps=50)
    tol = 1e-6 if dtype == F64 else 2e-5
    assert float(info.loss_init.max()) < tol
    torch.testing.assert_close(q, q0, atol=tol, rtol=0)
    torch.testing.assert_close(t, t0, atol=tol, rtol=0)


def test_early_stopping_stops(device):
    rest, w, c, edges, _ = _inputs(device)
    q0, t0 = _identity(1, 3, device)
    t0[0, 1, 0] = 0.03
    # a weak prior lets the edge term pull the displaced part back: real progress, then a stop
    _, _, info = refine_transforms(rest, w, c, q0, t0, edges, steps=300, tol=1e-3, patience=10, w_prior=0.1)
    assert bool(info.converged[0]) and 10 < int(info.steps[0]) < 300
    assert float(info.loss_final[0]) < 0.5 * float(info.loss_init[0])
    assert info.time_s > 0 and info["steps"] is info.steps
    _, _, full = refine_transforms(rest, w, c, q0, t0, edges, steps=40, tol=0)
    assert int(full.steps[0]) == 40 and not bool(full.converged[0])
    # steps=0: evaluation only, the input comes back
    q, t, none = refine_transforms(rest, w, c, q0, t0, edges, steps=0)
    assert int(none.steps[0]) == 0
    torch.testing.assert_close(t, t0)


def _padded_pair(device):
    """B=2: the 3-part tube and a short tube padded to its size, each with displaced parts.
    Returns (batched refine_transforms arguments, (first alone), (second alone unpadded))."""
    rest, w, c, edges, _ = _inputs(device)
    v2, f2 = tube_mesh(0.08, 10, 8)
    e2 = unique_edges(f2)
    y = v2[:, 1]
    w2 = np.eye(3)[np.where(y < -0.2, 0, np.where(y < 0.2, 1, 2))]
    N, E = rest.shape[1], edges.shape[1]
    rest2 = torch.zeros(1, N, 3, dtype=F64, device=device)
    rest2[0, : len(v2)] = torch.tensor(v2, device=device)
    wt2 = torch.zeros(1, N, 3, dtype=F64, device=device)
    wt2[0, : len(v2)] = torch.tensor(w2, device=device)
    ed2 = torch.full((1, E, 2), -1, dtype=torch.int64, device=device)
    ed2[0, : len(e2)] = torch.tensor(e2, device=device)
    c2 = torch.einsum("bnk,bnc->bkc", wt2, rest2) / wt2.sum(1)[..., None]
    q0, t0 = _identity(2, 3, device)
    t0[0, 1, 0], t0[1, 2, 2] = 0.03, -0.02
    q0[1, 0] = torch.tensor([0.1, 0, 0, math.sqrt(1 - 0.01)], dtype=F64)
    n_verts = torch.tensor([N, len(v2)], dtype=torch.int32, device=device)
    n_edges = torch.tensor([E, len(e2)], dtype=torch.int32, device=device)
    batch = (torch.cat([rest, rest2]), torch.cat([w, wt2]), torch.cat([c, c2]), q0, t0, torch.cat([edges, ed2]))
    first = (rest, w, c, q0[:1], t0[:1], edges)
    second = (rest2[:, : len(v2)], wt2[:, : len(v2)], c2, q0[1:], t0[1:], ed2[:, : len(e2)])
    return batch, dict(n_verts=n_verts, n_edges=n_edges), first, second


def test_padded_batch_equals_one_at_a_time(device):
    """B=2: a short tube padded to a long one's size; each result equals its unpadded single run."""
    batch, counts, first, second = _padded_pair(device)
    kw = dict(steps=60, tol=1e-4, patience=5, w_prior=0.1)  # both improve, then stop at different steps
    qb, tb, ib = refine_transforms(*batch, **counts, **kw)
    qa, ta, ia = refine_transforms(*first, **kw)
    qs, ts, is_ = refine_transforms(*second, **kw)
    # CUDA: the edge term's backward adds each vertex's edges with atomics, in no fixed order, and
    # the L1 terms carry such 1e-16 differences on (docs/refine.md): the same batch run twice differs
    # by up to |dq| 2.8e-4, |dt| 7.4e-5 with this setting eagerly (H100, session 12), and by |dq| 2.8e-4
    # as the CUDA graph that is the default there (H200, session 13); on the CPU the loop is exact
    atol = 1e-9 if device == "cpu" else 3e-3
    torch.testing.assert_close(qb, torch.cat([qa, qs]), atol=atol, rtol=0)
    torch.testing.assert_close(tb, torch.cat([ta, ts]), atol=atol, rtol=0)
    assert ib.steps.tolist() == [int(ia.steps[0]), int(is_.steps[0])]
    assert ib.steps[0] != ib.steps[1] and bool(ib.converged.all())  # one stops while the other runs on
    assert bool((ib.loss_final < 0.5 * ib.loss_init).all())


def test_cuda_graph_matches_eager(device):
    """On CUDA the steps run as one captured graph (the default there): the same iterates as the
    eager loop where the loop is deterministic (optimise_weights: to 1e-9), and within the eager
    loop's own run-to-run spread where the L1 terms amplify the atomics' rounding (w_prior 0.1: on
    an H100 graph vs eager |dq| 6e-3, eager vs eager again 4e-3, docs/refine.md); graph=True needs CUDA."""
    batch, counts, _, _ = _padded_pair(device)
    if device == "cpu":
        with pytest.raises(InputError, match="graph=True needs CUDA"):
            refine_transforms(*batch, **counts, steps=10, graph=True)
        return
    for kw in (dict(steps=60, tol=0.0, w_prior=0.1), dict(steps=60, tol=1e-4, patience=5, w_prior=0.1),
               dict(steps=40, tol=0.0, optimise_weights=True)):
        with warnings.catch_warnings():
            warnings.filterwarnings("error", message=".*CUDA graph capture failed")  # a failure here
            qg, tg, ig = refine_transforms(*batch, **counts, **kw, graph=True)
            qd, td, idf = refine_transforms(*batch, **counts, **kw)  # the default on CUDA: the graph
        qe, te, ie = refine_transforms(*batch, **counts, **kw, graph=False)
        assert len(ig.history) == int(ig.steps.max()) and len(idf.history) == int(idf.steps.max())
        if kw.get("optimise_weights"):
            for a, b in ((qg, qe), (tg, te), (ig.weights, ie.weights), (qd, qe)):
                torch.testing.assert_close(a, b, atol=1e-9, rtol=0)
            assert ig.steps.tolist() == ie.steps.tolist()
            np.testing.assert_allclose(ig.history, ie.history, rtol=1e-9, atol=1e-12)
        else:
            for q, t, i in ((qg, tg, ig), (qd, td, idf)):
                assert float((q - qe).abs().max()) < 3e-2 and float((t - te).abs().max()) < 1e-2
                assert np.abs(i.steps.cpu().numpy() - ie.steps.cpu().numpy()).max() <= 10
                n = min(len(i.history), len(ie.history))
                np.testing.assert_allclose(i.history[:n], ie.history[:n], atol=3e-3, rtol=0)


def test_optimise_weights_returns_simplex_weights(device):
    rest, w, c, edges, _ = _inputs(device)
    q0, t0 = _identity(1, 3, device)
    t0[0, 1, 0] = 0.03
    _, _, info = refine_transforms(rest, w, c, q0, t0, edges, steps=20, tol=0, optimise_weights=True)
    assert info.weights.shape == w.shape
    torch.testing.assert_close(info.weights.sum(-1), torch.ones_like(w[..., 0]))
    assert float(info.loss_final[0]) <= float(info.loss_init[0])


def test_bad_input_raises_clear_errors():
    rest, w, c, edges, _ = _inputs("cpu")
    q0, t0 = _identity(1, 3, "cpu")
    cases = [
        (dict(rest=rest[0]), "rest must have shape"),
        (dict(quats=q0[..., :3]), "quats must have shape"),
        (dict(translations=t0[:, :2]), "translations must have shape"),
        (dict(centres=c.float()), "centres is torch.float32"),
        (dict(edges=edges[..., :1]), "edges must have shape"),
        (dict(edges=edges.double()), "edges must be int32 or int64"),
        (dict(n_verts=torch.tensor([1000])), "n_verts must lie in"),
        (dict(source=(q0,)), "source must be a (rotations, translations) pair"),
        (dict(source=(q0[..., :3], t0)), "source rotations must have shape"),
        (dict(quats=torch.full_like(q0, float("nan"))), "quats holds NaN"),
        (dict(steps=-1), "steps >= 0"),
    ]
    base = dict(rest=rest, weights=w, centres=c, quats=q0, translations=t0, edges=edges)
    for change, msg in cases:
        with pytest.raises(InputError, match=msg.replace("(", r"\(").replace(")", r"\)")):
            kw = {**base, **change}
            extra = {k: kw.pop(k) for k in ("n_verts", "source", "steps") if k in kw}
            refine_transforms(**kw, **extra)


def test_anny_pair_noisy_ground_truth_pmd_drops(shared_dir):
    """Real data: one held-out anny pair; GT part transforms + 10 deg / 1 % noise; PMD must drop."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from bench_refine import proxy_case, run_case

    from sfpt_warp.evaluate.anny_example import anny_test_pairs

    pair = anny_test_pairs(1, shared_dir, n_clips=1, progress=False)[0]
    row = run_case(proxy_case(pair, 10.0, 1.0, 0, "cpu"), "cpu", {})
    assert row["after"] < 0.97 * row["before"], row
    assert row["steps"] <= 300


def test_adam_matches_torch_adam(device):
    """The refinement's own Adam (tensor scalars, the same arithmetic eager and in a CUDA graph)
    takes torch.optim.Adam's steps (float64, 50 steps on a badly scaled quadratic)."""
    from sfpt_warp.refine import _Adam

    g = torch.Generator().manual_seed(0)
    scale = torch.rand(2, 5, 3, generator=g, dtype=F64).to(device) * 10 + 0.1
    target = torch.randn(2, 5, 3, generator=g, dtype=F64).to(device)
    a = torch.zeros(2, 5, 3, dtype=F64, device=device, requires_grad=True)
    b = torch.zeros(2, 5, 3, dtype=F64, device=device, requires_grad=True)
    ours, ref = _Adam([a], lr=0.05), torch.optim.Adam([b], lr=0.05)
    for _ in range(50):
        for p, opt in ((a, ours), (b, ref)):
            opt.zero_grad()
            (scale * (p - target).square()).sum().backward()
            opt.step()
    torch.testing.assert_close(a, b, atol=1e-12, rtol=1e-12)
    before, after = (scale * target.square()).sum(), (scale * (a.detach() - target).square()).sum()
    assert float(after) < 0.5 * float(before)  # and it minimises
