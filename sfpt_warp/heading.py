"""Test-time heading correction: a character turned a little about +Y is turned to face +Z exactly
before the network, and the network's answer is turned back.

The network was trained on characters facing +Z at rest, and it is sensitive to the heading
(validation, docs/results.md: the whole pair turned by 5° scores +3.6 % PMD on the anny bodies, by
15° +25 %). A character's heading is read off its left-right mirror symmetry: the vertical plane
through its vertex centroid across which the mesh best matches its mirror image (mean distance of
each of ~500 mirrored vertices to its nearest vertex: a KD-tree on the CPU, a brute-force
nearest search with torch on a GPU; a 5° grid over ±``MAX_DEG``, its 13 angles in one
evaluation, then three refinements of 6 angles each about the best so far, at 1.25°, 0.31° and
0.08° spacing: 31 angles in 4 evaluations, on a GPU one host read each). Front
and back share that plane, so the declared front (+Z) picks the side: only turns within
±``MAX_DEG`` are found. The correction is applied only where it is clear: a turn of at least
``DEADBAND_DEG`` (the estimate on characters that face +Z exactly is within ±2.7° on the shared
characters and anny bodies, docs/results.md) and a symmetry score (the best mean distance over
the median over the grid) of at most ``MAX_SCORE`` (an asymmetric mesh, e.g. a character with a
weapon in one hand, has no reliable plane); elsewhere nothing changes.

Network space (+Y up, +Z front, rest bounding-box centre at the origin, height 1). A turn by θ is
``R_y(θ) = [[cos θ, 0, sin θ], [0, 1, 0], [−sin θ, 0, cos θ]]`` (+Z towards +X for θ > 0). A mesh
estimated at θ is canonicalised by ``x̃ = Q x + d`` with ``Q = R_y(−θ)`` and ``d`` re-centring its
bounding box at the origin; a rigid part motion found there, ``ỹ = R̃ (x̃ − c̃) + c̃ + t̃``, is in
the mesh's own frame ``R = Qᵀ R̃ Q``, ``c = Qᵀ (c̃ − d)``, ``t = Qᵀ t̃`` (quaternions xyzw:
``q = q_Qᵀ ⊗ q̃ ⊗ q_Q``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import torch

__all__ = ["DEADBAND_DEG", "MAX_DEG", "MAX_SCORE", "Turn", "batch_turns", "estimate_heading", "heading_turn",
           "rotation_about_y", "turn_mesh_batch", "turn_pair_batch", "turn_parts"]

MAX_DEG = 30.0
"""Largest heading error looked for, degrees (either way)."""

DEADBAND_DEG = 3.0
"""Smallest heading error corrected, degrees."""

MAX_SCORE = 0.5
"""Largest symmetry score (best mean mirror distance / median over the grid) trusted."""

_SAMPLES = 500  # vertices used by the estimate (evenly spaced in the mesh's order)
_GRID_DEG = 5.0
_REFINE_SIDE = 3  # new angles each side of the best one per refinement (spacing ÷ 4 each time)
_REFINE_STAGES = 3  # 5° → 1.25° → 0.31° → 0.08°: the estimate within ±0.08° of the bracketed minimum
_CHUNK = 16384  # vertices per brute-force block on a GPU
_BLOCK = 1 << 23  # float64 squared distances held at once by the brute force (64 MB)


def rotation_about_y(deg: float) -> np.ndarray:
    """(3, 3) float64 R_y(θ), θ in degrees (+Z towards +X for θ > 0)."""
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _normal(deg: float) -> np.ndarray:
    """(3,) the left-right axis (+X) turned about +Y by θ degrees: the mirror plane's normal."""
    a = math.radians(deg)
    return np.array([math.cos(a), 0.0, -math.sin(a)])


def _kdtree_cost(v: np.ndarray, p: np.ndarray):
    """costs(θs degrees) -> (len(θs),) float64: for each angle, the mean distance of the samples
    ``p`` (S, 3) mirrored across the plane of normal ``_normal(θ)`` through the origin to their
    nearest vertex of ``v`` (N, 3), with a KD-tree (CPU, every core; the angles in one query,
    ~0.2 ms an angle at S = 500 on 2 cores)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(v)

    def costs(degs) -> np.ndarray:
        n = np.stack([_normal(d) for d in degs])  # (A, 3)
        q = p[None] - 2.0 * (p @ n.T).T[..., None] * n[:, None]  # (A, S, 3)
        return tree.query(q.reshape(-1, 3), workers=-1)[0].reshape(len(degs), -1).mean(1)  # all cores: the same distances
    return costs


def _brute_cost(v: np.ndarray, p: np.ndarray, device):
    """The same costs as :func:`_kdtree_cost`, by brute force with torch on ``device`` (a GPU:
    squared distances to blocks of ``_CHUNK`` vertices pick each mirrored sample's nearest vertex,
    its distance then taken exactly; float64, at most ``_BLOCK`` distances held at once, one host
    read per call, whatever the angles)."""
    pt = torch.as_tensor(p, dtype=torch.float64, device=device)
    vt = torch.as_tensor(v, dtype=torch.float64, device=device)
    blocks = [(i, c, (c * c).sum(1)) for i, c in zip(range(0, len(vt), _CHUNK), vt.split(_CHUNK))]

    def costs(degs) -> np.ndarray:
        n = pt.new_tensor(np.stack([_normal(d) for d in degs]))  # (A, 3)
        q = (pt[None] - 2.0 * (n @ pt.T)[..., None] * n[:, None]).reshape(-1, 3)  # (A·S, 3)
        dist = []
        for qi in q.split(max(1, _BLOCK // min(len(vt), _CHUNK))):  # rows × block ≤ _BLOCK
            best = [(cc - 2.0 * (qi @ c.T)).min(1) for _, c, cc in blocks]  # |q − v|² − |q|²
            k = torch.stack([b.values for b in best]).argmin(0)  # each mirrored sample's block
            idx = torch.stack([b.indices + i for (i, _, _), b in zip(blocks, best)]).gather(0, k[None])[0]
            dist.append((qi - vt[idx]).norm(dim=1))
        return torch.cat(dist).reshape(len(degs), -1).mean(1).cpu().numpy()
    return costs


def estimate_heading(vertices, device=None) -> tuple[float, float]:
    """(θ degrees, symmetry score) of a rest mesh (N, 3), +Y up: the turn about +Y of its mirror
    plane from the YZ plane, within ±MAX_DEG, and the score (0 = a perfect mirror image; see the
    module). Deterministic. ``device``: where the nearest-vertex distances are computed (None or
    "cpu": a KD-tree; a GPU: torch, the same search on the same float64 distances)."""
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    if len(v) < 4 or not np.isfinite(v).all():
        return 0.0, float("inf")
    v = v - v.mean(0)
    p = v[np.linspace(0, len(v) - 1, _SAMPLES).astype(np.int64)] if len(v) > _SAMPLES else v
    on_cpu = device is None or torch.device(device).type == "cpu"
    costs_of = _kdtree_cost(v, p) if on_cpu else _brute_cost(v, p, device)

    grid = np.arange(-MAX_DEG, MAX_DEG + 1e-9, _GRID_DEG)
    costs = costs_of(grid)  # the grid's angles in one evaluation
    i = int(costs.argmin())
    theta, best, step = float(grid[i]), float(costs[i]), _GRID_DEG
    for _ in range(_REFINE_STAGES):  # a finer comb about the best angle, in one evaluation each
        step /= _REFINE_SIDE + 1
        offsets = step * np.concatenate([np.arange(-_REFINE_SIDE, 0), np.arange(1, _REFINE_SIDE + 1)])
        degs = theta + offsets[np.abs(theta + offsets) <= MAX_DEG + 1e-9]
        c = costs_of(degs)
        j = int(c.argmin())
        if c[j] < best:  # ties keep the earlier (coarser) angle: deterministic
            theta, best = float(degs[j]), float(c[j])
    median = float(np.median(costs))
    return theta, (best / median if median > 0 else float("inf"))


@dataclass(frozen=True, eq=False)
class Turn:
    """The canonicalising map of one mesh, ``x̃ = Q x + d``: ``deg`` its estimated heading (0 = none
    applied: Q = I, d = 0), Q (3, 3), d (3,) float64."""

    deg: float
    Q: np.ndarray
    d: np.ndarray

    @property
    def active(self) -> bool:
        return self.deg != 0.0

    def apply(self, points: np.ndarray) -> np.ndarray:
        """(…, 3) points of this mesh (or a posed frame of it) -> the canonical frame, same dtype."""
        p = np.asarray(points)
        return (p @ self.Q.T + self.d).astype(p.dtype, copy=False)


def heading_turn(vertices, device=None) -> Turn:
    """The :class:`Turn` that makes a rest mesh (N, 3) (network space) face +Z, or the identity
    where the heading is within the dead band or not reliable (see the module); ``device`` as in
    :func:`estimate_heading`."""
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    deg, score = estimate_heading(v, device)
    if abs(deg) < DEADBAND_DEG or not score <= MAX_SCORE:
        return Turn(0.0, np.eye(3), np.zeros(3))
    Q = rotation_about_y(-deg)
    w = v @ Q.T
    d = -0.5 * (w.min(0) + w.max(0))
    d[1] = 0.0  # a turn about +Y keeps the height and its centre
    return Turn(deg, Q, d)


def _turns_tensors(turns, like: torch.Tensor):
    Q = torch.as_tensor(np.stack([t.Q for t in turns]), dtype=like.dtype, device=like.device)
    d = torch.as_tensor(np.stack([t.d for t in turns]), dtype=like.dtype, device=like.device)
    return Q, d


def batch_turns(mesh) -> list[Turn]:
    """One :class:`Turn` per mesh of a ``MeshBatch`` (its valid vertices; the estimate on the
    batch's device)."""
    verts, n = mesh.verts.detach().cpu().numpy(), mesh.n_verts.cpu().numpy()
    return [heading_turn(verts[b, : int(n[b])], mesh.verts.device) for b in range(len(verts))]


def turn_mesh_batch(mesh, turns: list[Turn]):
    """A ``MeshBatch`` with mesh b's vertices mapped by ``turns[b]`` (normals turned; padded rows
    stay zero; faces, edges and graph unchanged); the batch itself where no turn is active."""
    if not any(t.active for t in turns):
        return mesh
    Q, d = _turns_tensors(turns, mesh.verts)
    m = mesh.mask[..., None].to(mesh.verts.dtype)
    verts = (torch.einsum("bij,bnj->bni", Q, mesh.verts) + d[:, None]) * m
    return replace(mesh, verts=verts, normals=torch.einsum("bij,bnj->bni", Q, mesh.normals))


def turn_pair_batch(batch):
    """A ``PairBatch`` with the source (rest and posed, the rest's turn) and the target rest
    canonicalised (ground truth untouched: the network never sees it), and the two lists of turns."""
    src, tgt = batch_turns(batch.src_rest), batch_turns(batch.tgt_rest)
    out = replace(batch, src_rest=turn_mesh_batch(batch.src_rest, src), src_posed=turn_mesh_batch(batch.src_posed, src),
                  tgt_rest=turn_mesh_batch(batch.tgt_rest, tgt))
    return out, src, tgt


def turn_parts(turns: list[Turn], centres=None, rotations=None, quats=None, translations=None, back: bool = True):
    """Part centres (B, K, 3), rotations (B, …, K, 3, 3), unit quaternions (B, …, K, 4) xyzw and
    translations (B, …, K, 3), mesh b's mapped by ``turns[b]``: from the canonical frame to the
    mesh's own (``back``; see the module) or the other way. None passes through. Returns the four
    in that order."""
    from sfpt_warp.model import matrix_to_quaternion, quat_mul

    like = next(x for x in (centres, rotations, quats, translations) if x is not None)
    if not any(t.active for t in turns):
        return centres, rotations, quats, translations
    Q, d = _turns_tensors(turns, like)  # (B, 3, 3), (B, 3)
    A = Q.transpose(-1, -2) if back else Q  # the rotation applied: Qᵀ back, Q forwards

    def per_part(axes: int):  # A broadcast over the ``axes`` axes between the batch and the entry
        return A.view(A.shape[0], *([1] * axes), 3, 3)

    out_c = None
    if centres is not None:
        out_c = torch.einsum("bij,bkj->bki", A, centres - d[:, None]) if back else \
            torch.einsum("bij,bkj->bki", A, centres) + d[:, None]
    out_R = None
    if rotations is not None:
        A_ = per_part(rotations.dim() - 3)
        out_R = A_ @ rotations @ A_.transpose(-1, -2)
    out_q = None
    if quats is not None:
        qA = matrix_to_quaternion(A).view(A.shape[0], *([1] * (quats.dim() - 2)), 4)
        out_q = quat_mul(quat_mul(qA, quats), qA * qA.new_tensor([-1.0, -1.0, -1.0, 1.0]))
    out_t = None
    if translations is not None:
        out_t = (per_part(translations.dim() - 2) @ translations[..., None])[..., 0]
    return out_c, out_R, out_q, out_t
