"""Stand the posed source back up: undo its global rigid motion before the network, redo it after.

The network was trained on poses whose body stays roughly upright over its rest position (the anny
pairs keep the hips above their rest place), so a source lying down, falling or flipping is far
outside what it has seen. :class:`GlobalMotion` fits the rigid motion of the whole source (rest →
posed, one Procrustes over all its vertices, equal weights) and, where its angle is large, removes
it: the network transfers the *upright* pose, and the same motion is then applied to the target's
part transforms, about the target's own vertex centroid, with the centroid's displacement carried
over in height-1 units (network space: each mesh's rest has height 1).

Only a fraction ``f`` of the motion is undone, ``f = smoothstep((θ − start) / (full − start))``
of the fitted angle θ (rotation ``exp(f · log R)``, displacement ``f · d``), so small everyday
rotations (the network handles them better as they are: docs/results.md) are left alone and an
animation passing through ``start`` changes smoothly. ``start = full = 0`` switches it off.

Shapes: rest, posed (B, N, 3) network space, padded, with (B,) vertex counts; rotations act on column vectors,
quaternions are xyzw, part transforms act about part centres ``v' = R_k (v − C_k) + C_k + t_k``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from sfpt_warp.model import OPS, matrix_to_quaternion, quat_mul, quaternion_to_matrix

__all__ = ["GlobalMotion", "global_motion", "undo_fraction", "vertex_centroid"]


def undo_fraction(angle: torch.Tensor, start_deg: float, full_deg: float) -> torch.Tensor:
    """(B,) fraction of a motion of ``angle`` (radians) to undo: 0 below ``start_deg``, 1 above
    ``full_deg``, smoothstep between (a hard step where they are equal)."""
    a, b = math.radians(start_deg), math.radians(full_deg)
    if b <= a:
        return (angle >= a).to(angle.dtype)
    x = ((angle - a) / (b - a)).clamp(0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def vertex_centroid(v: torch.Tensor, n_verts: torch.Tensor | None = None) -> torch.Tensor:
    """(B, N, 3) padded vertices, (B,) valid counts (None: all) → (B, 3) mean of the valid ones
    (the centre of one part that holds every vertex with weight 1)."""
    one_part = torch.ones(v.shape[1], 1, dtype=v.dtype, device=v.device)
    return OPS.part_centroids(v, one_part, n_verts=n_verts)[:, 0]


@dataclass
class GlobalMotion:
    """The part of a source's global rigid motion that is undone, per mesh (B,).

    ``x ↦ rot (x − c_rest) + c_rest + shift``: ``rot`` (B, 3, 3) and its quaternion ``quat``
    (B, 4) xyzw, ``c_rest`` (B, 3) the source rest's vertex centroid, ``shift`` (B, 3) the part of
    the centroid's displacement; ``angle`` (B,) the whole fitted rotation's angle (radians) and
    ``fraction`` (B,) the part of it undone."""

    rot: torch.Tensor
    quat: torch.Tensor
    c_rest: torch.Tensor
    shift: torch.Tensor
    angle: torch.Tensor
    fraction: torch.Tensor

    @property
    def active(self) -> bool:
        """Whether any mesh is moved at all (one host read)."""
        return bool((self.fraction > 0).any())

    def undo_points(self, v: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """(B, N, 3) posed points → the same with the motion removed (padded rows zero)."""
        out = torch.einsum("bnj,bji->bni", v - self.c_rest[:, None] - self.shift[:, None], self.rot)
        return (out + self.c_rest[:, None]) * mask.to(v.dtype)[..., None]

    def undo_normals(self, n: torch.Tensor) -> torch.Tensor:
        """(B, N, 3) normals → rotated back (rowᵢ · rot = rotᵀ nᵢ)."""
        return torch.einsum("bnj,bji->bni", n, self.rot)

    def redo_transforms(self, quat: torch.Tensor, trans: torch.Tensor, centres: torch.Tensor,
                        pivot: torch.Tensor):
        """Part transforms computed on the upright pose → the same parts in the real pose.

        With the motion applied about ``pivot`` (B, 3) (the mesh's own rest centroid):
        ``q'_k = q ⊗ q_k``, ``t'_k = rot (C_k + t_k − pivot) + pivot + shift − C_k``.
        Args: quat (B, K, 4) xyzw, trans (B, K, 3), centres (B, K, 3). Returns (quat', trans')."""
        q = quat_mul(self.quat[:, None].expand_as(quat).to(quat.dtype), quat)
        p = (centres + trans - pivot[:, None]).to(self.rot.dtype)
        moved = torch.einsum("bij,bkj->bki", self.rot, p) + pivot[:, None] + self.shift[:, None]
        return q, (moved - centres).to(trans.dtype)


@torch.no_grad()
def global_motion(rest: torch.Tensor, posed: torch.Tensor, n_verts: torch.Tensor | None, start_deg: float,
                  full_deg: float) -> GlobalMotion:
    """Fit the whole-mesh rigid motion rest → posed (weighted Procrustes with one part holding
    every vertex at weight 1: proper rotation, about the vertex centroid) and the fraction of it to
    undo (:func:`undo_fraction`). Float64 inside, returned in ``rest``'s dtype.

    Args: rest, posed (B, N, 3) padded; n_verts (B,) valid rows (None: all);
    start_deg, full_deg: the angles (degrees) where undoing starts and where it is complete."""
    dt = rest.dtype
    one_part = torch.ones(rest.shape[1], 1, dtype=torch.float64, device=rest.device)
    R, d, c = OPS.weighted_procrustes(rest.double(), posed.double(), one_part, n_verts=n_verts,
                                      return_centres=True)  # y − c − d ≈ R (x − c), per mesh
    R, d, cx = R[:, 0], d[:, 0], c[:, 0]
    q = matrix_to_quaternion(R)  # w ≥ 0: the angle is in [0, π]
    half = torch.atan2(q[..., :3].norm(dim=-1), q[..., 3])
    angle = 2.0 * half
    f = undo_fraction(angle, start_deg, full_deg)
    axis = q[..., :3] / q[..., :3].norm(dim=-1, keepdim=True).clamp_min(1e-300)
    qf = torch.cat([axis * torch.sin(f * half)[..., None], torch.cos(f * half)[..., None]], -1)
    return GlobalMotion(rot=quaternion_to_matrix(qf).to(dt), quat=qf.to(dt), c_rest=cx.to(dt),
                        shift=(f[:, None] * d).to(dt), angle=angle.to(dt), fraction=f.to(dt))
