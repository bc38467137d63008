"""Exact closest triangle of a mesh for many query points (float64 distances, Warp's BVH).

For each query point p the kernel returns the triangle whose closest point to p is nearest, the
distance computed in float64 exactly as ``sfpt_warp.mesh.decimate.closest_point_on_triangles``
does (Ericson, Real-Time Collision Detection 5.1.5, degenerate triangles included):

1. upper bound: ``wp.mesh_query_point_no_sign`` on the float32 ``wp.Mesh`` finds a near-closest
   triangle (float32 arithmetic; Warp skips sliver triangles there); its float64 distance d is
   an upper bound of the true minimum;
2. certification: every triangle whose float32 bounding box meets the box p ± (d + pad) is
   tested in float64 and the smallest distance kept (``pad`` covers the float32 rounding of
   the mesh's points, so no triangle that could be closer is missed, slivers included).

Ties (several triangles at the same distance within ``tie``, e.g. a closest point on an edge
shared with a sliver) go to the better-shaped triangle (``_quality``), so a point is not tied to
a sliver whose frame is ill-defined; the triangle may differ from another implementation's, the
distance does not (beyond ``tie``).

Arrays (P query points, M vertices, F triangles):

    mesh     wp.Mesh over the float32 copies of the vertices (``build_mesh``)
    verts    (M,)   vec3d   the vertices in float64 (the same points as the mesh's)
    faces    (F, 3) int32   triangle corner indices
    points   (P,)   vec3d   query points
    pad      float64        margin added to each box query (>= the float32 rounding of |coords|)
    tie      float64        distances within ``tie`` are equal: the better-shaped triangle wins
    face     (P,)   int32   out: closest triangle
    bary     (P,)   vec3d   out: barycentrics (u, v, w) of the closest point u a + v b + w c
    dist     (P,)   float64 out: its distance to the point

Launched on the mesh's device (CPU or CUDA); one thread per point. No backward.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from ._common import launch

wp.set_module_options({"enable_backward": False})


@wp.func
def _ratio(num: wp.float64, den: wp.float64):
    """num / den, or 0 where |den| <= 1e-300 (as the numpy reference)."""
    if wp.abs(den) > wp.float64(1.0e-300):
        return num / den
    return wp.float64(0.0)


@wp.func
def closest_bary_f64(p: wp.vec3d, a: wp.vec3d, b: wp.vec3d, c: wp.vec3d):
    """Barycentrics (u, v, w) of the closest point u a + v b + w c of triangle (a, b, c) to p,
    float64; same region logic as the numpy
    ``closest_point_on_triangles`` (interior, then edges bc, ac, ab, then corners c, b, a, the last
    test winning), barycentrics clipped to [0, 1] and renormalised."""
    zero = wp.float64(0.0)
    one = wp.float64(1.0)
    ab = b - a
    ac = c - a
    ap = p - a
    bp = p - b
    cp = p - c
    d1 = wp.dot(ab, ap)
    d2 = wp.dot(ac, ap)
    d3 = wp.dot(ab, bp)
    d4 = wp.dot(ac, bp)
    d5 = wp.dot(ab, cp)
    d6 = wp.dot(ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    den = va + vb + vc
    v = _ratio(vb, den)
    w = _ratio(vc, den)
    u = one - v - w
    if va <= zero and d4 - d3 >= zero and d5 - d6 >= zero:  # edge bc
        t = _ratio(d4 - d3, (d4 - d3) + (d5 - d6))
        u = zero
        v = one - t
        w = t
    if vb <= zero and d2 >= zero and d6 <= zero:  # edge ac
        t = _ratio(d2, d2 - d6)
        u = one - t
        v = zero
        w = t
    if vc <= zero and d1 >= zero and d3 <= zero:  # edge ab
        t = _ratio(d1, d1 - d3)
        u = one - t
        v = t
        w = zero
    if d6 >= zero and d5 <= d6:  # corner c
        u = zero
        v = zero
        w = one
    if d3 >= zero and d4 <= d3:  # corner b
        u = zero
        v = one
        w = zero
    if d1 <= zero and d2 <= zero:  # corner a
        u = one
        v = zero
        w = zero
    u = wp.clamp(u, zero, one)
    v = wp.clamp(v, zero, one)
    w = wp.clamp(w, zero, one)
    total = u + v + w
    if total > zero:
        u = u / total
        v = v / total
        w = w / total
    else:
        u = one
        v = zero
        w = zero
    return wp.vec3d(u, v, w)


@wp.func
def _point(bary: wp.vec3d, a: wp.vec3d, b: wp.vec3d, c: wp.vec3d):
    return bary[0] * a + bary[1] * b + bary[2] * c


@wp.func
def _closest_on_face(p: wp.vec3d, verts: wp.array(dtype=wp.vec3d), faces: wp.array2d(dtype=wp.int32), f: int):
    """Closest point of triangle ``f`` to p (float64)."""
    a = verts[faces[f, 0]]
    b = verts[faces[f, 1]]
    c = verts[faces[f, 2]]
    return _point(closest_bary_f64(p, a, b, c), a, b, c)


@wp.func
def _quality(verts: wp.array(dtype=wp.vec3d), faces: wp.array2d(dtype=wp.int32), f: int):
    """Shape quality |(b - a) x (c - a)| / (|ab|² + |ac|² + |bc|²): 0 for a degenerate triangle,
    ~1e-6 and below for Warp's slivers, 0.29 for an equilateral one."""
    a = verts[faces[f, 0]]
    e0 = verts[faces[f, 1]] - a
    e1 = verts[faces[f, 2]] - a
    e2 = e1 - e0
    den = wp.dot(e0, e0) + wp.dot(e1, e1) + wp.dot(e2, e2)
    if den > wp.float64(0.0):
        return wp.length(wp.cross(e0, e1)) / den
    return wp.float64(0.0)


@wp.kernel
def closest_face_kernel(
    mesh: wp.uint64,
    verts: wp.array(dtype=wp.vec3d),
    faces: wp.array2d(dtype=wp.int32),
    points: wp.array(dtype=wp.vec3d),
    pad: wp.float64,
    tie: wp.float64,
    face: wp.array(dtype=wp.int32),
    bary: wp.array(dtype=wp.vec3d),
    dist: wp.array(dtype=wp.float64),
):
    i = wp.tid()
    p = points[i]
    pf = wp.vec3f(wp.float32(p[0]), wp.float32(p[1]), wp.float32(p[2]))
    # upper bound: triangle 0, then Warp's float32 closest-point search within it
    best = int(0)
    best_d = wp.length(p - _closest_on_face(p, verts, faces, 0))
    hit = wp.mesh_query_point_no_sign(mesh, pf, wp.float32(best_d + pad) * wp.float32(1.0001))
    if hit.result:
        d = wp.length(p - _closest_on_face(p, verts, faces, hit.face))
        if d < best_d:
            best_d = d
            best = hit.face
    best_quality = _quality(verts, faces, best)
    # every triangle that could be closer has its bounding box within the bound: test them all;
    # within ``tie`` of the best distance the better-shaped triangle wins (slivers lose ties)
    r = wp.float32(best_d + pad + tie)
    query = wp.mesh_query_aabb(mesh, pf - wp.vec3f(r, r, r), pf + wp.vec3f(r, r, r))
    f = int(0)
    while wp.mesh_query_aabb_next(query, f):
        d = wp.length(p - _closest_on_face(p, verts, faces, f))
        if d <= best_d + tie:
            quality = _quality(verts, faces, f)
            if d < best_d - tie or quality > best_quality:
                best_d = d
                best = f
                best_quality = quality
    a = verts[faces[best, 0]]
    b = verts[faces[best, 1]]
    c = verts[faces[best, 2]]
    w = closest_bary_f64(p, a, b, c)
    face[i] = best
    dist[i] = wp.length(p - _point(w, a, b, c))
    bary[i] = w


def tolerances(vertices: np.ndarray, points: np.ndarray) -> tuple[float, float]:
    """(pad, tie) for a mesh and query points, from their coordinate scale s = max |coordinate|.

    pad = 8 float32 epsilons x s: covers the float32 rounding of the boxes and the query point;
    tie = 1e-12 x s: distances closer than this count as equal (the better-shaped triangle wins).
    """
    scale = max(float(np.abs(vertices).max(initial=0.0)), float(np.abs(points).max(initial=0.0)))
    scale = max(scale, 1e-30)
    return 8.0 * float(np.finfo(np.float32).eps) * scale, 1e-12 * scale


def build_mesh(vertices: np.ndarray, faces: np.ndarray, device="cpu") -> tuple[wp.Mesh, wp.array, wp.array]:
    """(wp.Mesh over float32 points, (M,) vec3d vertices, (F, 3) int32 faces) on ``device``.

    Args:
        vertices: (M, 3) float positions; faces: (F, 3) int triangles, F >= 1, indices in [0, M).
    The mesh keeps its float32 points and indices alive itself.
    """
    v64 = np.ascontiguousarray(vertices, dtype=np.float64).reshape(-1, 3)
    f32 = np.ascontiguousarray(faces, dtype=np.int32).reshape(-1, 3)
    points = wp.array(v64.astype(np.float32), dtype=wp.vec3f, device=device)
    indices = wp.array(f32.reshape(-1), dtype=wp.int32, device=device)
    mesh = wp.Mesh(points=points, indices=indices)
    return mesh, wp.array(v64, dtype=wp.vec3d, device=device), wp.array(f32, dtype=wp.int32, device=device)


def closest_faces(mesh: wp.Mesh, verts: wp.array, faces: wp.array, points: wp.array, pad: float,
                  tie: float, face: wp.array, bary: wp.array, dist: wp.array, device=None) -> None:
    """Launch ``closest_face_kernel`` over P points (P,) vec3d.

    Fills face (P,) int32, bary (P,) vec3d (barycentrics of the closest point on ``face``:
    non-negative, summing to 1) and dist (P,) float64. ``mesh``, ``verts``, ``faces`` from
    :func:`build_mesh`; ``pad``, ``tie`` from :func:`tolerances`. Runs on ``device`` (default:
    the points' device; every array and the mesh must live there).
    """
    n = points.shape[0]
    for name, arr in (("face", face), ("bary", bary), ("dist", dist)):
        if arr.shape != (n,):
            raise ValueError(f"{name} must have shape ({n},), got {arr.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.shape[0] < 1:
        raise ValueError(f"faces must be (F >= 1, 3), got {faces.shape}")
    launch(closest_face_kernel, n, [mesh.id, verts, faces, points, wp.float64(pad), wp.float64(tie)],
           [face, bary, dist], device=device or points.device)
