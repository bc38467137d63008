"""Every loss term on hand-made cases: zero at the ground truth, known values, the documented behaviour."""

from __future__ import annotations

import numpy as np
import pytest
import roma
import torch
import trimesh

from sfpt_warp.batch import collate_meshes, collate_pairs
from sfpt_warp.data.sample import Character, PairSample
from sfpt_warp.losses import (
    LossConfig, centre_spread_loss, chamfer_squared, cycle_loss, edge_loss, farthest_point_sampling, influence_loss,
    masked_mesh_mean, pseudo_ground_truth, pseudo_loss, quaternion_l1, reconstruction_loss,
    skinning_contrastive_loss, symmetric_kl_matrix, total_loss, transformation_loss, transformation_targets,
)
from sfpt_warp.model import SFPT

DT = torch.float64


def _mesh(m):
    v = np.asarray(m.vertices, np.float64)
    v = v - (v.max(0) + v.min(0)) / 2
    return v / (v[:, 1].max() - v[:, 1].min()), np.asarray(m.faces, np.int64)


def test_masked_mesh_mean_weights_each_mesh_equally():
    values = torch.tensor([[1.0, 3.0, 99.0], [10.0, 99.0, 99.0]])
    mask = torch.tensor([[True, True, False], [True, False, False]])
    assert masked_mesh_mean(values, mask).item() == pytest.approx((2.0 + 10.0) / 2)
    assert masked_mesh_mean(values, mask, torch.tensor([False, True])).item() == pytest.approx(10.0)
    assert masked_mesh_mean(values, mask, torch.tensor([False, False])).item() == 0.0


def test_reconstruction_zero_at_gt_and_known_value_ignoring_padding(device):
    g = torch.Generator().manual_seed(0)
    gt = torch.randn(2, 5, 3, generator=g, dtype=DT).to(device)
    mask = torch.tensor([[True] * 5, [True, True, False, False, False]], device=device)
    assert reconstruction_loss(gt, gt, mask).item() == 0.0
    pred = gt + torch.tensor([0.1, -0.2, 0.0], dtype=DT, device=device)
    pred = torch.where(mask[..., None], pred, pred + 100.0)  # garbage on padding is ignored
    assert reconstruction_loss(pred, gt, mask).item() == pytest.approx(0.3)
    assert cycle_loss(pred, gt, mask).item() == pytest.approx(0.3)
    assert pseudo_loss(pred, gt, mask, torch.tensor([False, True], device=device)).item() == pytest.approx(0.3)


def test_quaternion_l1_is_sign_invariant_and_known():
    q = torch.nn.functional.normalize(torch.randn(10, 4, dtype=DT), dim=-1)
    torch.testing.assert_close(quaternion_l1(q, -q), torch.zeros(10, dtype=DT))
    a = torch.tensor([0.0, 0, 0, 1], dtype=DT)
    b = torch.tensor([0.0, 0, np.sin(0.5), np.cos(0.5)], dtype=DT)
    expect = np.sin(0.5) + (1 - np.cos(0.5))
    assert quaternion_l1(a, b).item() == pytest.approx(expect)
    assert quaternion_l1(a, -b).item() == pytest.approx(expect)


def _rigid_parts_case():
    """An icosphere cut into 4 hard parts by octant-ish labels, each moved by a known rigid transform
    about an arbitrary centre C_k: Y_i = R_k (X_i − C_k) + C_k + t_k for i in part k."""
    v, _ = _mesh(trimesh.creation.icosphere(2))
    X = torch.tensor(v, dtype=DT)[None]
    labels = (X[0, :, 0] > 0).long() + 2 * (X[0, :, 1] > 0).long()
    K = 4
    g = torch.Generator().manual_seed(3)
    q = torch.nn.functional.normalize(torch.randn(K, 4, generator=g, dtype=DT), dim=-1)
    R = roma.unitquat_to_rotmat(q)
    t = torch.randn(K, 3, generator=g, dtype=DT) * 0.1
    C = torch.randn(K, 3, generator=g, dtype=DT) * 0.2
    onehot = torch.nn.functional.one_hot(labels, K).to(DT)
    Y = torch.einsum("nk,nki->ni", onehot, torch.einsum("kij,nkj->nki", R, X[0, :, None] - C) + C + t)[None]
    soft = onehot * 0.9 + 0.1 / K  # argmax = labels, but soft
    return X, Y, soft[None], C[None], R[None], q[None], t[None]


def test_transformation_targets_recover_known_part_transforms():
    X, Y, W, C, R, q, t = _rigid_parts_case()
    gq, gt, occ = transformation_targets(X, Y, W, C)
    assert occ.all()
    torch.testing.assert_close(roma.unitquat_to_rotmat(gq), R, atol=1e-9, rtol=0)
    # re-expressed about the given centres C (1e-6: the op regularises centroids by eps = 1e-6)
    torch.testing.assert_close(gt, t, atol=1e-6, rtol=0)
    assert transformation_loss(t, q, gt, gq, occ).item() < 1e-6
    assert transformation_loss(t, -q, gt, gq, occ).item() < 1e-6  # sign of the quaternion irrelevant


def test_transformation_loss_known_value_and_empty_parts_ignored():
    B, K = 1, 3
    gt_t = torch.zeros(B, K, 3, dtype=DT)
    gt_q = torch.tensor([0.0, 0, 0, 1], dtype=DT).expand(B, K, 4)
    pred_t = gt_t + torch.tensor([0.1, 0.2, -0.3], dtype=DT)
    pred_q = gt_q.clone()
    pred_q[0, 2] = torch.tensor([1.0, 0, 0, 0])  # 180° off, but only on an unoccupied part
    occ = torch.tensor([[True, True, False]])
    assert transformation_loss(pred_t, pred_q, gt_t, gt_q, occ).item() == pytest.approx(0.6)
    occ_all = torch.ones(1, 3, dtype=torch.bool)
    assert transformation_loss(pred_t, pred_q, gt_t, gt_q, occ_all).item() == pytest.approx(0.6 + 2.0 / 3)
    t_only = transformation_loss(pred_t, gt_q, gt_t, gt_q, occ)  # translation part alone
    assert transformation_loss(pred_t, gt_q, gt_t, gt_q, occ, translation_scale=5.0).item() == pytest.approx(5 * t_only.item())


def test_transformation_targets_flag_parts_without_vertices():
    X, Y, W, C, *_ = _rigid_parts_case()
    W = torch.cat([W, torch.zeros_like(W[..., :2])], -1)  # two parts nobody belongs to
    C = torch.cat([C, torch.zeros_like(C[:, :2])], 1)
    _, _, occ = transformation_targets(X, Y, W, C)
    assert occ.tolist() == [[True] * 4 + [False] * 2]


def test_pseudo_ground_truth_is_lbs_with_source_transforms():
    X, Y, W, C, R, q, t = _rigid_parts_case()
    onehot = (W == W.amax(-1, keepdim=True)).to(DT)
    torch.testing.assert_close(pseudo_ground_truth(X, onehot, C, R, t), Y)  # hard parts: the rigid motion
    ident = torch.eye(3, dtype=DT).expand_as(R)
    torch.testing.assert_close(pseudo_ground_truth(X, W, C, ident, torch.zeros_like(t)), X)
    Wg = W.clone().requires_grad_(True)
    assert not pseudo_ground_truth(X, Wg, C, R, t).requires_grad  # a target: no gradient


def test_symmetric_kl_matrix_matches_direct_formula():
    g = torch.Generator().manual_seed(0)
    logp = torch.log_softmax(torch.randn(2, 6, 5, generator=g, dtype=DT), -1)
    D = symmetric_kl_matrix(logp)
    p = logp.exp()
    for b in range(2):
        for i in range(6):
            for j in range(6):
                kl_ij = (p[b, i] * (logp[b, i] - logp[b, j])).sum()
                kl_ji = (p[b, j] * (logp[b, j] - logp[b, i])).sum()
                assert D[b, i, j].item() == pytest.approx((kl_ij + kl_ji).item(), abs=1e-12)


def test_contrastive_lower_for_consistent_weights(device):
    g = torch.Generator().manual_seed(0)
    N, K = 60, 8
    labels = torch.randint(0, 3, (1, N), generator=g).to(device)
    mask = torch.ones(1, N, dtype=torch.bool, device=device)
    conf = torch.ones(1, N, device=device)
    consistent = 10.0 * torch.nn.functional.one_hot(labels, K).float()  # one part per GT bone
    scrambled = 10.0 * torch.nn.functional.one_hot(torch.randint(0, 3, (1, N), generator=g).to(device), K).float()
    uniform = torch.zeros(1, N, K, device=device)
    kw = dict(margin=4.0, generator=None)
    l_cons = skinning_contrastive_loss(consistent, labels, conf, mask, **kw)
    l_scr = skinning_contrastive_loss(scrambled, labels, conf, mask, **kw)
    l_uni = skinning_contrastive_loss(uniform, labels, conf, mask, **kw)
    assert l_cons.item() < 1e-3  # same bone: identical distributions; different: KL ≫ margin
    assert l_uni.item() == pytest.approx(4.0, abs=1e-5)  # all alike: every negative pair costs the margin
    assert l_scr.item() > 1.0
    # the value is invariant to which of the K parts a bone uses (labels are not targets)
    relabelled = 10.0 * torch.nn.functional.one_hot((labels + 5) % K, K).float()
    assert skinning_contrastive_loss(relabelled, labels, conf, mask, **kw).item() == pytest.approx(l_cons.item(), abs=1e-6)


def test_contrastive_ignores_unconfident_unlabelled_and_padded_vertices():
    N, K = 20, 4
    labels = torch.tensor([[0] * 10 + [1] * 10])
    logits = torch.randn(1, N, K)
    mask = torch.ones(1, N, dtype=torch.bool)
    low = torch.full((1, N), 0.8)  # below the 0.9 threshold: nothing takes part
    assert skinning_contrastive_loss(logits, labels, low, mask).item() == 0.0
    assert skinning_contrastive_loss(logits, torch.full_like(labels, -1), torch.ones(1, N), mask).item() == 0.0
    half = torch.ones(1, N)
    half[0, 10:] = 0.5  # only label-0 vertices confident: positives only
    logits_same = torch.zeros(1, N, K)
    logits_same[0, 10:] = torch.randn(10, K) * 5  # arbitrary on the excluded ones
    assert skinning_contrastive_loss(logits_same, labels, half, mask).item() == pytest.approx(0.0, abs=1e-6)
    # gradients reach the logits of the sampled vertices
    lg = torch.randn(1, N, K, requires_grad=True)
    skinning_contrastive_loss(lg, labels, torch.ones(1, N), mask).backward()
    assert torch.isfinite(lg.grad).all() and lg.grad.abs().sum() > 0


def test_edge_loss_zero_for_rigid_motion_and_known_for_scaling(device):
    meshes = [_mesh(trimesh.creation.icosphere(1)), _mesh(trimesh.creation.cylinder(0.3, 1.0, sections=8))]
    mb = collate_meshes(meshes, device)
    rest = mb.verts.double()
    R = roma.rotvec_to_rotmat(torch.tensor([0.3, -0.5, 0.2], dtype=DT)).to(device)
    moved = (rest @ R.T + torch.tensor([0.1, 0.2, 0.3], dtype=DT, device=device)) * mb.mask[..., None]
    assert edge_loss(moved, rest, mb.edges, mb.n_edges).item() < 1e-12
    s = 1.5
    expect = []
    for v, f in meshes:
        e = trimesh.Trimesh(v, f, process=False).edges_unique
        sq = ((v[e[:, 0]] - v[e[:, 1]]) ** 2).sum(1)
        expect.append(np.mean(abs(s * s - 1) * sq))
    got = edge_loss(rest * s, rest, mb.edges, mb.n_edges).item()
    assert got == pytest.approx(np.mean(expect), rel=1e-6)


def _fps_numpy(p: np.ndarray, S: int) -> list[int]:
    chosen, d = [0], np.full(len(p), np.inf)
    for _ in range(S - 1):
        d = np.minimum(d, ((p - p[chosen[-1]]) ** 2).sum(1))
        chosen.append(int(d.argmax()))
    return chosen


def test_farthest_point_sampling_matches_numpy_and_respects_counts(device):
    g = np.random.default_rng(0)
    pts = [g.normal(size=(50, 3)), g.normal(size=(12, 3))]
    verts = torch.zeros(2, 50, 3, dtype=DT)
    verts[0], verts[1, :12] = torch.tensor(pts[0]), torch.tensor(pts[1])
    verts[1, 12:] = 100.0  # padding far away must never be picked
    idx, valid = farthest_point_sampling(verts.to(device), 16, torch.tensor([50, 12], device=device))
    assert idx[0].tolist() == _fps_numpy(pts[0], 16)
    assert idx[1, :12].tolist() == _fps_numpy(pts[1], 12)
    assert len(set(idx[1, :12].tolist())) == 12 and idx[1].max() < 12
    assert valid[0].all() and valid[1].tolist() == [True] * 12 + [False] * 4


def test_chamfer_known_value():
    a = torch.tensor([[[0.0, 0, 0], [2.0, 0, 0], [9.0, 9, 9]]])
    valid = torch.tensor([[True, True, False]])
    b = torch.tensor([[[1.0, 0, 0]]])
    # a→b: (1 + 1) / 2; b→a: min(1, 1) = 1
    assert chamfer_squared(a, valid, b).item() == pytest.approx(2.0)


def test_centre_spread_lower_when_centres_cover_the_mesh():
    v, _ = _mesh(trimesh.creation.capsule(1.0, 0.3, count=[8, 8]))
    rest = torch.tensor(v, dtype=DT)[None]
    K = 10
    idx, _ = farthest_point_sampling(rest, K)
    spread = rest[0, idx[0]][None]
    collapsed = rest.mean(1, keepdim=True).expand(1, K, 3)
    l_spread, l_coll = centre_spread_loss(rest, spread), centre_spread_loss(rest, collapsed)
    assert l_spread.item() < 0.3 * l_coll.item()
    c = collapsed.clone().requires_grad_(True)
    centre_spread_loss(rest, c).backward()
    assert c.grad.abs().sum() > 0


def test_total_loss_terms_and_weights():
    def char(name, m):
        v, f = _mesh(m)
        return Character(name, v.astype(np.float32), f, labels=(v[:, 1] > 0).astype(np.int64))

    a = char("ico", trimesh.creation.icosphere(1))
    b = char("cyl", trimesh.creation.cylinder(0.3, 1.0, sections=8))
    paired = collate_pairs([PairSample(a, a.rest * 1.1, b, b.rest * 1.1)])
    torch.manual_seed(0)
    net = SFPT().train()
    out = net(paired)
    assert out.cycle_src_pred is None  # all paired: no cycle pass
    cfg = LossConfig()
    total, terms = total_loss(out, paired, cfg, generator=torch.Generator().manual_seed(0))
    assert set(terms) == {"rec", "transformation", "cycle", "pseudo", "contrastive", "edge", "centre_spread", "total"}
    assert terms["cycle"].item() == 0.0 and terms["pseudo"].item() == 0.0
    weights = {"rec": 1, "transformation": 1, "cycle": 1, "pseudo": 0.3, "contrastive": 0.03, "edge": 100,
               "centre_spread": 1}
    assert total.item() == pytest.approx(sum(w * terms[k].item() for k, w in weights.items()), rel=1e-6)
    assert all(torch.isfinite(v) for v in terms.values())
    unpaired = collate_pairs([PairSample(a, a.rest * 1.1, b, None)])
    out_u = net(unpaired)
    _, terms_u = total_loss(out_u, unpaired, cfg)
    assert terms_u["rec"].item() == 0.0 and terms_u["transformation"].item() == 0.0
    assert terms_u["cycle"].item() > 0 and terms_u["pseudo"].item() > 0
    # the reconstruction term is exactly the L1 to the ground truth
    assert terms["rec"].item() == pytest.approx(
        (out.tgt_pred[0] - paired.tgt_posed[0]).abs().sum(-1).mean().item(), rel=1e-6)
    # the influence term: only with a weight, both characters' weights, added with that weight
    cfg_i = LossConfig(influence=0.5, influences=3)
    total_i, terms_i = total_loss(out, paired, cfg_i, generator=torch.Generator().manual_seed(0))
    mask = lambda m: torch.ones(m.shape[:2], dtype=torch.bool)  # one mesh each: no padding
    want = (influence_loss(out.src_weights, mask(out.src_weights), 3)
            + influence_loss(out.tgt_weights, mask(out.tgt_weights), 3)) / 2
    assert terms_i["influence"].item() == pytest.approx(want.item(), rel=1e-6) and want.item() > 0
    assert total_i.item() == pytest.approx(total.item() + 0.5 * want.item(), rel=1e-6)


def test_influence_loss_known_values_padding_and_gradient():
    """The weight beyond each vertex's top m parts: 0 for ≤ m parts, 1 − m/K for uniform rows,
    padded rows ignored, each mesh counted equally; its gradient matches finite differences."""
    K = 40
    one_hot = torch.nn.functional.one_hot(torch.tensor([[3, 7, 0]]), K).to(DT)
    four = torch.zeros(1, 2, K, dtype=DT)
    four[0, :, :4] = torch.tensor([0.4, 0.3, 0.2, 0.1], dtype=DT)
    mask3 = torch.ones(1, 3, dtype=torch.bool)
    assert influence_loss(one_hot, mask3).item() == 0.0
    assert influence_loss(four, mask3[:, :2]).item() == pytest.approx(0.0, abs=1e-15)
    assert influence_loss(four, mask3[:, :2], influences=2).item() == pytest.approx(0.3)
    uniform = torch.full((1, 3, K), 1.0 / K, dtype=DT)
    assert influence_loss(uniform, mask3).item() == pytest.approx(1 - 4 / K)
    # mesh 0: two valid uniform rows and a padded one-hot row; mesh 1: one valid one-hot row
    W = torch.cat([uniform, torch.cat([one_hot[:, :1], uniform[:, :2]], 1)])
    mask = torch.tensor([[True, True, False], [True, False, False]])
    assert influence_loss(W, mask).item() == pytest.approx((1 - 4 / K + 0) / 2)
    # gradient through the softmax (distinct logits: the top 4 is unique, the term smooth there)
    logits = torch.randn(2, 5, K, dtype=DT, generator=torch.Generator().manual_seed(1)).requires_grad_()
    m5 = torch.tensor([[True] * 5, [True] * 3 + [False] * 2])
    assert torch.autograd.gradcheck(lambda x: influence_loss(x.softmax(-1), m5), (logits,))


def test_numpy_fps_matches_torch_fps_and_feeds_the_spread_loss():
    """The collate-time FPS (numpy) picks the torch loss's samples, so the loss is unchanged."""
    from sfpt_warp.mesh.fps import farthest_point_indices

    g = np.random.default_rng(3)
    pts = [g.normal(size=(40, 3)), g.normal(size=(9, 3))]
    verts = torch.zeros(2, 40, 3, dtype=torch.float64)
    verts[0], verts[1, :9] = torch.tensor(pts[0]), torch.tensor(pts[1])
    n = torch.tensor([40, 9])
    idx, valid = farthest_point_sampling(verts, 12, n)
    fps = torch.as_tensor(np.stack([farthest_point_indices(p, 12) for p in pts]))
    assert fps[0].tolist() == idx[0].tolist()
    assert fps[1, :9].tolist() == idx[1, :9].tolist() and fps[1, 9:].tolist() == [-1, -1, -1]
    assert (fps >= 0).tolist() == valid.tolist()
    assert farthest_point_indices(np.zeros((0, 3)), 4).tolist() == [-1] * 4
    from sfpt_warp.mesh.fps import farthest_point_indices_batch

    assert np.array_equal(farthest_point_indices_batch(pts, 12), fps.numpy())
    centres = torch.tensor(g.normal(size=(2, 3, 3)), requires_grad=True)
    ref = centre_spread_loss(verts, centres, n, samples_per_part=4)
    pre = centre_spread_loss(verts, centres, n, samples_per_part=4, fps=fps)
    assert torch.allclose(ref, pre, rtol=0, atol=1e-12)
