"""Where does the network's error sit: skinning weights, part rotations or part translations?

    python benchmarks/diagnose_transforms.py --shared-dir ../shared --bank .gpu/motion_bank.safetensors \
        [--split val] [--n 32] [--weights W.safetensors] [--group quaternius/cyberpunk]

On anny pairs with ground truth, the network predicts target weights W and part transforms
(R, t). The best transforms *for those weights* are the weighted Procrustes fit of the target rest
onto its ground-truth pose (R*, t*: t is the displacement of each part's weighted centroid, the
same centres the LBS turns about). Scoring LBS with every mix of predicted and best-fit rotations
and translations says which of the three limits the result. Also printed: the pseudo ground truth
(the source's transforms applied to the target) and the mean rotation / translation errors.
PMD in % of the target's height, mean over the pairs (network space). ``--group G`` diagnoses
the rigged characters of group G (``sfpt_warp.data.characters.GROUPS``; ground truth = the same
clip on both rigs) instead of anny pairs; use the validation groups (quaternius/cyberpunk,
mesh2motion/fox), not the test ones, to choose anything.
"""

from __future__ import annotations

import argparse
import os
from dataclasses import replace

import torch

from sfpt_warp.batch import collate_pairs
from sfpt_warp.evaluate.datasets import anny_split_pairs, character_pairs
from sfpt_warp.model import OPS, quaternion_to_matrix
from sfpt_warp.transfer import load_model
from sfpt_warp.weights import DEFAULT_WEIGHTS


def joint_translations(V, W, C, R, t0, mask, lam=1e-2, min_share=0.05):
    """Part translations that make adjacent parts agree at their joints, given rotations R.

    Joint of parts j, k = the rest vertices weighted by W_j W_k; both parts must carry it to the
    same posed point: R_j (J − c_j) + c_j + t_j = R_k (J − c_k) + c_k + t_k (weight A_jk = Σ W_j W_k,
    pairs with A_jk < min_share × min(mass_j, mass_k) dropped), plus λ × mass_k |t_k − t0_k|².
    A weighted graph Laplacian solve, float64, per sample. V (B, N, 3), W (B, N, K), C (B, K, 3),
    R (B, K, 3, 3), t0 (B, K, 3), mask (B, N) -> (B, K, 3).
    """
    dtype = t0.dtype
    V, W, C, R, t0 = (x.double() for x in (V, W, C, R, t0))
    W = W * mask.double()[..., None]
    B, N, K = W.shape
    A = torch.einsum("bnj,bnk->bjk", W, W)
    J = torch.einsum("bnj,bnk,bnd->bjkd", W, W, V) / A.clamp_min(1e-12)[..., None]
    mass = W.sum(1)
    keep = A >= min_share * torch.minimum(mass[:, :, None], mass[:, None, :])
    eye = torch.eye(K, dtype=torch.bool)
    A = torch.where(keep & ~eye, A, torch.zeros_like(A))
    # posed joint as carried by part j: p_j = R_j (J - c_j) + c_j + t_j ; want p_j = p_k
    Pj = torch.einsum("bjde,bjke->bjkd", R, J - C[:, :, None]) + C[:, :, None]  # (B, K, K, 3) part j carries J_jk
    e = Pj - Pj.transpose(1, 2)  # (B, j, k, 3): p_j - p_k without translations
    # minimise sum_jk A_jk |e_jk + t_j - t_k|^2 / 2 + lam sum_k m_k |t_k - t0_k|^2
    L = torch.diag_embed(A.sum(2)) - A
    M = torch.diag_embed(lam * mass)
    rhs = -(A[..., None] * e).sum(2) + lam * mass[..., None] * t0
    return torch.linalg.solve(L + M, rhs).to(dtype)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--shared-dir", default=os.environ.get("SFPT_SHARED_DIR"))
    p.add_argument("--bank", default=os.environ.get("SFPT_MOTION_BANK"))
    p.add_argument("--split", default="val", choices=["train", "val", "test"])
    p.add_argument("--n", type=int, default=32)
    p.add_argument("--weights", default=str(DEFAULT_WEIGHTS))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--group", default=None, help="a character group instead of anny pairs (--split ignored)")
    a = p.parse_args(argv)
    if a.group:
        pairs = character_pairs((a.group,), a.n, a.shared_dir, seed=a.seed)
    else:
        pairs = anny_split_pairs(a.n, a.split, "ordinary", shared_dir=a.shared_dir, bank=a.bank, seed=a.seed)
    net = load_model(a.weights)
    batch = collate_pairs([replace(s, tgt_posed=None) for s in pairs], "cpu")  # the network never sees the GT
    gt = collate_pairs(pairs, "cpu").tgt_posed
    with torch.no_grad():
        out = net(batch, cycle=False)
        tgt = batch.tgt_rest
        W, C, n = out.tgt_weights, out.tgt_centres, tgt.n_verts
        mask = tgt.mask.float()

        def pmd(R, t) -> float:
            pred = OPS.lbs(tgt.verts, W, C, R, t, n_verts=n)
            return float((((pred - gt).norm(dim=-1) * mask).sum(1) / mask.sum(1)).mean() * 100)

        R_net, t_net = quaternion_to_matrix(out.tgt_quat), out.tgt_trans
        R_fit, t_fit = OPS.weighted_procrustes(tgt.verts, gt, W, n_verts=n)  # t = centroid displacement
        rows = [
            ("network (predicted W, R, t)", pmd(R_net, t_net)),
            ("best-fit R*, t* for the predicted W", pmd(R_fit, t_fit)),
            ("network R + best-fit t*", pmd(R_net, t_fit)),
            ("best-fit R* + network t", pmd(R_fit, t_net)),
            ("pseudo ground truth (source R^s, t^s)", pmd(out.src_rot, out.src_trans)),
            ("network R + source t^s", pmd(R_net, out.src_trans)),
            ("source R^s + network t", pmd(out.src_rot, t_net)),
            ("source R^s + best-fit t*", pmd(out.src_rot, t_fit)),
        ]
        # whole-body displacement (centroid of the posed mesh minus centroid at rest): the network's
        # prediction shifted to the ground truth's, or to the source's (a test-time estimate)
        m3 = mask[..., None]
        centroid = lambda v, m: (v * m).sum(1) / m.sum(1)  # noqa: E731
        pred0 = OPS.lbs(tgt.verts, W, C, R_net, t_net, n_verts=n)
        d_net = centroid(pred0, m3) - centroid(tgt.verts, m3)
        d_gt = centroid(gt, m3) - centroid(tgt.verts, m3)
        ms = batch.src_rest.mask.float()[..., None]
        d_src = centroid(batch.src_posed.verts, ms) - centroid(batch.src_rest.verts, ms)
        rows += [
            ("network R, t shifted to the ground truth's whole-body displacement", pmd(R_net, t_net + (d_gt - d_net)[:, None])),
            ("network R, t shifted to the source's whole-body displacement", pmd(R_net, t_net + (d_src - d_net)[:, None])),
        ]
        for lam in (1e-3, 1e-2, 1e-1):
            t_j = joint_translations(tgt.verts, W, C, R_net, t_net, mask, lam)
            rows.append((f"network R + joint-consistent t (prior λ {lam:g})", pmd(R_net, t_j)))
        for lam in (1e-3, 1e-2, 1e-1):
            t_js = joint_translations(tgt.verts, W, C, out.src_rot, t_net, mask, lam)
            rows.append((f"source R^s + joint-consistent t (prior λ {lam:g} to the network's t)", pmd(out.src_rot, t_js)))
        predj = OPS.lbs(tgt.verts, W, C, R_net, t_j, n_verts=n)
        d_j = centroid(predj, m3) - centroid(tgt.verts, m3)
        rows.append(("  the same, shifted to the ground truth's whole-body displacement", pmd(R_net, t_j + (d_gt - d_j)[:, None])))
        for lam in (1e-3, 1e-2, 1e-1):  # is articulation the right model even with the best rotations?
            t_jf = joint_translations(tgt.verts, W, C, R_fit, t_fit, mask, lam)
            rows.append((f"best-fit R* + joint-consistent t (prior λ {lam:g} to t*)", pmd(R_fit, t_jf)))
        mass = W.sum(1)
        cos = ((torch.einsum("bkij,bkij->bk", R_net, R_fit) - 1) / 2).clamp(-1, 1)
        ang = torch.rad2deg(torch.arccos(cos))
        terr = (t_net - t_fit).norm(dim=-1) * 100
    what = f"{a.group} character" if a.group else f"anny {a.split}"
    print(f"{len(pairs)} {what} pairs, weights {os.path.basename(a.weights)}\n")
    print("| transforms used in the LBS | PMD |\n|---|---:|")
    for name, v in rows:
        print(f"| {name} | {v:.2f} |")
    w = lambda x: float((x * mass).sum() / mass.sum())  # noqa: E731 - weighted by part size
    print(f"\nrotation error vs best fit: {w(ang):.1f}° (part-size weighted mean), "
          f"{float(ang[mass > 5].median()):.1f}° median over parts with > 5 vertices")
    print(f"translation error vs best fit: {w(terr):.2f} % of height (weighted mean); "
          f"best-fit |t*| {w(t_fit.norm(dim=-1) * 100):.2f} %")
    print(f"whole-body displacement error: network {float((d_net - d_gt).norm(dim=-1).mean() * 100):.2f} %, "
          f"source's {float((d_src - d_gt).norm(dim=-1).mean() * 100):.2f} % of height (mean over pairs)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
