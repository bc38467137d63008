"""Root travel: a source that walks across the floor is transferred in place, and the walk put back.

The network was trained on poses whose hips stay above their rest position (the anny pairs drop the
clips' horizontal root motion), and it is not translation-equivariant: a source posed one height
away from its rest place gives a target pose that is off by ~1.5 % of the height *beyond* the shift
itself (docs/usage.md, "Root travel"). So the horizontal displacement ``d`` of the posed source's
vertex mean from its rest's is taken off the source frame before the network, in part between two
radii and all of it beyond: ``d · smoothstep((|d| − r0) / (r1 − r0))`` with ``r0`` =
:data:`FREE_RADIUS` and ``r1`` = :data:`FULL_RADIUS` of the source's height (zero for a pose near
its rest place: the in-place anny poses of every split stay within 0.19, 99 % of them within
0.09–0.15, and a sitting fox moves its vertex mean by ~0.15 without travelling; continuous along an
animation), and not at all for a source that is falling or lying down (its whole-body rigid fit
turned past :data:`UPRIGHT_DEG`: there the vertex mean's displacement is the fall's, part of the
pose; on the validation characters' Death clips taking it off cost up to 0.23 PMD a case). What was
taken off is put back on the target's part translations afterwards, turned from the source's heading
to the target's and scaled by the ratio of the two characters' hip heights (how far one stride
carries each: engine retargeters scale root motion by pelvis height).

Hip height: the height above the mesh's lowest vertex of the centre of the part nearest to the
source's vertex mean (the same part on both characters: the K parts are shared), each in its own
height-1 network space; where either is below :data:`MIN_HIP` of the height (a creature lying flat)
the ratio is 1 (height scaling), and it is clipped to [1/4, 4].

Shapes: network space (+Y up, +Z front, each rest of height 1), padded batches with (B,) vertex
counts; a part transform moves a vertex as ``R_k (v − C_k) + C_k + t_k``, so adding ``s`` to every
``t_k`` of a target whose weights sum to 1 moves all of it by ``s``.
"""

from __future__ import annotations

import torch

from sfpt_warp.reference import part_centroids, weighted_procrustes
from sfpt_warp.upright import undo_fraction

__all__ = ["FREE_RADIUS", "FULL_RADIUS", "UPRIGHT_DEG", "MIN_HIP", "MAX_RATIO", "travel_shift", "rigid_angle",
           "hip_heights", "travel_scale", "target_travel"]

FREE_RADIUS = 0.2  # of the source's height: travel within it is left to the network
FULL_RADIUS = 0.4  # beyond it, all of the travel is taken off
UPRIGHT_DEG = (30.0, 60.0)  # a source turned (as a whole) past these is falling or lying, not travelling
MIN_HIP = 0.05  # hip heights below this (of the height) do not give a stride ratio
MAX_RATIO = 4.0


def _mean(v: torch.Tensor, n_verts: torch.Tensor | None) -> torch.Tensor:
    """(B, N, 3) padded → (B, 3) mean of the valid rows: the centre of one part holding every
    vertex (the plain-torch centroid, ``sfpt_warp.reference``: any device, no Warp)."""
    return part_centroids(v, v.new_ones(v.shape[1], 1), n_verts)[:, 0]


def rigid_angle(rest: torch.Tensor, posed: torch.Tensor, n_verts: torch.Tensor | None = None) -> torch.Tensor:
    """(B,) angle (radians) of the best proper rotation taking rest onto posed about their vertex
    means: the plain-torch Procrustes (``sfpt_warp.reference``) with one part of weight 1, the fit
    of ``sfpt_warp.upright``, in float64."""
    one = torch.ones(rest.shape[1], 1, dtype=torch.float64, device=rest.device)
    R, _ = weighted_procrustes(rest.double(), posed.double(), one, n_verts)
    cos = ((R[:, 0].diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0).clamp(-1.0, 1.0)
    return torch.arccos(cos).to(rest.dtype)


def travel_shift(rest: torch.Tensor, posed: torch.Tensor, n_verts: torch.Tensor | None = None,
                 start: float = FREE_RADIUS, full: float = FULL_RADIUS,
                 upright_deg: tuple[float, float] = UPRIGHT_DEG) -> torch.Tensor:
    """(B, 3) horizontal displacement (Y = 0) to take off each posed source, network space:
    ``d · smoothstep((|d| − start) / (full − start)) · (1 − smoothstep((θ − a) / (b − a)))`` of its
    vertex mean's displacement ``d``, θ the angle of the whole source's rigid motion.

    Args:
        rest: (B, N, 3) or (1, N, 3) source rest (padded); posed: (B, N, 3) the posed frames.
        n_verts: (B,) or (1,) valid rows (None: all).
        start, full: the radii (of the source's height) where taking the travel off starts and
            where it is complete; need 0 <= start < full.
        upright_deg: (a, b) degrees: a source whose best rigid fit (:func:`rigid_angle`) turns it
            by more than a is falling or lying down, not walking: its displacement is part of the
            pose and is left alone, fully from b on.
    """
    if not 0 <= start < full:
        raise ValueError(f"travel: need 0 <= start < full (radii), got {start}, {full}")
    B = posed.shape[0]
    rest = rest.expand(B, -1, -1) if rest.shape[0] == 1 else rest
    n_verts = None if n_verts is None else n_verts.expand(B)
    d = _mean(posed, n_verts) - _mean(rest, n_verts)
    d = d * torch.tensor([1.0, 0.0, 1.0], dtype=d.dtype, device=d.device)
    x = ((d.norm(dim=-1, keepdim=True) - start) / (full - start)).clamp(0.0, 1.0)
    share = x * x * (3.0 - 2.0 * x)
    if bool((share > 0).any()):
        lying = undo_fraction(rigid_angle(rest, posed, n_verts), *upright_deg)
        share = share * (1.0 - lying[:, None].to(share.dtype))
    return d * share


def hip_heights(rest: torch.Tensor, n_verts: torch.Tensor | None, centres: torch.Tensor,
                part: torch.Tensor) -> torch.Tensor:
    """(B,) height of part ``part[b]``'s centre above mesh b's lowest valid vertex.

    Args: rest (B, N, 3) padded; n_verts (B,) (None: all); centres (B, K, 3); part (B,) int64.
    """
    y = rest[..., 1]
    if n_verts is not None:
        valid = torch.arange(rest.shape[1], device=rest.device)[None] < n_verts[:, None]
        y = torch.where(valid, y, torch.full_like(y, float("inf")))
    floor = y.amin(dim=1)
    return centres[torch.arange(len(part), device=part.device), part, 1] - floor


def travel_scale(src_rest: torch.Tensor, src_n: torch.Tensor | None, src_centres: torch.Tensor,
                 tgt_rest: torch.Tensor, tgt_n: torch.Tensor | None, tgt_centres: torch.Tensor
                 ) -> torch.Tensor:
    """(B,) how far the target travels per unit of the source's travel (both in their own
    height-1 network spaces): the ratio of their hip heights (see the module).

    Args: src_rest (B, Ns, 3), tgt_rest (B, Nt, 3) padded rests with (B,) counts (None: all);
    src_centres, tgt_centres (B, K, 3) their part centres.
    """
    com = _mean(src_rest, src_n)
    part = (src_centres - com[:, None]).norm(dim=-1).argmin(dim=1)
    hs = hip_heights(src_rest, src_n, src_centres, part)
    ht = hip_heights(tgt_rest, tgt_n, tgt_centres.to(hs.dtype), part)
    ok = (hs > MIN_HIP) & (ht > MIN_HIP)
    ratio = torch.where(ok, ht / torch.where(ok, hs, torch.ones_like(hs)), torch.ones_like(hs))
    return ratio.clamp(1.0 / MAX_RATIO, MAX_RATIO)


def target_travel(shift: torch.Tensor, scale: torch.Tensor, src_q: torch.Tensor | None = None,
                  tgt_q: torch.Tensor | None = None) -> torch.Tensor:
    """(B, 3) what goes on every part translation of the target: ``shift`` (B, 3), the travel
    taken off the source (its own frame), times ``scale`` (B,), carried through the heading turns
    (``sfpt_warp.heading``: a turn maps x to ``Q x + d``): ``Q_tᵀ Q_s · scale · shift``, with
    ``src_q`` / ``tgt_q`` (B, 3, 3) the two meshes' ``Q`` (None: not turned)."""
    move = shift * scale[:, None].to(shift.dtype)
    if src_q is not None:
        move = torch.einsum("bij,bj->bi", src_q.to(move), move)
    if tgt_q is not None:
        move = torch.einsum("bji,bj->bi", tgt_q.to(move), move)
    return move
