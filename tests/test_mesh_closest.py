"""Exact closest triangle with Warp's BVH (sfpt_kernels.closest, decimate.closest_triangles) against
the numpy reference and brute force: random soups with slivers and degenerate triangles, points on
and off the surface, large coordinates, the bundled body decimated, and the map back built on it."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
import warp as wp

from sfpt_kernels.closest import build_mesh, closest_faces, tolerances
from sfpt_warp.errors import InputError
from sfpt_warp.mesh.decimate import (build_map_back, closest_point_on_triangles, closest_triangles,
                                     closest_triangles_numpy, decimate)


def _brute_force(p, v, f):
    """(P,) true minimum distance over every triangle (numpy reference formula, float64)."""
    P, F = len(p), len(f)
    t = v[f]
    q, _ = closest_point_on_triangles(np.repeat(p, F, 0), *(np.tile(t[:, i], (P, 1)) for i in range(3)))
    return np.linalg.norm(np.repeat(p, F, 0) - q, axis=1).reshape(P, F).min(1)


def _check(p, v, f, tri, bary, dist, expect_dist):
    """The result is self-consistent and its distance the expected minimum (within ``tie``)."""
    _, tie = tolerances(v, p)
    assert tri.dtype == np.int64 and tri.min() >= 0 and tri.max() < len(f)
    assert np.all(bary >= 0) and np.allclose(bary.sum(1), 1.0, atol=1e-12)
    q = np.einsum("nk,nkd->nd", bary, v[f[tri]])
    np.testing.assert_allclose(np.linalg.norm(p - q, axis=1), dist, rtol=0, atol=1e-12 * (1 + np.abs(v).max()))
    np.testing.assert_allclose(dist, expect_dist, rtol=0, atol=2 * tie + 1e-15)


def _soup(rng, n_tris=60, scale=1.0, offset=0.0):
    """A random triangle soup sharing vertices, with a sliver, a degenerate (collinear) and a
    zero-area (repeated corner) triangle."""
    v = rng.normal(size=(40, 3)) * scale + offset
    f = rng.integers(0, 40, size=(n_tris, 3))
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    a, b = v[0], v[1]
    extra = np.stack([a + 1e-9 * scale * rng.normal(size=3) + 0.5 * (b - a),  # sliver on edge 0-1
                      a + 0.25 * (b - a)])  # collinear: degenerate
    v = np.concatenate([v, extra])
    f = np.concatenate([f, [[0, 1, 40], [0, 41, 1], [2, 2, 3]]])
    return v, f


@pytest.mark.parametrize("scale,offset", [(1.0, 0.0), (1000.0, 5000.0), (1e-3, 0.0)])
def test_warp_matches_brute_force_and_reference_on_random_soups(scale, offset):
    rng = np.random.default_rng(int(scale * 7) + 1)
    v, f = _soup(rng, scale=scale, offset=offset)
    t = v[f[rng.integers(0, len(f), 300)]]
    w = rng.dirichlet(np.ones(3), 300)
    on = np.einsum("nk,nkd->nd", w, t)  # on the surface
    off = on + rng.normal(size=on.shape) * 0.3 * scale  # near it
    far = rng.normal(size=(100, 3)) * 4 * scale + offset  # away from it
    corners = v[:40] + 1e-7 * scale * rng.normal(size=(40, 3))  # ties at shared vertices
    p = np.concatenate([on, off, far, corners])
    truth = _brute_force(p, v, f)
    got = closest_triangles(p, v, f, method="warp")
    _check(p, v, f, *got, truth)
    ref = closest_triangles_numpy(p, v, f)
    _check(p, v, f, *ref, truth)


def test_sliver_on_a_shared_edge_loses_the_tie():
    # a well-shaped triangle (0, 1, 2) and a sliver (0, 3, 1) along its edge 0-1
    v = np.array([[0, 0, 0], [1, 0, 0], [0.5, 1, 0], [0.5, -1e-9, 0]], float)
    f = np.array([[0, 3, 1], [0, 1, 2]])
    p = np.array([[0.3, 0.0, 0.2], [0.7, 0.0, -0.1]])  # closest points on the shared edge
    tri, bary, dist = closest_triangles(p, v, f, method="warp")
    assert tri.tolist() == [1, 1]
    np.testing.assert_allclose(dist, [0.2, 0.1], atol=1e-12)
    np.testing.assert_allclose(np.einsum("nk,nkd->nd", bary, v[f[tri]]), [[0.3, 0, 0], [0.7, 0, 0]], atol=1e-12)


def test_bundled_body_decimated_warp_equals_reference_and_map_back_is_exact():
    from sfpt_warp.demo import ASSETS_DIR

    body = trimesh.load(ASSETS_DIR / "target_heavy.ply", process=False).subdivide()
    v, f = np.asarray(body.vertices, float), np.asarray(body.faces)
    lv, lf = decimate(v, f, 2000)
    rng = np.random.default_rng(3)
    p = np.concatenate([v, v[:500] + rng.normal(size=(500, 3)) * 0.02])  # full mesh + off-surface
    tri, bary, dist = closest_triangles(p, lv, lf, method="warp")
    rtri, rbary, rdist = closest_triangles_numpy(p, lv, lf)
    _check(p, lv, lf, tri, bary, dist, rdist)
    # the same closest points (ties between triangles meeting there give the same point)
    q = np.einsum("nk,nkd->nd", bary, lv[lf[tri]])
    rq = np.einsum("nk,nkd->nd", rbary, lv[lf[rtri]])
    np.testing.assert_allclose(q, rq, rtol=0, atol=1e-10)
    assert np.mean(tri == rtri) > 0.3  # mostly the same triangles (ties aside)
    # the map back (Warp by default) rebuilds the full mesh exactly, and after a rigid motion
    mb = build_map_back(v, lv, lf)
    np.testing.assert_allclose(mb.apply_positions(lv), v, rtol=0, atol=1e-12)
    R = trimesh.transformations.rotation_matrix(0.7, [0.2, 1.0, -0.3])[:3, :3]
    np.testing.assert_allclose(mb.apply_positions(lv @ R.T + 2.0), v @ R.T + 2.0, rtol=0, atol=1e-11)


def test_kernel_on_each_device(device):
    rng = np.random.default_rng(5)
    v, f = _soup(rng)
    p = rng.normal(size=(200, 3))
    truth = _brute_force(p, v, f)
    with wp.ScopedDevice(device):
        mesh, verts, faces = build_mesh(v, f, device=device)
        face = wp.empty(len(p), dtype=wp.int32)
        bary = wp.empty(len(p), dtype=wp.vec3d)
        dist = wp.empty(len(p), dtype=wp.float64)
        closest_faces(mesh, verts, faces, wp.array(p, dtype=wp.vec3d), *tolerances(v, p), face, bary, dist)
        _check(p, v, f, face.numpy().astype(np.int64), bary.numpy(), dist.numpy(), truth)
        with pytest.raises(ValueError, match="dist must have shape"):
            closest_faces(mesh, verts, faces, wp.array(p, dtype=wp.vec3d), 0.0, 0.0, face, bary,
                          wp.empty(3, dtype=wp.float64))


def test_map_back_and_preparation_on_each_device(device):
    """The map back built by the Warp query on ``device`` (the pose-transfer pipeline's CUDA device)
    ties every vertex to a closest point as far as the numpy reference's, and rebuilds the mesh; a
    preparation with that device gives the same network mesh and the same maps' results."""
    from sfpt_warp.demo import ASSETS_DIR
    from sfpt_warp.mesh.prepare import prepare_for_network

    body = trimesh.load(ASSETS_DIR / "target_heavy.ply", process=False).subdivide()
    v, f = np.asarray(body.vertices, float), np.asarray(body.faces)
    lv, lf = decimate(v, f, 2000)
    mb = build_map_back(v, lv, lf, device=device)
    _, _, rdist = closest_triangles_numpy(v, lv, lf)
    q = np.einsum("nk,nkd->nd", mb.bary, lv[mb.corners])
    _, tie = tolerances(lv, v)
    np.testing.assert_allclose(np.linalg.norm(v - q, axis=1), rdist, rtol=0, atol=2 * tie + 1e-15)
    np.testing.assert_allclose(mb.apply_positions(lv), v, rtol=0, atol=1e-12)
    ref = prepare_for_network((v, f), max_faces=2000)
    got = prepare_for_network((v, f), max_faces=2000, device=device)
    np.testing.assert_array_equal(got.vertices, ref.vertices)
    np.testing.assert_array_equal(got.faces, ref.faces)
    moved = ref.vertices * 1.1 + 0.05
    np.testing.assert_allclose(got.to_file(moved), ref.to_file(moved), rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.to_network(v), ref.to_network(v), rtol=0, atol=1e-6)


def test_bad_arguments():
    v = np.eye(3)
    with pytest.raises(InputError, match="method"):
        closest_triangles(np.zeros((1, 3)), v, [[0, 1, 2]], method="bvh")
    with pytest.raises(InputError, match="without faces"):
        closest_triangles(np.zeros((1, 3)), v, np.zeros((0, 3), int))
    with pytest.raises(InputError, match="outside"):
        closest_triangles(np.zeros((1, 3)), v, [[0, 1, 3]], method="warp")
    tri, bary, dist = closest_triangles(np.zeros((0, 3)), v, [[0, 1, 2]])
    assert tri.shape == (0,) and bary.shape == (0, 3) and dist.shape == (0,)
