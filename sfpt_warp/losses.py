"""SFPT training losses, one small function per term, each with its equation.

Notation (docs/conventions.md, network space, height 1): ``V̂^t`` predicted target (B, Nt, 3),
``V^t`` its ground truth, ``V̄`` rest meshes, ``W`` predicted skinning weights (B, N, K), ``C`` part
centres (B, K, 3), part transforms ``v' = R_k (v − C_k) + C_k + t_k`` with quaternions xyzw.
Padded rows are ignored everywhere: every mean is over valid vertices / edges / parts of a mesh,
then over the meshes that the term applies to (each mesh counts equally, whatever its size).
A term with no mesh to apply to is an exact zero.

Geometric steps (Procrustes targets, LBS of the pseudo ground truth, edge lengths) go through
``sfpt_warp.model.OPS`` (the Warp ops, or the torch reference while one is missing).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from sfpt_warp.batch import PairBatch
from sfpt_warp.model import OPS, SFPTOutput, matrix_to_quaternion

__all__ = [
    "LossConfig",
    "masked_mesh_mean",
    "reconstruction_loss",
    "quaternion_l1",
    "transformation_targets",
    "transformation_loss",
    "pseudo_ground_truth",
    "cycle_loss",
    "pseudo_loss",
    "symmetric_kl_matrix",
    "skinning_contrastive_loss",
    "edge_loss",
    "farthest_point_sampling",
    "chamfer_squared",
    "centre_spread_loss",
    "influence_loss",
    "total_loss",
]


@dataclass
class LossConfig:
    """Loss weights (the authors' code values) and the knobs of the individual terms."""

    rec: float = 1.0
    cycle: float = 1.0
    transformation: float = 1.0
    translation_scale: float = 1.0  # × the translation part of the transformation term (1 = the authors')
    pseudo: float = 0.3
    edge: float = 100.0
    centre_spread: float = 1.0
    contrastive: float = 0.03
    contrastive_threshold: float = 0.9  # a vertex takes part if its label confidence is > this
    contrastive_margin: float = 4.0  # nats of symmetric KL that different parts must be apart
    contrastive_samples: int = 256  # confident vertices drawn per mesh (all pairs among them)
    spread_samples_per_part: int = 4  # FPS samples = this × K
    influence: float = 0.0  # × the weight beyond each vertex's largest ``influences`` (0 = the authors': off)
    influences: int = 4  # what a rigged GLB keeps per vertex (JOINTS_0 / WEIGHTS_0)


def _vertex_mask(n_verts: torch.Tensor, N: int) -> torch.Tensor:
    return torch.arange(N, device=n_verts.device)[None, :] < n_verts.long()[:, None]


def masked_mesh_mean(values: torch.Tensor, mask: torch.Tensor, select: torch.Tensor | None = None) -> torch.Tensor:
    """Mean over valid rows of each mesh, then over the selected meshes.

    ``(1/|S|) Σ_{b∈S} (1/n_b) Σ_{i valid} values_bi``.
    Args:
        values: (B, N) per-row values; mask: (B, N) bool valid rows; select: (B,) bool or None (all).
    Returns:
        scalar; exactly 0 (still attached to ``values``) when no mesh is selected or valid.
    """
    m = mask.to(values.dtype)
    per_mesh = (values * m).sum(1) / m.sum(1).clamp_min(1)
    s = (m.sum(1) > 0).to(values.dtype)
    if select is not None:
        s = s * select.to(values.dtype)
    return (per_mesh * s).sum() / s.sum().clamp_min(1)


def reconstruction_loss(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor,
                        select: torch.Tensor | None = None) -> torch.Tensor:
    """L1 reconstruction ``L_rec = mean_b (1/n_b) Σ_i ‖V̂_i − V_i‖_1`` (sum over x, y, z).

    pred, gt: (B, N, 3); mask: (B, N) valid vertices; select: (B,) meshes it applies to.
    """
    return masked_mesh_mean((pred - gt).abs().sum(-1), mask, select)


def quaternion_l1(q: torch.Tensor, q_hat: torch.Tensor) -> torch.Tensor:
    """Sign-invariant quaternion L1 ``min(‖q − q̂‖_1, ‖q + q̂‖_1)``; (..., 4) → (...)."""
    return torch.minimum((q - q_hat).abs().sum(-1), (q + q_hat).abs().sum(-1))


@torch.no_grad()
def transformation_targets(tgt_rest: torch.Tensor, tgt_posed: torch.Tensor, tgt_weights: torch.Tensor,
                           tgt_centres: torch.Tensor, n_verts: torch.Tensor | None = None):
    """Ground-truth target part transforms by Procrustes on the target's predicted (argmax) parts.

    Kabsch with det = +1 per hard part between ``V̄^t`` and ``V^t`` gives ``Y ≈ R*(X − c_k) + c_k + t*``
    about the hard part's own centroid ``c_k``; it is re-expressed about the network's centre ``C_k``
    (the frame the decoder predicts in): ``t*_C = t* + (R* − I)(C_k − c_k)``.
    Args:
        tgt_rest, tgt_posed: (B, N, 3); tgt_weights: (B, N, K) predicted W^t; tgt_centres: (B, K, 3) C^t.
    Returns:
        (q* (B, K, 4) xyzw, t*_C (B, K, 3), occupied (B, K) bool: parts that own ≥ 3 vertices).
    """
    B, N, K = tgt_weights.shape
    W = tgt_weights.detach()
    R, t, c_hard = OPS.weighted_procrustes(tgt_rest, tgt_posed, W, n_verts=n_verts, hard=True, return_centres=True)
    mask = torch.ones(B, N, dtype=torch.bool, device=W.device) if n_verts is None else _vertex_mask(n_verts, N)
    count = (F.one_hot(W.argmax(-1), K) * mask.unsqueeze(-1)).sum(1)  # (B, K) vertices per hard part
    d = tgt_centres.detach() - c_hard
    t_c = t + torch.einsum("bkij,bkj->bki", R, d) - d
    return matrix_to_quaternion(R), t_c, count >= 3


def transformation_loss(pred_t: torch.Tensor, pred_q: torch.Tensor, gt_t: torch.Tensor, gt_q: torch.Tensor,
                        part_mask: torch.Tensor, select: torch.Tensor | None = None,
                        translation_scale: float = 1.0) -> torch.Tensor:
    """``L_T = mean_b mean_{k occupied} ( s·‖t_k − t*_k‖_1 + min(‖q_k − q*_k‖_1, ‖q_k + q*_k‖_1) )``.

    pred_t, gt_t: (B, K, 3); pred_q, gt_q: (B, K, 4) unit xyzw; part_mask: (B, K) bool; select: (B,);
    s = ``translation_scale`` (1: the authors' loss; the decoded translations carry most of the
    error, docs/results.md).
    """
    per_part = translation_scale * (pred_t - gt_t).abs().sum(-1) + quaternion_l1(pred_q, gt_q)
    return masked_mesh_mean(per_part, part_mask, select)


@torch.no_grad()
def pseudo_ground_truth(tgt_rest: torch.Tensor, tgt_weights: torch.Tensor, tgt_centres: torch.Tensor,
                        src_rot: torch.Tensor, src_trans: torch.Tensor,
                        n_verts: torch.Tensor | None = None) -> torch.Tensor:
    """Pseudo ground truth ``Ṽ^t_i = Σ_k w^t_ik (R^s_k (V̄^t_i − C^t_k) + C^t_k + t^s_k)``: the source's
    part transforms applied to the target's parts (no gradient: it is a target). → (B, N, 3)."""
    return OPS.lbs(tgt_rest, tgt_weights.detach(), tgt_centres.detach(), src_rot.detach(), src_trans.detach(),
                   n_verts=n_verts)


def cycle_loss(cycle_src_pred: torch.Tensor, src_posed: torch.Tensor, src_mask: torch.Tensor,
               select: torch.Tensor | None = None) -> torch.Tensor:
    """Cycle ``L_cyc = mean_b (1/n_b) Σ_i ‖F(F(V^s → V̄^t) → V̄^s)_i − V^s_i‖_1``: transfer source →
    target, then the prediction back onto the source's rest mesh; L1 to the source pose."""
    return reconstruction_loss(cycle_src_pred, src_posed, src_mask, select)


def pseudo_loss(tgt_pred: torch.Tensor, pseudo_gt: torch.Tensor, tgt_mask: torch.Tensor,
                select: torch.Tensor | None = None) -> torch.Tensor:
    """Pseudo-supervision ``L_pseudo = mean_b (1/n_b) Σ_i ‖V̂^t_i − Ṽ^t_i‖_1`` (weight w_pseudo = 0.3)."""
    return reconstruction_loss(tgt_pred, pseudo_gt, tgt_mask, select)


def symmetric_kl_matrix(logp: torch.Tensor) -> torch.Tensor:
    """All-pairs symmetric KL ``D_ij = KL(p_i‖p_j) + KL(p_j‖p_i) = Σ_k (p_ik − p_jk)(log p_ik − log p_jk)``.

    logp: (B, M, K) log-probabilities → (B, M, M), in nats, ≥ 0, zero on the diagonal.
    """
    p = logp.exp()
    a = (p * logp).sum(-1)  # (B, M)
    cross = p @ logp.transpose(1, 2)  # (B, M, M): Σ_k p_ik log p_jk
    return (a.unsqueeze(2) + a.unsqueeze(1) - cross - cross.transpose(1, 2)).clamp_min(0)


def skinning_contrastive_loss(logits: torch.Tensor, labels: torch.Tensor, confidence: torch.Tensor,
                              mask: torch.Tensor, threshold: float = 0.9, margin: float = 4.0,
                              n_samples: int = 256, generator: torch.Generator | None = None) -> torch.Tensor:
    """Contrastive skinning loss on confidently labelled vertices (ground-truth rigs differ per
    character, so labels only say *same* or *different* part, never which of the K parts).

    Up to ``n_samples`` vertices per mesh with ``label ≥ 0`` and ``confidence > threshold`` are drawn
    at random; over all pairs (i ≠ j) among them, with D the symmetric KL of predicted weights,
    ``L = mean_{same label} D_ij + mean_{different label} max(0, margin − D_ij)``
    (each mean over the pairs of that kind in the whole batch; a KL is a full sum over K).
    Args:
        logits: (B, N, K) skinning logits; labels: (B, N) int64 (-1 none); confidence: (B, N) in [0, 1];
        mask: (B, N) valid vertices. Returns a scalar (0 when no pair exists).
    """
    B, N, K = logits.shape
    ok = mask & (labels >= 0) & (confidence > threshold)
    M = min(n_samples, N)
    score = torch.rand(B, N, device=logits.device, generator=generator)
    score = torch.where(ok, score, torch.full_like(score, -1.0))
    top, idx = score.topk(M, dim=1)  # (B, M)
    sel = top >= 0
    logp = torch.log_softmax(torch.gather(logits, 1, idx.unsqueeze(-1).expand(-1, -1, K)), dim=-1)
    lab = torch.gather(labels, 1, idx)
    D = symmetric_kl_matrix(logp)
    pair = sel.unsqueeze(2) & sel.unsqueeze(1) & ~torch.eye(M, dtype=torch.bool, device=logits.device)
    same = pair & (lab.unsqueeze(2) == lab.unsqueeze(1))
    diff = pair & ~same
    pos = (D * same).sum() / same.sum().clamp_min(1)
    neg = (F.relu(margin - D) * diff).sum() / diff.sum().clamp_min(1)
    return pos + neg


def edge_loss(pred: torch.Tensor, rest: torch.Tensor, edges: torch.Tensor,
              n_edges: torch.Tensor | None = None) -> torch.Tensor:
    """Squared edge-length loss ``L_e = mean_b (1/E_b) Σ_{(i,j)} | ‖V̂_i − V̂_j‖² − ‖V̄_i − V̄_j‖² |``.

    pred, rest: (B, N, 3); edges: (B, E, 2) local indices; n_edges: (B,) valid edges.
    """
    per_edge = OPS.edge_length_loss(pred, rest, edges, n_edges=n_edges, squared=True, reduction="none")
    E = edges.shape[-2]
    emask = torch.ones(per_edge.shape, dtype=torch.bool, device=pred.device) if n_edges is None \
        else _vertex_mask(n_edges, E)
    return masked_mesh_mean(per_edge, emask)


@torch.no_grad()
def farthest_point_sampling(verts: torch.Tensor, n_samples: int,
                            n_verts: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Batched farthest-point sampling over valid vertices, starting from each mesh's vertex 0.

    Args:
        verts: (B, N, 3); n_samples: S; n_verts: (B,) or None.
    Returns:
        (idx (B, S) int64 vertex indices, valid (B, S) bool): a mesh with n_b < S vertices yields
        its n_b distinct vertices first and repeats after, flagged invalid.
    """
    B, N, _ = verts.shape
    nv = torch.full((B,), N, device=verts.device) if n_verts is None else n_verts.to(verts.device).long()
    vmask = _vertex_mask(nv, N)
    dist = torch.where(vmask, torch.full((B, N), float("inf"), device=verts.device, dtype=verts.dtype),
                       torch.full((B, N), -1.0, device=verts.device, dtype=verts.dtype))
    idx = torch.zeros(B, n_samples, dtype=torch.long, device=verts.device)
    cur = torch.zeros(B, dtype=torch.long, device=verts.device)
    for s in range(n_samples):
        idx[:, s] = cur
        p = verts.gather(1, cur.view(B, 1, 1).expand(-1, 1, 3))  # (B, 1, 3)
        dist = torch.minimum(dist, ((verts - p) ** 2).sum(-1).masked_fill(~vmask, -1.0))
        cur = dist.argmax(1)
    valid = torch.arange(n_samples, device=verts.device)[None, :] < nv[:, None]
    return idx, valid


def chamfer_squared(a: torch.Tensor, a_valid: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Squared Chamfer distance per mesh, ``mean_{i valid} min_k ‖a_i − b_k‖² + mean_k min_{i valid} ‖a_i − b_k‖²``.

    a: (B, S, 3) with a_valid (B, S) bool; b: (B, K, 3) all valid. → (B,).
    """
    d = ((a.unsqueeze(2) - b.unsqueeze(1)) ** 2).sum(-1)  # (B, S, K)
    m = a_valid.to(d.dtype)
    a_to_b = (d.min(2).values * m).sum(1) / m.sum(1).clamp_min(1)
    b_to_a = d.masked_fill(~a_valid.unsqueeze(2), float("inf")).min(1).values.mean(1)
    return a_to_b + b_to_a


def centre_spread_loss(rest: torch.Tensor, centres: torch.Tensor, n_verts: torch.Tensor | None = None,
                       samples_per_part: int = 4, fps: torch.Tensor | None = None) -> torch.Tensor:
    """Anti-collapse term: squared Chamfer between 4K farthest-point samples of the rest mesh and the
    K part centres, ``L_spread = mean_b Chamfer(FPS_{4K}(V̄_b), C_b)``; it is small only when the
    centres cover the whole mesh. rest: (B, N, 3); centres: (B, K, 3) (gradient flows to them);
    fps: optional precomputed samples (B, S) int64, -1 = none (``collate_pairs(fps_samples=S)``),
    used instead of sampling here when given."""
    K = centres.shape[1]
    if fps is None:
        idx, valid = farthest_point_sampling(rest.detach(), samples_per_part * K, n_verts)
    else:
        fps = fps.to(rest.device)
        idx, valid = fps.clamp_min(0), fps >= 0
    pts = rest.detach().gather(1, idx.unsqueeze(-1).expand(-1, -1, 3))
    return chamfer_squared(pts, valid, centres).mean()


def influence_loss(weights: torch.Tensor, mask: torch.Tensor, influences: int = 4) -> torch.Tensor:
    """Sparsity term: the skinning weight each vertex holds beyond its ``influences`` largest parts,
    ``L_inf = mean_b (1/n_b) Σ_i (1 − Σ_{k ∈ top_m(W_i)} W_ik)``, in [0, 1 − m/K]; 0 where every
    vertex has at most m parts (what a rigged GLB's 4 joints per vertex reproduce exactly).
    The gradient reaches every weight beyond the top m (and, through the softmax, the top m too).
    weights: (B, N, K) rows on the simplex; mask: (B, N) valid rows."""
    m = min(int(influences), weights.shape[-1])
    beyond = 1.0 - weights.topk(m, dim=-1).values.sum(-1)
    return masked_mesh_mean(beyond, mask)


def total_loss(out: SFPTOutput, batch: PairBatch, cfg: LossConfig | None = None,
               generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Weighted sum of every term that applies to the batch.

    - rec, transformation: paired samples (``batch.paired``);
    - cycle, pseudo: unpaired samples, when ``out.cycle_src_pred`` was computed;
    - contrastive: vertices with confident labels, on both characters;
    - edge: predicted target vs its rest mesh; centre spread: both rest meshes;
    - influence (only with a weight > 0): both characters' skinning weights.
    Returns:
        (total scalar, {term name: unweighted value, detached; "total" included}).
    """
    cfg = cfg or LossConfig()
    s, t = batch.src_rest, batch.tgt_rest
    zero = out.tgt_pred.sum() * 0
    terms: dict[str, torch.Tensor] = {}
    paired = batch.paired
    if bool(paired.any()):
        terms["rec"] = reconstruction_loss(out.tgt_pred, batch.tgt_posed, t.mask, paired)
        gq, gt, occ = transformation_targets(t.verts, batch.tgt_posed, out.tgt_weights, out.tgt_centres, t.n_verts)
        terms["transformation"] = transformation_loss(out.tgt_trans, out.tgt_quat, gt, gq, occ, paired,
                                                      cfg.translation_scale)
    else:
        terms["rec"] = terms["transformation"] = zero
    unpaired = ~paired
    if out.cycle_src_pred is not None and bool(unpaired.any()):
        terms["cycle"] = cycle_loss(out.cycle_src_pred, batch.src_posed.verts, s.mask, unpaired)
        pgt = pseudo_ground_truth(t.verts, out.tgt_weights, out.tgt_centres, out.src_rot, out.src_trans, t.n_verts)
        terms["pseudo"] = pseudo_loss(out.tgt_pred, pgt, t.mask, unpaired)
    else:
        terms["cycle"] = terms["pseudo"] = zero
    kw = dict(threshold=cfg.contrastive_threshold, margin=cfg.contrastive_margin,
              n_samples=cfg.contrastive_samples, generator=generator)
    terms["contrastive"] = (
        skinning_contrastive_loss(out.src_logits, batch.src_labels, batch.src_conf, s.mask, **kw)
        + skinning_contrastive_loss(out.tgt_logits, batch.tgt_labels, batch.tgt_conf, t.mask, **kw)) / 2
    terms["edge"] = edge_loss(out.tgt_pred, t.verts, t.edges, t.n_edges)
    S = cfg.spread_samples_per_part * out.src_centres.shape[1]
    fps = [f if f is not None and f.shape[1] == S else None for f in (batch.src_fps, batch.tgt_fps)]
    terms["centre_spread"] = (
        centre_spread_loss(s.verts, out.src_centres, s.n_verts, cfg.spread_samples_per_part, fps[0])
        + centre_spread_loss(t.verts, out.tgt_centres, t.n_verts, cfg.spread_samples_per_part, fps[1])) / 2
    if cfg.influence > 0:
        terms["influence"] = (influence_loss(out.src_weights, s.mask, cfg.influences)
                              + influence_loss(out.tgt_weights, t.mask, cfg.influences)) / 2
    weights = {"rec": cfg.rec, "transformation": cfg.transformation, "cycle": cfg.cycle, "pseudo": cfg.pseudo,
               "contrastive": cfg.contrastive, "edge": cfg.edge, "centre_spread": cfg.centre_spread,
               "influence": cfg.influence}
    total = sum(weights[k] * v for k, v in terms.items())
    logged = {k: v.detach() for k, v in terms.items()}
    logged["total"] = total.detach()
    return total, logged
