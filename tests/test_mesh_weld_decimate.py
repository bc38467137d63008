"""Weld, normalise, decimate, exact map back (closest point, rigid motions), topology, prepare."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from sfpt_warp.errors import InputError
from sfpt_warp.mesh import (build_map_back, closest_triangles, decimate, normalization, one_ring,
                            prepare_for_network, unique_edges, unweld, vertex_normals, weld)
from sfpt_warp.mesh.decimate import closest_point_on_triangles
from sfpt_warp.mesh.io import Mesh, axis_rotation


def _sphere(subdiv=3):
    s = trimesh.creation.icosphere(subdivisions=subdiv)
    return np.asarray(s.vertices, float) * [0.6, 1.0, 0.4], np.asarray(s.faces, np.int64)


def _split_seams(v, f, rng):
    """Game-asset style: every face gets its own copy of each corner (a triangle soup),
    shuffled, with a 1e-9 jitter on some copies."""
    soup = v[f].reshape(-1, 3)
    order = rng.permutation(len(soup))
    inv = np.argsort(order)
    sv = soup[order] + (rng.random((len(soup), 1)) < 0.3) * 1e-9
    sf = inv.reshape(-1, 3)
    return sv, sf


def _rot(axis, angle):
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.asarray(axis, float) / np.linalg.norm(axis) * angle).as_matrix()


# ----------------------------------------------------------------------------- weld
def test_weld_merges_seams_and_maps_back():
    rng = np.random.default_rng(0)
    v, f = _sphere(2)
    sv, sf = _split_seams(v, f, rng)
    wv, wf, mp = weld(sv, sf)
    assert len(wv) == len(v)  # every split copy merged, nothing else
    np.testing.assert_allclose(wv[mp], sv, atol=1e-8)  # results map back 1:1
    # the welded mesh is the original up to a vertex permutation
    assert len(unique_edges(wf)) == len(unique_edges(f))
    # representative = first file vertex of each group, numbered by first appearance
    first = np.array([np.nonzero(mp == k)[0][0] for k in range(len(wv))])
    assert (np.diff(first) > 0).all()
    np.testing.assert_array_equal(wv, sv[first])
    # values computed on the welded mesh come back onto the file's vertices
    vals = rng.normal(size=(len(wv), 4))
    np.testing.assert_array_equal(unweld(vals, mp), vals[mp])
    import torch

    np.testing.assert_array_equal(unweld(torch.as_tensor(vals), mp).numpy(), vals[mp])


def test_weld_identity_and_tolerance():
    v, f = _sphere(1)
    wv, wf, mp = weld(v, f)
    np.testing.assert_array_equal(wv, v)
    np.testing.assert_array_equal(wf, f)
    np.testing.assert_array_equal(mp, np.arange(len(v)))
    # two points 1e-3 x diag apart: merged at tol=1e-2, kept at the default
    pts = np.array([[0, 0, 0], [1, 1, 1], [1e-3 * np.sqrt(3), 0, 0.0]])
    tri = np.array([[0, 1, 2]])
    assert len(weld(pts, tri)[0]) == 3
    w2, f2, m2 = weld(pts, tri, tol=1e-2)
    assert len(w2) == 2 and m2.tolist() == [0, 1, 0] and f2.tolist() == [[0, 1, 0]]
    # exact duplicates only
    dup = np.array([[0, 0, 0], [1, 0, 0], [0, 0, 0], [0, 1, 0]], float)
    assert weld(dup, [[0, 1, 3], [2, 3, 1]], tol=0)[2].tolist() == [0, 1, 0, 2]
    with pytest.raises(InputError, match="NaN"):
        weld(np.array([[0, 0, np.nan]] * 3), tri)


# ----------------------------------------------------------------------------- normalise
def test_normalization_and_posed_frames():
    import torch

    rng = np.random.default_rng(1)
    rest = rng.normal(size=(50, 3)) * [1, 3, 2] + [10, -4, 2]
    norm = normalization(rest)
    c, s = norm  # unpacks as (centre, scale)
    lo, hi = rest.min(0), rest.max(0)
    np.testing.assert_allclose(c, (lo + hi) / 2)
    assert s == pytest.approx(hi[1] - lo[1])
    n = norm.apply(rest)
    np.testing.assert_allclose(n.min(0) + n.max(0), 0, atol=1e-12)
    assert np.ptp(n[:, 1]) == pytest.approx(1.0)
    posed = rest @ _rot([0, 1, 0], 0.3).T
    np.testing.assert_allclose(norm.invert(norm.apply(posed)), posed, atol=1e-12)
    t = torch.as_tensor(posed, dtype=torch.float32)
    np.testing.assert_allclose(norm.apply(t).numpy(), (posed - c) / s, atol=1e-5)
    assert norm.apply(t).dtype == torch.float32
    with pytest.raises(InputError, match="zero height"):
        normalization(np.array([[0, 0, 0], [1, 0, 1.0]]))


# ----------------------------------------------------------------------------- closest point
def test_closest_point_on_triangle_regions_against_dense_sampling():
    rng = np.random.default_rng(2)
    n = 400
    a, b, c = rng.normal(size=(3, n, 3))
    c[:20] = a[:20] + 2 * (b[:20] - a[:20])  # degenerate (collinear) triangles
    p = rng.normal(size=(n, 3)) * 2
    q, bary = closest_point_on_triangles(p, a, b, c)
    assert (bary >= 0).all()
    np.testing.assert_allclose(bary.sum(1), 1)
    np.testing.assert_allclose(q, bary[:, :1] * a + bary[:, 1:2] * b + bary[:, 2:] * c, atol=1e-12)
    # reference: dense barycentric sampling; the exact answer is never farther
    g = np.linspace(0, 1, 81)
    u, w = np.meshgrid(g, g)
    keep = u + w <= 1
    u, w = u[keep], w[keep]
    samples = ((1 - u - w)[None, :, None] * a[:, None] + u[None, :, None] * b[:, None]
               + w[None, :, None] * c[:, None])
    d_ref = np.linalg.norm(samples - p[:, None], axis=2).min(1)
    d = np.linalg.norm(q - p, axis=1)
    assert (d <= d_ref + 1e-12).all()
    assert np.abs(d - d_ref).max() < 0.02  # sampling resolution
    # q is a true minimiser: perturbing it within the triangle never gets closer
    for eps_u, eps_w in ((1e-4, 0), (0, 1e-4), (-1e-4, 1e-4)):
        bb = np.clip(bary + [[-eps_u - eps_w, eps_u, eps_w]], 0, None)
        bb /= bb.sum(1, keepdims=True)
        qq = bb[:, :1] * a + bb[:, 1:2] * b + bb[:, 2:] * c
        assert (np.linalg.norm(qq - p, axis=1) >= d - 1e-12).all()


def test_closest_triangles_is_exact_not_nearest_centroid():
    # one huge triangle whose centroid is far, many small ones whose centroids are nearer
    big = np.array([[-50, 0, -50], [50, 0, -50], [0, 0, 100.0]])
    small = np.array([[[x, 3, 10], [x + 0.1, 3, 10], [x, 3.1, 10]] for x in np.linspace(-2, 2, 30)])
    v = np.concatenate([big, small.reshape(-1, 3)])
    f = np.arange(len(v)).reshape(-1, 3)
    p = np.array([[0, 0.5, 10.0]])  # 0.5 above the big one, 2.5 from the small ones
    tri, bary, d = closest_triangles(p, v, f, k=4)
    assert tri[0] == 0 and d[0] == pytest.approx(0.5)
    # random clouds against brute force
    rng = np.random.default_rng(3)
    sv, sf = _sphere(2)
    pts = rng.normal(size=(300, 3)) * 0.8
    tri, bary, d = closest_triangles(pts, sv, sf, k=2)
    q, _ = closest_point_on_triangles(np.repeat(pts, len(sf), 0), *np.tile(sv[sf], (300, 1, 1))
                                      .transpose(1, 0, 2))
    d_ref = np.linalg.norm(q - np.repeat(pts, len(sf), 0), axis=1).reshape(300, -1).min(1)
    np.testing.assert_allclose(d, d_ref, atol=1e-12)


# ----------------------------------------------------------------------------- decimate
def test_decimate_budget_and_fallback():
    v, f = _sphere(4)  # 5120 faces
    lv, lf = decimate(v, f, max_faces=500)
    assert 250 <= len(lf) <= 500
    assert lf.max() < len(lv) and len(np.unique(lf)) == len(lv)  # no unreferenced vertex
    # the decimated surface stays close (sphere-like, relative to height 2)
    _, _, d = closest_triangles(v, lv, lf)
    assert d.max() < 0.05
    # small meshes: unchanged copies
    sv, sf = _sphere(1)
    lv2, lf2 = decimate(sv, sf, max_faces=5000)
    np.testing.assert_array_equal(lv2, sv)
    np.testing.assert_array_equal(lf2, sf)
    with pytest.raises(InputError):
        decimate(sv, sf, max_faces=0)


def test_decimate_huge_mesh_in_stages(monkeypatch):
    """Far above the budget: ÷3 passes first, then the final pass; every pass starts from the
    previous one's output (not the full mesh again), and the budget is reached."""
    import fast_simplification

    real, calls = fast_simplification.simplify, []

    def counted(v, f, target_count):
        calls.append((len(f), target_count))
        return real(v, f, target_count=target_count)

    monkeypatch.setattr(fast_simplification, "simplify", counted)
    v, f = _sphere(5)  # 20,480 faces: > 32 × a 100-face budget
    lv, lf = decimate(v, f, max_faces=100)
    assert 50 <= len(lf) <= 100 and len(np.unique(lf)) == len(lv)
    assert calls[0] == (20480, 20480 // 3) and len(calls) >= 3
    assert all(n_next < n for (n, _), (n_next, _) in zip(calls, calls[1:]))  # each pass on the last output
    assert calls[-1][1] <= 100 and all(t >= 3200 for _, t in calls[:-1] if _ > 3200)
    _, _, d = closest_triangles(v, lv, lf)
    assert d.max() < 0.15  # still the sphere (height 2)


def test_decimate_continues_a_stalled_pass(monkeypatch):
    """A pass that stops far above its target (as fast_simplification does on some huge meshes)
    is continued from its output until the budget is met, instead of being re-run from the start."""
    import fast_simplification

    real, starts = fast_simplification.simplify, []

    def stalling(v, f, target_count):  # never more than ÷2 in one pass
        starts.append(len(f))
        return real(v, f, target_count=max(target_count, len(f) // 2))

    monkeypatch.setattr(fast_simplification, "simplify", stalling)
    v, f = _sphere(4)  # 5,120 faces, under 32 × 500: no pre-staging
    lv, lf = decimate(v, f, max_faces=500)
    assert len(lf) <= 500
    assert starts[:3] == [5120, 2560, 1280] and len(starts) <= 8


def _offset_cloud(v, f, rng, n=600):
    """Points on and off the surface: vertices, interior points pushed along the normal and
    in random directions (some far off)."""
    nrm = vertex_normals(v, f).astype(np.float64)
    on = v + 0.05 * rng.normal(size=(len(v), 1)) * nrm
    tri = rng.integers(0, len(f), n)
    w = rng.dirichlet(np.ones(3), n)
    inner = np.einsum("nk,nkd->nd", w, v[f[tri]]) + 0.1 * rng.normal(size=(n, 3))
    return np.concatenate([on, inner, [[0, 3.0, 0], [2, -1, 1]]])


@pytest.mark.parametrize("seed", [0, 1])
def test_map_back_reproduces_rest_and_rigid_motions_exactly(seed):
    rng = np.random.default_rng(seed)
    v, f = _sphere(3)
    lv, lf = decimate(v, f, max_faces=300)
    pts = _offset_cloud(v, f, rng)
    mb = build_map_back(pts, lv, lf)
    np.testing.assert_allclose(mb.apply_positions(lv), pts, atol=1e-12)
    r = _rot(rng.normal(size=3), rng.uniform(0.5, 3))
    t = rng.normal(size=3) * 5
    moved = mb.apply_positions(lv @ r.T + t)
    np.testing.assert_allclose(moved, pts @ r.T + t, atol=1e-11)
    # plain barycentric interpolation is exact only for points on the surface
    assert np.abs(mb.apply(lv) - pts).max() > 1e-3
    # interpolated values: affine functions of position are reproduced at the closest point
    a = rng.normal(size=(3, 2))
    q = mb.apply(lv)
    np.testing.assert_allclose(mb.apply(lv @ a), q @ a, atol=1e-12)
    np.testing.assert_allclose(mb.bary.sum(1), 1)


def test_map_back_torch_batched(device):
    import torch

    rng = np.random.default_rng(4)
    v, f = _sphere(2)
    lv, lf = decimate(v, f, max_faces=100)
    pts = _offset_cloud(v, f, rng, n=50)
    mb = build_map_back(pts, lv, lf)
    rs = [_rot(rng.normal(size=3), 1.0 + k) for k in range(2)]
    ts = rng.normal(size=(2, 3))
    low = torch.as_tensor(np.stack([lv @ r.T + t for r, t in zip(rs, ts)]), device=device,
                          dtype=torch.float64, ).requires_grad_(True)
    out = mb.apply_positions(low)
    assert out.shape == (2, len(pts), 3) and out.device.type == device
    for b in range(2):
        np.testing.assert_allclose(out[b].detach().cpu().numpy(), pts @ rs[b].T + ts[b], atol=1e-10)
    out.sum().backward()  # differentiable
    assert torch.isfinite(low.grad).all()
    w = torch.rand(len(lv), 40, device=device, dtype=torch.float64)
    np.testing.assert_allclose(mb.apply(w).cpu().numpy(), mb.apply(w.cpu().numpy()), atol=1e-12)


# ----------------------------------------------------------------------------- topology
def test_topology_robust_to_unreferenced_degenerate_components():
    # two components (tetrahedron + a lone triangle), an unreferenced vertex, degenerate faces
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [9, 9, 9],
                  [5, 0, 0], [6, 0, 0], [5, 1, 0], [7, 7, 7.0]])
    f = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2], [5, 6, 7], [5, 5, 6], [0, 1, 1]])
    e = unique_edges(f, n_verts=len(v))
    expect = sorted({tuple(sorted(x)) for t in f for x in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))
                     if x[0] != x[1]})
    assert e.tolist() == [list(x) for x in expect]
    off, nb = one_ring(e, len(v))
    assert nb[off[0]:off[1]].tolist() == [1, 2, 3] and off[5] - off[4] == 0
    assert nb[off[5]:off[6]].tolist() == [6, 7]
    n = vertex_normals(v, f)
    np.testing.assert_array_equal(n[4], 0)
    np.testing.assert_array_equal(n[8], 0)
    np.testing.assert_allclose(n[5:8], [[0, 0, 1]] * 3, atol=1e-6)  # degenerate face adds nothing
    np.testing.assert_allclose(np.linalg.norm(n[:4], axis=1), 1, atol=1e-6)
    # tetrahedron corner 0: outward = -(1,1,1)/sqrt3 (area-weighted)
    ref = -(np.array([0, 0, 1.0]) * 0.5 + np.array([0, 1.0, 0]) * 0.5 + np.array([1.0, 0, 0]) * 0.5)
    np.testing.assert_allclose(n[0], ref / np.linalg.norm(ref), atol=1e-6)
    with pytest.raises(ValueError):
        unique_edges(f, n_verts=5)


def test_vertex_normals_match_trimesh():
    v, f = _sphere(2)
    ref = trimesh.Trimesh(v, f, process=False).vertex_normals  # angle-weighted: close, not equal
    n = vertex_normals(v, f)
    assert (np.einsum("ij,ij->i", n, ref) > 0.99).all()


# ----------------------------------------------------------------------------- prepare
def test_prepare_for_network_round_trip_and_rigid_motion():
    rng = np.random.default_rng(5)
    v, f = _sphere(4)
    v = v * 170 + [10, 85, -3]  # file units (cm)
    sv, sf = _split_seams(v, f, rng)
    mesh = Mesh(sv, sf, None, "+z", "-y")  # project-frame vertices of a Z-up file
    np.testing.assert_allclose(mesh.to_file_frame(sv), sv @ axis_rotation("+z", "-y"))
    nm = prepare_for_network(mesh, max_faces=800)
    verts, faces, norm, mb = nm
    assert nm.decimated and len(faces) <= 800 and verts.dtype == np.float32
    assert np.ptp(nm.norm.apply(sv)[:, 1]) == pytest.approx(1.0)
    assert abs(verts[:, 1].max() + verts[:, 1].min()) < 0.05
    # rest: network -> file reproduces the file's vertices (float32 network vertices)
    back = nm.to_file(nm.to_network(mesh.to_file_frame(sv)))
    np.testing.assert_allclose(back, mesh.to_file_frame(sv), atol=2e-5 * 170)
    # a rigid motion in network space comes back as the same rigid motion of the file mesh
    r = _rot([0.2, 1, 0.1], 1.2)
    t = np.array([0.1, -0.2, 0.3])
    low = verts.astype(np.float64) @ r.T + t
    got = nm.to_file(low)
    expect = mesh.to_file_frame(norm.invert(norm.apply(sv) @ r.T + t))
    assert np.abs(got - expect).max() < 1e-4 * 170  # error = float32 network vertices only
    # in float64 the composed map (weld -> decimate) is exact for the rigid motion
    low64 = nm.map_down.apply_positions(norm.apply(sv)[nm.weld_first])
    np.testing.assert_allclose(nm.map_back.apply_positions(low64 @ r.T + t),
                               norm.apply(sv) @ r.T + t, atol=1e-11)
    # values: per-vertex weights come back onto every file vertex, rows still sum to 1
    w = rng.dirichlet(np.ones(40), len(verts))
    wf = nm.values_to_file(w)
    assert wf.shape == (len(sv), 40)
    np.testing.assert_allclose(wf.sum(1), 1)
    # seams: split copies of one vertex get identical results
    np.testing.assert_array_equal(got[nm.weld_map == nm.weld_map[0]][0], got[0])
    with pytest.raises(InputError, match="expected"):
        nm.to_network(sv[:-1])


def test_prepare_small_mesh_is_not_decimated_and_maps_exactly():
    v, f = _sphere(1)
    nm = prepare_for_network((v, f), max_faces=5000)
    assert not nm.decimated and len(nm.vertices) == len(v)
    np.testing.assert_allclose(nm.to_file(nm.to_network(v)), v, atol=1e-6)
    np.testing.assert_array_equal(nm.to_file(nm.vertices.astype(np.float64)),
                                  nm.norm.invert(nm.vertices.astype(np.float64)))


@pytest.mark.shared
def test_prepare_real_character(shared_dir):
    from sfpt_warp.mesh import load_mesh

    m = load_mesh(shared_dir / "data" / "characters" / "kaykit_adventurers" / "adventurers" /
                  "Knight.glb")
    nm = prepare_for_network(m, max_faces=2000)
    assert nm.decimated and len(nm.faces) <= 2000
    back = nm.to_file(nm.to_network(m.vertices))
    assert np.abs(back - m.vertices).max() < 1e-5 * np.ptp(m.vertices[:, 1])
