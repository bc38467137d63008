"""Rotation-blend skinning, and how far linear blend skinning collapses a pose.

Linear blend skinning (LBS, the method's model and what the network was trained with) poses a
vertex by ``M_i v + o_i`` with ``M_i = Σ_k w_ik R_k``: a blend of rotations that is no rotation.
Where a vertex's parts turn far apart — a robot's head spun 180° on a body that stays, with soft
weights over head and body — ``M_i`` loses rank and the vertex falls onto the axis between them
(the "candy wrapper"): a head squashed flat. :func:`lbs_shrink` measures it per vertex (the
smallest singular value of ``M_i``: 1 for a rigid part, 0 for a full collapse).

:func:`rotation_blend_frames` poses the vertex with one proper rotation instead: the vertex's
part quaternions blended (each turned into the hemisphere of its largest part's; xyzw) and
normalised, applied about a pivot ``p_i = Σ_k w_ik C_k`` (its parts' centres, blended), which
itself goes where LBS takes it:

    v'_i = R(q̄_i) (v_i − p_i) + Σ_k w_ik (R_k (p_i − C_k) + C_k + t_k)

It equals LBS wherever a vertex's parts share one rotation (a rigid part, a still pose) and keeps
every vertex's distance to its pivot (no collapse); where the blended rotation turns fast across
the surface (between parts spun far apart) the surface stretches instead. It is *not* the network's model: the network
learnt its transforms under LBS, so on the validation split it does a little worse on the anny
bodies and the fox (docs/usage.md); it is an option (``PoseTransfer(skinning="rotation")``,
``sfpt transfer --skinning rotation``) for poses that turn parts far against their neighbours.
Shapes: verts (M, 3), weights (M, K), centres (K, 3), quats (T, K, 4) xyzw, trans (T, K, 3).
"""

from __future__ import annotations

import torch

__all__ = ["COLLAPSED_BELOW", "SKINNINGS", "check_skinning", "collapse_share", "lbs_shrink", "rotation_blend_frames"]

SKINNINGS = ("linear", "rotation")
COLLAPSED_BELOW = 0.3
"""A vertex whose LBS blend keeps less than this share of its size along some direction
(:func:`lbs_shrink`) counts as collapsed (a straight bend of 90° between two parts blended
50 / 50 keeps 0.71; a turn of 180° blended 50 / 50 keeps 0)."""


def check_skinning(value, who: str = "") -> str:
    """``value`` if it is one of :data:`SKINNINGS`, else ``InputError`` ("<who>: skinning must be
    one of ..."), for ``PoseTransfer(skinning=)`` and ``SFPTMethod(skinning=)``."""
    if value not in SKINNINGS:
        from sfpt_warp.errors import InputError

        raise InputError(f"{who + ': ' if who else ''}skinning must be one of {', '.join(SKINNINGS)}, got {value!r}")
    return value


def _matrices(quats: torch.Tensor) -> torch.Tensor:
    from sfpt_warp.model import quaternion_to_matrix

    return quaternion_to_matrix(quats)


def lbs_shrink(weights: torch.Tensor, quats: torch.Tensor) -> torch.Tensor:
    """(T, M): per frame and vertex, the smallest singular value of ``Σ_k w_ik R_k`` — how much
    of its size LBS keeps along its most squashed direction (1: rigid, 0: collapsed).

    weights (M, K) rows on the simplex; quats (T, K, 4) xyzw. Frames in chunks of 64 (memory
    ~64 · M · 9 floats)."""
    w = weights.to(quats.dtype)
    out = []
    for lo in range(0, quats.shape[0], 64):
        M = torch.einsum("nk,tkij->tnij", w, _matrices(quats[lo:lo + 64]))
        out.append(torch.linalg.svdvals(M)[..., -1])
    return torch.cat(out) if out else quats.new_zeros(0, len(w))


def collapse_share(weights: torch.Tensor, quats: torch.Tensor) -> torch.Tensor:
    """(T,) the share of the vertices LBS collapses in each frame (:func:`lbs_shrink` below
    :data:`COLLAPSED_BELOW`). Only vertices whose largest weight w₁ is below
    (1 + COLLAPSED_BELOW) / 2 are measured: ``σ_min(Σ w_k R_k) ≥ w₁ − (1 − w₁)``, so the others
    cannot collapse."""
    may = weights.max(1).values < (1.0 + COLLAPSED_BELOW) / 2
    n = max(len(weights), 1)
    return (lbs_shrink(weights[may], quats) < COLLAPSED_BELOW).to(quats.dtype).sum(-1) / n


def rotation_blend_frames(verts: torch.Tensor, weights: torch.Tensor, centres: torch.Tensor,
                          quats: torch.Tensor, trans: torch.Tensor) -> torch.Tensor:
    """(T, M, 3) one rest mesh posed by T frames of part transforms with one blended rotation per
    vertex about its blended part centre (the module's formula); the pivots' own motion is the
    LBS (Warp op). Any float dtype shared by the inputs; not meant for gradients (inference).
    Frames in chunks of 64 (memory ~64 · M · K floats)."""
    from sfpt_warp.halves import lbs_frames

    w = weights.to(verts.dtype)
    pivots = w @ centres  # (M, 3)
    largest = w.argmax(1)
    out = []
    for lo in range(0, quats.shape[0], 64):
        q, t = quats[lo:lo + 64], trans[lo:lo + 64]
        moved = lbs_frames(pivots, w, centres, q, t)  # (T, M, 3): each pivot with its vertex's weights
        ref = q[:, largest]  # (T, M, 4) each vertex's largest part's quaternion
        sign = torch.where(torch.einsum("tnd,tkd->tnk", ref, q) < 0, -1.0, 1.0).to(w.dtype)
        blend = torch.einsum("nk,tnk,tkd->tnd", w, sign, q)  # · ref ≥ that part's weight > 0
        out.append(torch.einsum("tnij,nj->tni", _matrices(blend), verts - pivots) + moved)
    return torch.cat(out) if out else verts.new_zeros(0, *verts.shape)
