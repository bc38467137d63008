"""Decimation to the network's resolution and the exact map back to full resolution.

``decimate`` reduces a (welded) mesh to at most ``max_faces`` triangles with quadric edge
collapse (fast-simplification). ``build_map_back`` then ties every full-resolution point to
its *closest point* on the low-resolution surface (exact point-triangle distance, not the
nearest centroid): the triangle, the barycentric coordinates of that closest point, and the
residual offset (point - closest point) in the triangle's orthonormal frame.

- ``MapBack.apply(values)`` interpolates per-vertex values (weights, labels, ...) with the
  barycentrics.
- ``MapBack.apply_positions(low_vertices)`` rebuilds positions: closest point + offset in the
  *moved* triangle's frame. At rest this reproduces the full mesh; under any rigid motion of
  the low-resolution mesh it reproduces the rigidly moved full mesh exactly (to float
  rounding), points off the low-resolution surface included: the frame rotates with the
  triangle. Under deformation the offset follows its triangle (rotated, not stretched).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from sfpt_warp.errors import InputError

DEFAULT_MAX_FACES = 5000


# ----------------------------------------------------------------------------- decimation
def decimate(vertices: np.ndarray, faces: np.ndarray, max_faces: int = DEFAULT_MAX_FACES
             ) -> tuple[np.ndarray, np.ndarray]:
    """Reduce a triangle mesh to at most ``max_faces`` faces (quadric edge collapse).

    Meshes already at or under ``max_faces`` come back unchanged (copies). If the simplifier
    fails or returns nothing usable, the mesh comes back unchanged too (robust fallback; the
    caller sees ``len(faces) > max_faces``). Degenerate faces are dropped from the output and
    unreferenced vertices removed.

    One quadric pass can stop far above its target on a huge mesh (a 628k-face body: ~80k faces
    whatever the target, after 13 s). So meshes above ``STAGE_ABOVE × max_faces`` faces are first
    reduced in passes of ÷3, and a pass that still ends above ``2 × max_faces`` (or a retry that
    gets no closer) is continued from its own output; a pass that lands just above the budget is
    retried from the same start with a tightened target, as before (on the project's 58 data
    characters, at 5,000 and 2,000 faces, the result is the same as before staging existed).

    Args:
        vertices: (N, 3) float positions; weld first (split seams would tear the surface).
        faces: (F, 3) int triangles.
        max_faces: target face budget (the network's resolution, default 5000).
    Returns:
        (M, 3) float64 low-resolution vertices, (F', 3) int64 faces, F' <= max_faces on success.
    """
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if max_faces < 1:
        raise InputError(f"max_faces must be >= 1, got {max_faces}")
    if len(f) <= max_faces:
        return v.copy(), f.copy()
    sv, sf = v, f  # where the next pass starts
    for _ in range(12):  # huge: ÷3 a pass down to STAGE_ABOVE × the budget (3^12 ≈ 5·10^5 × it)
        if len(sf) <= STAGE_ABOVE * max_faces:
            break
        out = _simplify(sv, sf, max(len(sf) // 3, STAGE_ABOVE * max_faces))
        if out is None:
            return v.copy(), f.copy()
        if len(out[1]) > 0.9 * len(sf):
            break  # (almost) no progress: let the passes below try
        sv, sf = out
    target, last = max_faces, None
    for _ in range(8):
        out = _simplify(sv, sf, target)
        if out is None:
            return v.copy(), f.copy()
        lv, lf = out
        if len(lf) <= max_faces:
            break
        if len(lf) > 2 * max_faces or (last is not None and len(lf) >= last):
            if len(lf) >= len(sf):
                break  # no progress at all
            sv, sf, target, last = lv, lf, max_faces, None  # stalled: go on from this output
        else:  # just above the budget: tighten and retry from the same start
            target, last = max(1, int(target * max_faces / len(lf)) - 1), len(lf)
    if len(lf) == 0 or not np.isfinite(lv).all():
        return v.copy(), f.copy()
    return lv, lf


STAGE_ABOVE = 32  # meshes above this many times the face budget are pre-reduced in ÷3 passes


def _simplify(v: np.ndarray, f: np.ndarray, target: int) -> tuple[np.ndarray, np.ndarray] | None:
    """One quadric pass of fast_simplification to ``target`` faces, compacted; None if it fails."""
    import fast_simplification

    try:
        lv, lf = fast_simplification.simplify(v, f.astype(np.int32), target_count=target)
    except Exception:  # noqa: BLE001 - any failure: the caller keeps full resolution
        return None
    return _compact(np.asarray(lv, np.float64), np.asarray(lf, np.int64))


def _compact(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop faces with repeated indices and vertices no face uses."""
    f = f.reshape(-1, 3)
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
    used = np.unique(f)
    remap = np.full(len(v), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return v[used], remap[f]


# ----------------------------------------------------------------------------- closest point
def closest_point_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray
                               ) -> tuple[np.ndarray, np.ndarray]:
    """Exact closest point of each point on its triangle (Ericson, Real-Time Collision Detection 5.1.5).

    Args:
        p, a, b, c: (P, 3) float64 points and triangle corners (row-wise pairs).
    Returns:
        q: (P, 3) closest points; bary: (P, 3) barycentrics of q (non-negative, sum 1), so
        q = bary[:, 0] a + bary[:, 1] b + bary[:, 2] c. Degenerate triangles are handled
        (the closest point on their edges / corners is returned).
    """
    ab, ac, ap = b - a, c - a, p - a
    bp, cp = p - b, p - c
    d1 = np.einsum("ij,ij->i", ab, ap)
    d2 = np.einsum("ij,ij->i", ac, ap)
    d3 = np.einsum("ij,ij->i", ab, bp)
    d4 = np.einsum("ij,ij->i", ac, bp)
    d5 = np.einsum("ij,ij->i", ab, cp)
    d6 = np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2

    def ratio(num, den):
        return np.divide(num, den, out=np.zeros_like(num), where=np.abs(den) > 1e-300)

    # interior by default: (u, v, w) weights of (a, b, c)
    den = va + vb + vc
    v_ = ratio(vb, den)
    w_ = ratio(vc, den)
    u_ = 1.0 - v_ - w_
    # regions in reverse priority order, so the highest-priority test is written last
    t_bc = ratio(d4 - d3, (d4 - d3) + (d5 - d6))
    m = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)  # edge bc
    u_, v_, w_ = np.where(m, 0.0, u_), np.where(m, 1 - t_bc, v_), np.where(m, t_bc, w_)
    t_ac = ratio(d2, d2 - d6)
    m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)  # edge ac
    u_, v_, w_ = np.where(m, 1 - t_ac, u_), np.where(m, 0.0, v_), np.where(m, t_ac, w_)
    t_ab = ratio(d1, d1 - d3)
    m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)  # edge ab
    u_, v_, w_ = np.where(m, 1 - t_ab, u_), np.where(m, t_ab, v_), np.where(m, 0.0, w_)
    for m, (uu, vv, ww) in (((d6 >= 0) & (d5 <= d6), (0.0, 0.0, 1.0)),  # corner c
                            ((d3 >= 0) & (d4 <= d3), (0.0, 1.0, 0.0)),  # corner b
                            ((d1 <= 0) & (d2 <= 0), (1.0, 0.0, 0.0))):  # corner a
        u_, v_, w_ = np.where(m, uu, u_), np.where(m, vv, v_), np.where(m, ww, w_)
    bary = np.clip(np.stack([u_, v_, w_], axis=1), 0.0, 1.0)
    total = bary.sum(axis=1, keepdims=True)
    bary = np.where(total > 0, bary / np.where(total > 0, total, 1.0), (1.0, 0.0, 0.0))
    q = bary[:, :1] * a + bary[:, 1:2] * b + bary[:, 2:] * c
    return q, bary


def closest_triangles(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                      k: int = 8, chunk: int = 8192, progress: bool | None = None,
                      method: str = "auto", device: str | None = None
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact closest point on a triangle mesh for each query point.

    ``method="warp"``: Warp's BVH (``sfpt_kernels.closest``, on the CPU, or on CUDA where Warp
    has no CPU backend): a float32 closest-point
    query bounds the distance, then every triangle whose box lies within that bound is tested in
    float64. ``method="numpy"``: :func:`closest_triangles_numpy` (cKDTree candidates, the
    reference). ``"auto"`` (default): Warp, or numpy where Warp cannot run. Both return the true
    minimum point-triangle distance (float64), not the nearest centroid; where several triangles
    are equally close they may pick different ones (same distance and closest point).

    Args:
        points: (P, 3) float query points.
        vertices: (M, 3), faces: (F, 3) the target mesh (F >= 1).
        k, chunk, progress: the numpy method's candidates, block size and progress bar.
        method: "auto", "warp" or "numpy".
        device: the Warp device of the warp method ("cpu", "cuda", "cuda:0", ...; None: Warp's
            CPU backend where it has one, else CUDA). A CUDA device gives the same distances (float64
            either way), and at ~5k points it is much faster than Warp's single-threaded CPU backend.
    Returns:
        tri (P,) int64 triangle index, bary (P, 3) barycentrics of the closest point,
        dist (P,) float64 distance.
    """
    if method not in ("auto", "warp", "numpy"):
        raise InputError(f"closest_triangles: method must be auto, warp or numpy, got {method!r}")
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(f) == 0:
        raise InputError("cannot map onto a mesh without faces")
    if method == "warp" or (method == "auto" and len(p)):
        device = _warp_device() if device is None else str(device)
        if device is not None:
            return _closest_triangles_warp(p, v, f, device)
        if method == "warp":
            raise InputError("closest_triangles: method='warp' but Warp has no usable device here")
    return closest_triangles_numpy(p, v, f, k=k, chunk=chunk, progress=progress)


def _warp_device() -> str | None:
    """Where Warp can run the closest-point kernel: "cpu" if its CPU backend is there, else a CUDA
    device (some installs ship only the CUDA backend), else None (then the numpy method runs)."""
    try:
        import warp as wp

        if wp.is_cpu_available():
            return "cpu"
        return "cuda:0" if wp.is_cuda_available() else None
    except Exception:  # noqa: BLE001 - no Warp at all
        return None


def _closest_triangles_warp(p: np.ndarray, v: np.ndarray, f: np.ndarray, device: str = "cpu"):
    """closest_triangles on Warp's BVH (float64 distances, see sfpt_kernels.closest) on ``device``."""
    import warp as wp

    from sfpt_kernels.closest import build_mesh, closest_faces, tolerances

    if f.min() < 0 or f.max() >= len(v):
        raise InputError(f"closest_triangles: face indices outside [0, {len(v)})")
    with wp.ScopedDevice(device):
        mesh, verts, faces = build_mesh(v, f, device=device)
        pts = wp.array(p, dtype=wp.vec3d, device=device)
        face = wp.empty(len(p), dtype=wp.int32, device=device)
        bary = wp.empty(len(p), dtype=wp.vec3d, device=device)
        dist = wp.empty(len(p), dtype=wp.float64, device=device)
        closest_faces(mesh, verts, faces, pts, *tolerances(v, p), face, bary, dist)
        return face.numpy().astype(np.int64), bary.numpy(), dist.numpy()


def closest_triangles_numpy(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                            k: int = 8, chunk: int = 8192, progress: bool | None = None
                            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact closest point on a triangle mesh, numpy + cKDTree (reference for the Warp method).

    1. Upper bound: the best of the ``k`` triangles with the nearest centroids (cKDTree).
    2. Certification: a triangle T can only be closer than that bound d if its centroid lies
       within d + r_T of the point (r_T = its centroid-to-corner radius). Triangles are binned
       by radius (factors of 2), one cKDTree per bin; each bin is searched with d + its largest
       radius, and every triangle found is tested exactly.

    Arguments and result as :func:`closest_triangles`.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(f) == 0:
        raise InputError("cannot map onto a mesh without faces")
    tris = v[f]  # (F, 3, 3)
    cen = tris.mean(axis=1)
    radius = np.linalg.norm(tris - cen[:, None], axis=2).max(axis=1)  # (F,)
    tree = cKDTree(cen)
    bins = _radius_bins(cen, radius)
    k = int(min(k, len(f)))
    tri = np.zeros(len(p), np.int64)
    bary = np.zeros((len(p), 3))
    dist = np.zeros(len(p))
    if progress is None:
        progress = len(p) > 4 * chunk
    for s in tqdm(range(0, len(p), chunk), desc="closest triangles", disable=not progress):
        ps = p[s:s + chunk]
        _, ci = tree.query(ps, k=k)
        t, b, d = _best_of(ps, tris, ci.reshape(len(ps), k))
        found = [[] for _ in range(len(ps))]
        for members, btree, rmax in bins:
            balls = btree.query_ball_point(ps, d + rmax * (1 + 1e-9) + 1e-12)
            for i, ball in enumerate(balls):
                if ball:
                    found[i].append(members[ball])
        cand = [np.concatenate(x) if x else np.zeros(0, np.int64) for x in found]
        _test_candidates(ps, tris, cand, t, b, d, cen, radius)
        tri[s:s + chunk], bary[s:s + chunk], dist[s:s + chunk] = t, b, d
    return tri, bary, dist


def _radius_bins(cen: np.ndarray, radius: np.ndarray):
    """[(triangle indices, cKDTree of their centroids, largest radius)] per factor-2 radius bin."""
    pos = radius[radius > 0]
    r0 = pos.min() if len(pos) else 1.0
    key = np.floor(np.log2(np.maximum(radius, r0) / r0)).astype(np.int64)
    out = []
    for kk in np.unique(key):
        members = np.nonzero(key == kk)[0]
        out.append((members, cKDTree(cen[members]), float(radius[members].max())))
    return out


def _test_candidates(ps, tris, cand: list[np.ndarray], t, b, d, cen, radius,
                     budget: int = 1_000_000) -> None:
    """Test each point against its candidate triangles; update t, b, d in place where closer.

    Points are processed in padded blocks (rows x width <= budget), sorted by list length.
    """
    lens = np.array([len(c) for c in cand])
    order = np.argsort(lens, kind="stable")
    order = order[lens[order] > 0]
    i = 0
    while i < len(order):
        width = int(lens[order[i]])
        j = i + 1
        while j < len(order) and (j - i + 1) * int(lens[order[j]]) <= max(budget, width):
            j += 1
        block = order[i:j]
        width = int(lens[block].max())
        pad = np.empty((len(block), width), dtype=np.int64)
        for r, g in enumerate(block):
            pad[r, : lens[g]] = cand[g]
            pad[r, lens[g]:] = cand[g][0]
        ti, bi, di = _best_of(ps[block], tris, pad, cen, radius, d[block])
        better = di < d[block]
        sel = block[better]
        t[sel], b[sel], d[sel] = ti[better], bi[better], di[better]
        i = j


def _best_of(ps: np.ndarray, tris: np.ndarray, cand: np.ndarray, cen=None, radius=None,
             bound=None):
    """Among candidate triangles ``cand`` (P, K) pick the closest for each point (P, 3).

    With ``cen``, ``radius`` and ``bound`` (P,), candidates whose lower bound
    |p - centroid| - radius is not below ``bound`` are skipped (distance inf).
    """
    P, K = cand.shape
    flat = cand.reshape(-1)
    pp = np.repeat(ps, K, axis=0)
    d = np.full(P * K, np.inf)
    bflat = np.zeros((P * K, 3))
    keep = np.ones(P * K, dtype=bool)
    if bound is not None:
        lb = np.linalg.norm(pp - cen[flat], axis=1) - radius[flat]
        keep = lb < np.repeat(bound, K)
    if keep.any():
        tt = tris[flat[keep]]
        q, bk = closest_point_on_triangles(pp[keep], tt[:, 0], tt[:, 1], tt[:, 2])
        d[keep] = np.linalg.norm(pp[keep] - q, axis=1)
        bflat[keep] = bk
    d = d.reshape(P, K)
    j = np.argmin(d, axis=1)
    rows = np.arange(P)
    return cand[rows, j], bflat.reshape(P, K, 3)[rows, j], d[rows, j]


# ----------------------------------------------------------------------------- frames
def triangle_frames(vertices, faces):
    """Orthonormal frame of each triangle: (F, 3, 3) rows (e1, e2, n).

    e1 = unit(b - a), n = unit((b - a) x (c - a)), e2 = n x e1. Works on numpy arrays and
    torch tensors (…, M, 3) with faces (F, 3) (leading batch dims kept). Degenerate triangles
    get a zero frame (offsets on them are dropped).
    """
    if isinstance(vertices, np.ndarray):
        t = vertices[..., faces, :]  # (…, F, 3, 3)
        e1 = t[..., 1, :] - t[..., 0, :]
        n = np.cross(e1, t[..., 2, :] - t[..., 0, :])
        e1 = _unit_np(e1)
        n = _unit_np(n)
        e2 = np.cross(n, e1)
        return np.stack([e1, e2, n], axis=-2)
    import torch

    fi = torch.as_tensor(np.asarray(faces), dtype=torch.long, device=vertices.device)
    t = vertices[..., fi, :]
    e1 = t[..., 1, :] - t[..., 0, :]
    n = torch.linalg.cross(e1, t[..., 2, :] - t[..., 0, :])
    e1 = _unit_torch(e1)
    n = _unit_torch(n)
    e2 = torch.linalg.cross(n, e1)
    return torch.stack([e1, e2, n], dim=-2)


def _unit_np(x):
    ln = np.linalg.norm(x, axis=-1, keepdims=True)
    return np.divide(x, ln, out=np.zeros_like(x), where=ln > 1e-30)


def _unit_torch(x):
    import torch

    ln = torch.linalg.vector_norm(x, dim=-1, keepdim=True)
    return torch.where(ln > 1e-30, x / ln.clamp_min(1e-30), torch.zeros_like(x))


# ----------------------------------------------------------------------------- map back
@dataclass
class MapBack:
    """Full-resolution points (N) expressed on a low-resolution mesh (M vertices, F faces).

    Attributes:
        corners: (N, 3) int64 low-resolution vertex indices carrying each point's barycentrics.
        bary: (N, 3) float64 barycentric weights (non-negative, rows sum to 1).
        tri: (N,) int64 low-resolution triangle of each point, or -1 for a direct vertex copy
            (no frame offset; used when there was no decimation).
        offset: (N, 3) float64 point - closest point, in the triangle frame (e1, e2, n).
        faces: (F, 3) int64 the low-resolution faces (to rebuild the frames).
    """

    corners: np.ndarray
    bary: np.ndarray
    tri: np.ndarray
    offset: np.ndarray
    faces: np.ndarray

    @property
    def n_points(self) -> int:
        return int(len(self.bary))

    def apply(self, values):
        """Interpolate low-resolution values (…, M, D) -> (…, N, D) with the barycentrics.

        For weights, labels probabilities, scalar fields... (no offset). numpy or torch
        (device and dtype of ``values`` kept; leading batch dimensions allowed).
        """
        if isinstance(values, np.ndarray) or not hasattr(values, "device"):
            x = np.asarray(values)
            return np.einsum("...nkd,nk->...nd", x[..., self.corners, :], self.bary)
        import torch

        idx = torch.as_tensor(self.corners, dtype=torch.long, device=values.device)
        w = torch.as_tensor(self.bary, dtype=values.dtype, device=values.device)
        return torch.einsum("...nkd,nk->...nd", values[..., idx, :], w)

    def apply_positions(self, low_vertices):
        """Rebuild full-resolution positions (…, N, 3) from low-resolution ones (…, M, 3).

        Closest point (barycentrics) + the stored offset in the moved triangle's frame:
        exact for rigid motions of the low-resolution mesh, points off its surface included.
        numpy or torch (differentiable), leading batch dimensions allowed.
        """
        base = self.apply(low_vertices)
        has = self.tri >= 0
        if not has.any():
            return base
        tri = np.where(has, self.tri, 0)
        frames = triangle_frames(low_vertices, self.faces)  # (…, F, 3, 3)
        if isinstance(base, np.ndarray):
            off = np.where(has[:, None], self.offset, 0.0)
            return base + np.einsum("...nij,ni->...nj", frames[..., tri, :, :], off)
        import torch

        ti = torch.as_tensor(tri, dtype=torch.long, device=base.device)
        off = torch.as_tensor(np.where(has[:, None], self.offset, 0.0), dtype=base.dtype,
                              device=base.device)
        return base + torch.einsum("...nij,ni->...nj", frames[..., ti, :, :], off)

    def compose(self, mapping: np.ndarray) -> "MapBack":
        """The map for points ``mapping`` (N',) indexing this map's points (e.g. a weld map)."""
        m = np.asarray(mapping, dtype=np.int64)
        return MapBack(self.corners[m], self.bary[m], self.tri[m], self.offset[m], self.faces)


def build_map_back(points: np.ndarray, low_vertices: np.ndarray, low_faces: np.ndarray,
                   k: int = 8, method: str = "auto", device: str | None = None) -> MapBack:
    """Tie full-resolution points (N, 3) to a low-resolution mesh (exact closest triangle).

    Points and low-resolution mesh in the same frame and units (e.g. both normalised).
    Degenerate low-resolution triangles are not used as targets (their frame is undefined).
    ``method``, ``device``: of :func:`closest_triangles`.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    lv = np.asarray(low_vertices, dtype=np.float64)
    lf = np.asarray(low_faces, dtype=np.int64).reshape(-1, 3)
    frames = triangle_frames(lv, lf)
    good = np.nonzero(np.abs(frames[:, 2]).sum(axis=1) > 0)[0]
    if len(good) == 0:
        raise InputError("the low-resolution mesh has no non-degenerate triangle to map onto")
    t_local, bary, _ = closest_triangles(p, lv, lf[good], k=k, method=method, device=device)
    tri = good[t_local]
    corners = lf[tri]
    q = np.einsum("nk,nkd->nd", bary, lv[corners])
    offset = np.einsum("nij,nj->ni", frames[tri], p - q)  # frame rows: local coords
    return MapBack(corners, bary, tri, offset, lf.copy())


def identity_map_back(mapping: np.ndarray, low_faces: np.ndarray) -> MapBack:
    """A map that copies low-resolution vertex ``mapping[i]`` to point i (no decimation case)."""
    m = np.asarray(mapping, dtype=np.int64)
    n = len(m)
    bary = np.zeros((n, 3))
    bary[:, 0] = 1.0
    return MapBack(np.repeat(m[:, None], 3, axis=1), bary, np.full(n, -1, np.int64),
                   np.zeros((n, 3)), np.asarray(low_faces, np.int64).reshape(-1, 3).copy())
