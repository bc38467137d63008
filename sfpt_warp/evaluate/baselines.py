"""Non-learned pose-transfer baselines, each a :class:`~sfpt_warp.evaluate.method.Method`.

* :class:`RestBaseline` ("rest") -- the target left at rest: the floor any method must beat.
* :class:`NNDisplacement` ("nn_disp") -- each target vertex copies the displacement of its
  nearest source rest vertex, after normalising both rest meshes.
* :class:`RotationFieldTransfer` ("rotfield") -- the stronger baseline: local rotations of the
  source (per-vertex Procrustes of a mesh neighbourhood, proper rotations) are copied onto the
  target through a nearest-point correspondence of the aligned rest meshes, and the target is
  posed by integrating those rotations over its own edges (a sparse least-squares solve, the
  rotation-only form of Sumner & Popovic's deformation transfer), anchored to the nn_disp
  positions. Offsets are rotated rather than only translated, and edge lengths stay close to
  the target's own.

All work in plain numpy/scipy (float64) on the sample's network-space meshes and return the
prediction in the target's frame (same centre/scale as ``sample.tgt.rest``).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import factorized
from scipy.spatial import cKDTree

from sfpt_warp.data.sample import PairSample
from sfpt_warp.errors import InputError
from sfpt_warp.evaluate.method import Prediction
from sfpt_warp.mesh.topology import unique_edges


# --------------------------------------------------------------------------- helpers
def normalise_frame(rest: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """Bounding-box frame of a rest mesh.

    Args:
        rest: (N, 3) rest vertices, +Y up.
    Returns:
        centre (3,) bounding-box centre, height (Y extent, > 0), extent (3,) per-axis box size
        (zero extents replaced by the height).
    """
    lo, hi = rest.min(axis=0), rest.max(axis=0)
    h = float(hi[1] - lo[1])
    if not h > 0:
        raise InputError("rest mesh has zero height (Y extent)")
    ext = np.where(hi - lo > 1e-12 * h, hi - lo, h)
    return (lo + hi) / 2.0, h, ext


def _correspondence_coords(rest: np.ndarray, align: str) -> np.ndarray:
    """Rest vertices mapped to a common space for nearest-point matching.

    ``align="height"``: ``(v - centre) / height`` (network-space normalisation);
    ``align="bbox"``: ``(v - centre) / extent`` per axis (bounding boxes matched anisotropically).
    """
    c, h, ext = normalise_frame(rest)
    if align == "height":
        return (rest - c) / h
    if align == "bbox":
        return (rest - c) / ext
    raise InputError(f"unknown align mode {align!r} (use 'height' or 'bbox')")


def _sample_arrays(sample: PairSample) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    s = np.asarray(sample.src.rest, dtype=np.float64)
    p = np.asarray(sample.src_posed, dtype=np.float64)
    t = np.asarray(sample.tgt.rest, dtype=np.float64)
    if s.shape != p.shape or s.ndim != 2 or s.shape[1] != 3:
        raise InputError(f"source {sample.src.name!r}: posed shape {p.shape} does not match rest {s.shape}")
    if t.ndim != 2 or t.shape[1] != 3 or t.shape[0] == 0:
        raise InputError(f"target {sample.tgt.name!r}: rest must have shape (N, 3), got {t.shape}")
    return s, p, t


def nn_displacements(sample: PairSample, align: str = "height", k: int = 1):
    """Target-rest-frame displacements copied from the nearest source vertices.

    Both rest meshes are normalised by their own bounding-box centre and height; the source
    displacement ``P_j - S_j`` of the nearest source rest vertex ``j`` (in the ``align`` space)
    is scaled by ``h_t / h_s``. With ``k > 1`` the k nearest displacements are averaged.

    Returns:
        disp (Nt, 3) displacement per target vertex (target units), idx (Nt, k) source indices.
    """
    s, p, t = _sample_arrays(sample)
    _, h_s, _ = normalise_frame(s)
    _, h_t, _ = normalise_frame(t)
    tree = cKDTree(_correspondence_coords(s, align))
    _, idx = tree.query(_correspondence_coords(t, align), k=k)
    idx = np.asarray(idx).reshape(t.shape[0], k)
    disp = (p - s)[idx].mean(axis=1) * (h_t / h_s)
    return disp, idx


def project_to_rotation(m: np.ndarray) -> np.ndarray:
    """Nearest proper rotation (det +1) to each 3x3 matrix in the Frobenius norm.

    Args:
        m: (..., 3, 3).
    Returns:
        (..., 3, 3) ``U diag(1, 1, det(U V^T)) V^T`` from the SVD ``m = U S V^T``.
    """
    u, _, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt))
    d = np.where(d == 0, 1.0, d)
    u = u.copy()
    u[..., :, 2] *= d[..., None]
    return u @ vt


def ring_neighbourhoods(edges: np.ndarray, n: int, ring: int) -> sp.csr_matrix:
    """Binary (n, n) matrix: 1 where j is within ``ring`` edges of i (i itself included)."""
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    a = sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n))
    a = (a + sp.identity(n)).tocsr()
    m = a.copy()
    for _ in range(ring - 1):
        m = m @ a
    m.data[:] = 1.0
    return m.tocsr()


def local_rotations(rest: np.ndarray, posed: np.ndarray, edges: np.ndarray, ring: int = 2) -> np.ndarray:
    """Per-vertex proper rotation of the mesh neighbourhood from rest to posed (Kabsch, det +1).

    For vertex i with neighbourhood N(i) (``ring``-ring, i included) and means ``s_bar``, ``p_bar``:
    ``H_i = sum_{n in N(i)} (s_n - s_bar)(p_n - p_bar)^T``, ``R_i = argmin_{R in SO(3)}
    sum ||R (s_n - s_bar) - (p_n - p_bar)||^2`` (= :func:`project_to_rotation` of ``H_i^T``).
    Vertices without neighbours get the identity.

    Args:
        rest, posed: (N, 3) float64 same vertex order.
        edges: (E, 2) undirected edges.
    Returns:
        (N, 3, 3) rotations acting on column vectors (``p - p_bar ~ R (s - s_bar)``).
    """
    n = rest.shape[0]
    m = ring_neighbourhoods(edges, n, ring)
    cnt = np.asarray(m.sum(axis=1)).reshape(n, 1)
    s_bar = (m @ rest) / cnt
    p_bar = (m @ posed) / cnt
    outer = (posed[:, :, None] * rest[:, None, :]).reshape(n, 9)  # p s^T, row-major
    cov = (m @ outer).reshape(n, 3, 3) - cnt[:, :, None] * (p_bar[:, :, None] * s_bar[:, None, :])
    # cov = sum (p - p_bar)(s - s_bar)^T = H^T; the best R maximises trace(R^T cov).
    eye = np.eye(3)
    degenerate = np.linalg.norm(cov.reshape(n, 9), axis=1) < 1e-20
    cov[degenerate] = eye
    return project_to_rotation(cov)


def integrate_rotations(rest: np.ndarray, edges: np.ndarray, rotations: np.ndarray, anchor: np.ndarray,
                        anchor_weight: float) -> np.ndarray:
    """Vertex positions whose edges follow per-vertex rotations of the rest edges.

    Minimises ``sum_{(a,b) in E} || (x_a - x_b) - Rbar_ab (r_a - r_b) ||^2 + lam * sum_i ||x_i - y_i||^2``
    with ``Rbar_ab = (R_a + R_b) / 2`` and the anchor positions ``y`` (which fix each connected
    component's translation; a small ``lam`` leaves the shape to the rotations, a large one keeps
    ``x`` near ``y``). Normal equations:
    ``(B^T B + lam I) x = B^T d + lam y`` with the (E, N) incidence matrix ``B``.

    Args:
        rest: (N, 3) rest vertices; edges: (E, 2); rotations: (N, 3, 3); anchor: (N, 3);
        anchor_weight: lam > 0 (per vertex, relative to unit edge weights).
    Returns:
        (N, 3) float64 positions.
    """
    n = rest.shape[0]
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    ne = len(e)
    b = sp.coo_matrix((np.r_[np.ones(ne), -np.ones(ne)], (np.r_[np.arange(ne), np.arange(ne)], np.r_[e[:, 0], e[:, 1]])),
                      shape=(ne, n)).tocsr()
    r_bar = 0.5 * (rotations[e[:, 0]] + rotations[e[:, 1]])
    d = np.einsum("eij,ej->ei", r_bar, rest[e[:, 0]] - rest[e[:, 1]])
    lhs = (b.T @ b + anchor_weight * sp.identity(n)).tocsc()
    rhs = b.T @ d + anchor_weight * anchor
    solve = factorized(lhs)
    return np.stack([solve(np.ascontiguousarray(rhs[:, c])) for c in range(3)], axis=1)


# --------------------------------------------------------------------------- methods
class RestBaseline:
    """The target left at rest (prediction = ``tgt.rest``)."""

    name = "rest"

    def predict(self, sample: PairSample) -> Prediction:
        return Prediction(np.asarray(sample.tgt.rest, dtype=np.float64).copy())


class NNDisplacement:
    """Nearest-neighbour displacement transfer.

    ``x_i = t_i + (h_t / h_s) (P_j - S_j)``, ``j`` = the source rest vertex nearest to target rest
    vertex ``i`` once both are normalised (``align``: "height" = network-space normalisation,
    "bbox" = per-axis bounding boxes matched).
    """

    def __init__(self, align: str = "height", name: str = "nn_disp"):
        self.align = align
        self.name = name

    def predict(self, sample: PairSample) -> Prediction:
        t = np.asarray(sample.tgt.rest, dtype=np.float64)
        disp, _ = nn_displacements(sample, self.align)
        return Prediction(t + disp)


class RotationFieldTransfer:
    """Local source rotations copied onto the target and integrated over its edges.

    1. Source rotation field: :func:`local_rotations` (``ring``-ring Kabsch, det +1) from
       ``src.rest`` to ``src_posed``.
    2. Correspondence: the ``k`` nearest source rest vertices of each target rest vertex in the
       ``align`` space; the target rotation is the projection onto SO(3) of their mean.
    3. Posing: :func:`integrate_rotations` over the target's unique edges (in height-normalised
       units), anchored with ``anchor_weight`` to the :class:`NNDisplacement` prediction: the
       edges follow the copied rotations, the anchor keeps positions (and each connected
       component's placement) close to the source's displaced surface and stops small rotation
       errors from accumulating along limbs.

    Defaults were chosen on anny bodies (cross-topology pairs, random limb poses) and the bent
    tubes of :mod:`sfpt_warp.evaluate.synthetic`; see docs/evaluation.md for the numbers.
    """

    def __init__(self, ring: int = 1, k: int = 4, align: str = "bbox", anchor_weight: float = 0.3,
                 name: str = "rotfield"):
        if ring < 1 or k < 1 or not anchor_weight > 0:
            raise InputError("RotationFieldTransfer needs ring >= 1, k >= 1, anchor_weight > 0")
        self.ring, self.k, self.align, self.anchor_weight, self.name = ring, k, align, anchor_weight, name

    def predict(self, sample: PairSample) -> Prediction:
        s, p, t = _sample_arrays(sample)
        src_edges = unique_edges(sample.src.faces, s.shape[0])
        tgt_edges = unique_edges(sample.tgt.faces, t.shape[0])
        rot_s = local_rotations(s, p, src_edges, self.ring)
        _, idx = nn_displacements(sample, self.align, self.k)
        disp = (p - s)[idx[:, 0]] * (normalise_frame(t)[1] / normalise_frame(s)[1])  # = NNDisplacement
        rot_t = project_to_rotation(rot_s[idx].mean(axis=1))
        if len(tgt_edges) == 0:  # a point cloud: nothing to integrate
            return Prediction(t + disp)
        c_t, h_t, _ = normalise_frame(t)
        t_n = (t - c_t) / h_t  # solve in normalised units so anchor_weight is scale-free
        x = integrate_rotations(t_n, tgt_edges, rot_t, (t + disp - c_t) / h_t, self.anchor_weight)
        return Prediction(x * h_t + c_t)


BASELINES = {"rest": RestBaseline, "nn_disp": NNDisplacement, "rotfield": RotationFieldTransfer}
