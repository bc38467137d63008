"""Test-time mirror augmentation: SFPT run on the pair mirrored left-right, averaged with the
direct run part by part.

Network space is +Y up, +Z front, so the left-right mirror is ``x → −x`` (faces reversed to keep
them outward). SFPT is not exactly mirror-symmetric, and the errors of the direct and the mirrored
prediction are partly independent, so their average can be closer to the truth than either
(validation split: 2–5 % lower PMD on every set; test split: 1.5–1.7 % lower on the anny bodies,
0.6–0.8 % higher on the rigged characters; docs/results.md). The mirrored run's parts are its own — the
part on its left arm lies on the target's right arm once mirrored back — so they are matched to
the direct run's parts by weight overlap (an optimal assignment on the K × K overlap matrix) and
averaged part by part: weights, rotations (the normalised sum of the two sign-aligned unit
quaternions, xyzw) and translations (both rigid motions re-expressed about the averaged weights'
part centres). The result is again one set of K parts (weights, centres, one rigid transform per
part), so everything downstream — LBS, refinement, smoothing, the rigged export — is unchanged.

Mirroring a rigid motion ``v ↦ R v + t`` by ``S = diag(−1, 1, 1)`` gives ``S R S`` and ``S t``;
for a unit quaternion (x, y, z, w) that is (x, −y, −z, w).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

__all__ = ["average_mirrored_run", "average_parts", "match_parts", "mirror_mesh_batch", "mirror_pair_batch",
           "mirror_points", "mirror_quats"]


def mirror_points(x):
    """(…, 3) points or vectors (numpy or torch) mirrored left-right: x → −x."""
    if isinstance(x, np.ndarray):
        return x * np.array([-1.0, 1.0, 1.0], dtype=x.dtype)
    return x * torch.tensor([-1.0, 1.0, 1.0], dtype=x.dtype, device=x.device)


def mirror_quats(q: torch.Tensor) -> torch.Tensor:
    """(…, 4) unit quaternions **xyzw** of mirrored rotations: S R S for S = diag(−1, 1, 1)."""
    return q * torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=q.dtype, device=q.device)


def mirror_mesh_batch(mesh):
    """A ``MeshBatch`` mirrored left-right: vertices and normals x → −x, each face's winding
    reversed (so normals stay outward); edges, counts and the EdgeConv graph are unchanged."""
    return replace(mesh, verts=mirror_points(mesh.verts), normals=mirror_points(mesh.normals),
                   faces=mesh.faces.flip(-1).contiguous())


def mirror_pair_batch(batch):
    """A ``PairBatch`` with its source rest, posed source, target rest and target ground truth
    (zero rows where unpaired stay zero) mirrored left-right; labels and names unchanged."""
    return replace(batch, src_rest=mirror_mesh_batch(batch.src_rest),
                   src_posed=mirror_mesh_batch(batch.src_posed), tgt_rest=mirror_mesh_batch(batch.tgt_rest),
                   tgt_posed=mirror_points(batch.tgt_posed))


def match_parts(weights: torch.Tensor, weights_m: torch.Tensor) -> torch.Tensor:
    """For each part k of the direct run, the mirrored run's part on the same vertices.

    Args:
        weights, weights_m: (B, N, K) the two runs' skinning weights on the same (un-mirrored)
            vertices, padded rows zero.
    Returns:
        (B, K) int64 permutation ``perm``: direct part k ↔ mirrored part ``perm[b, k]``, the
        assignment maximising the total overlap Σ_k Σ_i w_ik w'_i,perm(k) (Hungarian method,
        exact; parts empty in both runs pair up arbitrarily, which does not matter).
    """
    from scipy.optimize import linear_sum_assignment

    overlap = torch.einsum("bnk,bnl->bkl", weights.double(), weights_m.double()).cpu().numpy()
    perm = [linear_sum_assignment(-o)[1] for o in overlap]
    return torch.as_tensor(np.stack(perm), dtype=torch.int64, device=weights.device)


def _reorder(x: torch.Tensor, perm: torch.Tensor, dim: int) -> torch.Tensor:
    """``x`` with its part axis ``dim`` reordered: out[b, …, k, …] = x[b, …, perm[b, k], …]."""
    shape = [1] * x.dim()
    shape[0], shape[dim] = perm.shape
    index = perm.view(shape).expand(*x.shape[:dim], perm.shape[1], *x.shape[dim + 1:])
    return torch.gather(x, dim, index)


def _recentre(R: torch.Tensor, t: torch.Tensor, old: torch.Tensor, new: torch.Tensor) -> torch.Tensor:
    """Translation of the rigid motion ``R (v − old) + old + t`` written about ``new`` instead:
    ``t + (R − I)(new − old)``. R (…, K, 3, 3); t (…, K, 3); old, new broadcastable to t."""
    d = new - old
    return t + torch.einsum("...ij,...j->...i", R, d) - d


def average_parts(verts, weights, centres, quats, trans, weights_m, centres_m, quats_m, trans_m,
                  n_verts=None):
    """Average a direct prediction with a mirrored one (already mirrored back), part by part.

    Args:
        verts: (B, N, 3) the target rest (network space), padded.
        weights, weights_m: (B, N, K) skinning weights of the direct and the mirrored run.
        centres, centres_m: (B, K, 3) their part centres.
        quats, quats_m: (B, T, K, 4) unit quaternions xyzw; trans, trans_m: (B, T, K, 3): T poses
            of each target (the same target rest for all T).
        n_verts: (B,) valid vertex counts, or None.
    Returns:
        weights (B, N, K), centres (B, K, 3) (their part centroids), quats (B, T, K, 4) unit
        xyzw, trans (B, T, K, 3): one K-part prediction, in the direct run's part order.
    """
    from sfpt_warp.model import OPS, quaternion_to_matrix

    perm = match_parts(weights, weights_m)  # (B, K)
    w_m, c_m = _reorder(weights_m, perm, 2), _reorder(centres_m, perm, 1)
    q_m, t_m = _reorder(quats_m, perm, 2), _reorder(trans_m, perm, 2)
    w = 0.5 * (weights + w_m)
    c = OPS.part_centroids(verts, w.to(verts.dtype), n_verts=n_verts)  # (B, K, 3)
    cb = c[:, None]  # (B, 1, K, 3): every pose
    t_a = _recentre(quaternion_to_matrix(quats), trans, centres[:, None], cb)
    t_b = _recentre(quaternion_to_matrix(q_m), t_m, c_m[:, None], cb)
    q_m = torch.where((quats * q_m).sum(-1, keepdim=True) < 0, -q_m, q_m)  # same hemisphere
    q = quats + q_m
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return w, c, q, 0.5 * (t_a + t_b)


def average_mirrored_run(verts, direct, mirrored, n_verts=None):
    """:func:`average_parts` of a direct run and a run on the mirrored pair, the latter given as
    it came out (in mirrored space): its centres, rotations and translations are mirrored back here.

    Args:
        verts: (B, N, 3) the target rest (network space, un-mirrored), padded.
        direct, mirrored: (weights (B, N, K), centres (B, K, 3), quats (B, T, K, 4) xyzw,
            translations (B, T, K, 3)) of the two runs (per-vertex weights need no mirroring).
        n_verts: (B,) valid vertex counts, or None.
    Returns:
        (weights, centres, quats, translations) as :func:`average_parts`.
    """
    Wm, Cm, qm, tm = mirrored
    return average_parts(verts, *direct, Wm, mirror_points(Cm), mirror_quats(qm), mirror_points(tm),
                         n_verts=n_verts)
