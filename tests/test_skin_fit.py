"""The GLB skin's joint motion fitted with its influences (``sfpt_warp.skin_influences.fit_skin``):
hand-made skins whose answer is known, the degenerate cases, every frame of a long animation, the
file it writes, and the shipped network's animations."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_export import _bend, _spread_case, chain_parts, random_motion, reference_lbs

import sfpt_warp.skin_influences as si
from sfpt_warp.errors import InputError
from sfpt_warp.export import export_rigged_glb, load_rigged_glb, skin_glb
from sfpt_warp.skin_influences import fit_skin, refit_weights, skin_errors, top_k_weights


def _sparse_truth(frames=12, seed=0):
    """A known 4-joint skin: the tube's 12 parts, each vertex on its 4 nearest (blended), moved by
    a smooth bend; the 'network' sees those meshes through softer weights (spread over 8 parts)
    and motions turned a few degrees off. Returns v, soft w, c, the network's r, t, the true
    meshes (T, N, 3) and the true skin (parts, weights)."""
    v, f, w_soft, c = _spread_case()
    parts, a, _ = top_k_weights(w_soft ** 3, 4)  # sharper: 4 parts a vertex, blended
    dense = np.zeros_like(w_soft)
    np.put_along_axis(dense, parts, a, axis=1)
    r_true, t_true = _bend(c, frames)
    meshes = reference_lbs(v, dense, c, r_true, t_true)
    rng = np.random.default_rng(seed)
    off = Rotation.from_rotvec(rng.normal(scale=np.radians(4), size=(frames * len(c), 3))).as_matrix()
    r_net = off.reshape(frames, len(c), 3, 3) @ r_true
    t_net = t_true + rng.normal(scale=0.01, size=t_true.shape)
    return v, w_soft, c, r_net, t_net, meshes, (parts, a)


def _valid(fit, w):
    assert fit.weights.min() >= 0 and np.abs(fit.weights.sum(1) - 1).max() < 1e-12
    assert all(len(set(p)) == len(p) for p in fit.parts)
    top8 = np.argsort(-w, axis=1, kind="stable")[:, :8]
    assert all(set(p) <= set(t8) for p, t8 in zip(fit.parts, top8))
    R = fit.rotations
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)


def test_fitted_motion_recovers_a_sparse_skin_the_weights_alone_cannot():
    """Soft weights and motions 4° off: the weights alone cannot land on the true meshes; fitting
    the joints' motion with them comes ≥ 4× closer at the worst vertex and frame, every vertex's
    parts stay among its top 8, weights on the simplex, rotations proper; the reported errors are
    the skin's (recomputed here from the returned transforms)."""
    v, w, c, r, t, meshes, _ = _sparse_truth()
    idx, w4, _ = top_k_weights(w, 4)
    _, _, e_w = refit_weights(v, w, c, r, t, idx, w4, targets=meshes)
    fit = fit_skin(v, w, c, r, t, idx, w4, targets=meshes)
    assert fit.motion_fitted
    _valid(fit, w)
    (e,) = skin_errors(v, w, c, fit.rotations, fit.translations, (fit.parts, fit.weights), targets=meshes)
    np.testing.assert_allclose(fit.errors, e, atol=1e-12)
    assert e.max() < 0.25 * e_w.max(), (e.max(), e_w.max())


def test_fit_skin_on_the_full_weight_lbs_is_never_worse_than_the_weights_alone():
    """Default targets (the LBS with all the weights). Random part rotations over 3 frames (four
    weights cannot follow eight parts turning every which way): ≥ 3× closer than the weights-only
    refit at the worst vertex. The bend (the weights alone nearly exact already): never worse."""
    v, f, w, c = _spread_case()
    idx, w4, _ = top_k_weights(w, 4)
    for (r, t), gain in ((random_motion(len(c), 3, seed=1, angle=0.3, shift=0.05), 1 / 3), (_bend(c), 1.0)):
        (e_trunc,) = skin_errors(v, w, c, r, t, (idx, w4))
        _, _, e_w = refit_weights(v, w, c, r, t, idx, w4)
        fit = fit_skin(v, w, c, r, t, idx, w4)
        _valid(fit, w)
        assert fit.errors.max() <= gain * e_w.max() and fit.errors.max() < e_trunc.max(), (
            fit.errors.max(), e_w.max(), e_trunc.max())


def test_an_exact_skin_is_returned_unchanged():
    """Weights already on ≤ 4 parts and meshes made by them: the weights-only refit is exact, so
    nothing is fitted (motion_fitted False) and the transforms come back as given."""
    v, w, c, r, t, meshes, (parts, a) = _sparse_truth()
    dense = np.zeros_like(w)
    np.put_along_axis(dense, parts, a, axis=1)
    idx, w4, _ = top_k_weights(dense, 4)
    fit = fit_skin(v, dense, c, r, t, idx, w4)
    assert not fit.motion_fitted and fit.errors.max() < 1e-9
    assert fit.rotations is r and fit.translations is t


def test_still_pose_and_single_frame():
    """Every part still (identity motions, meshes = rest): zero error. One frame of a bend: a
    valid skin, closer than the weights alone."""
    v, f, w, c = _spread_case()
    idx, w4, _ = top_k_weights(w, 4)
    still = np.broadcast_to(np.eye(3), (1, len(c), 3, 3)).copy(), np.zeros((1, len(c), 3))
    fit = fit_skin(v, w, c, *still, idx, w4)
    assert fit.errors.max() < 1e-9
    r, t = _bend(c, 3)
    r, t = r[2:], t[2:]
    _, _, e_w = refit_weights(v, w, c, r, t, idx, w4)
    fit = fit_skin(v, w, c, r, t, idx, w4)
    _valid(fit, w)
    assert fit.errors.max() <= e_w.max()


def test_unused_parts_keep_their_transforms():
    """A part no vertex's skin uses (all its weight elsewhere) keeps the given transform in every
    frame; the used ones move."""
    v, w, c, r, t, meshes, _ = _sparse_truth()
    w = w.copy()
    w[:, 5] = 0.0
    w /= w.sum(1, keepdims=True)
    idx, w4, _ = top_k_weights(w, 4)
    fit = fit_skin(v, w, c, r, t, idx, w4, targets=meshes)
    assert fit.motion_fitted and not (fit.parts[fit.weights > 0] == 5).any()
    np.testing.assert_array_equal(fit.rotations[:, 5], r[:, 5])
    np.testing.assert_allclose(fit.translations[:, 5], t[:, 5], atol=1e-15)  # (through the offsets)
    assert np.abs(fit.rotations[:, 4] - r[:, 4]).max() > 1e-3


def test_long_animation_with_a_cut_and_a_large_mesh(monkeypatch):
    """More frames than FIT_FRAMES (the frames between the fitted ones start from the nearest
    fitted frame's correction, or from the network where the clip cuts) and more vertices than
    MOTION_VERTICES (the motions fitted on a subset, every vertex's weights after): every frame's
    error reported, and the worst lands closer than the weights-only refit, checked on every frame."""
    monkeypatch.setattr(si, "FIT_FRAMES", 8)
    monkeypatch.setattr(si, "MOTION_VERTICES", 300)
    monkeypatch.setattr(si, "ROUNDS", 6)
    v, w, c, r, t, _, _ = _sparse_truth(frames=30)
    # a cut: the second half replays the first with the whole body turned 70° and moved
    turn = Rotation.from_euler("y", 70, degrees=True).as_matrix()
    o = c + t[:15] - np.einsum("tkij,kj->tki", r[:15], c)  # v ↦ R v + o
    r[15:] = turn @ r[:15]
    t[15:] = (o @ turn.T + np.array([0.5, 0.0, 0.2])) - c + np.einsum("tkij,kj->tki", r[15:], c)
    idx, w4, _ = top_k_weights(w, 4)
    assert len(v) > si.MOTION_VERTICES
    fit = fit_skin(v, w, c, r, t, idx, w4, rounds=6)
    ff = si.fit_frames(len(t))
    parts_w, a_w, _ = refit_weights(v, w, c, r[ff], t[ff], idx, w4)
    (e_w,) = skin_errors(v, w, c, r, t, (parts_w, a_w))  # the weights-only skin on every frame
    (e,) = skin_errors(v, w, c, fit.rotations, fit.translations, (fit.parts, fit.weights),
                       targets=reference_lbs(v, w, c, r, t))
    np.testing.assert_allclose(fit.errors, e, atol=1e-12)
    assert fit.motion_fitted and e.max() < e_w.max(), (e.max(), e_w.max())
    _valid(fit, w)


def test_rounds_return_their_best_iterate(monkeypatch):
    """The rounds keep their best state: with every motion sweep after the second spoilt (the
    joints turned 30°, far worse), 15 rounds return exactly what 2 rounds return."""
    v, w, c, r, t, meshes, _ = _sparse_truth()
    idx, w4, _ = top_k_weights(w, 4)
    two = fit_skin(v, w, c, r, t, idx, w4, targets=meshes, rounds=2)
    sweep, calls = si._fit_motions, []

    def spoilt(*args):
        calls.append(1)
        rf, of = sweep(*args)
        if len(calls) > 2:
            rf = Rotation.from_euler("x", 30, degrees=True).as_matrix() @ rf
        return rf, of

    monkeypatch.setattr(si, "_fit_motions", spoilt)
    many = fit_skin(v, w, c, r, t, idx, w4, targets=meshes, rounds=15)
    assert len(calls) == 15
    for a, b in zip((two.parts, two.weights, two.rotations, two.translations, two.errors),
                    (many.parts, many.weights, many.rotations, many.translations, many.errors)):
        np.testing.assert_array_equal(a, b)


def test_motion_vertices_spread_evenly_in_space(monkeypatch):
    """A mesh whose vertices crowd one end (a dense sphere beside a sparse one of the same size):
    the motions' vertices are between 0.8 and 1 times MOTION_VERTICES, distinct, and spread by
    area — each sphere gets about half of them, not its share of the vertices (0.94 / 0.06) — and
    every vertex lies within two cells of one of them; small meshes keep all their vertices."""
    import trimesh
    from scipy.spatial import cKDTree

    monkeypatch.setattr(si, "MOTION_VERTICES", 400)
    dense = trimesh.creation.icosphere(subdivisions=5).vertices  # 10242
    sparse = trimesh.creation.icosphere(subdivisions=3).vertices + [3.0, 0.0, 0.0]  # 642
    v = np.concatenate([dense, sparse])
    sub = si._motion_vertices(v)
    assert 320 <= len(sub) <= 400 and len(np.unique(sub)) == len(sub)
    share = np.mean(sub < len(dense))
    assert 0.35 < share < 0.65, share
    gap = cKDTree(v[sub]).query(v)[0].max()
    cell = np.sqrt(4 * np.pi * 2 / len(sub))  # the side of a square cell of the two spheres' area
    assert gap < 2 * cell, (gap, cell)
    np.testing.assert_array_equal(si._motion_vertices(sparse[:400]), np.arange(400))


def test_closer_per_frame_matches_frame_by_frame(monkeypatch):
    """The choice between two sets of motions frame by frame (the fitted and the network's, the
    carried and the network's), made in one pass over the frames (in chunks): the same frames
    picked and the same per-vertex and per-frame errors as skinning every frame both ways on its
    own, also on a subset of the vertices."""
    monkeypatch.setattr(si, "FIT_FRAMES", 4)  # several chunks
    v, w, c, r, t, meshes, (parts, a) = _sparse_truth(frames=10)
    off = si._offsets(c, r, t)
    rng = np.random.default_rng(3)
    spoilt = Rotation.from_rotvec(rng.normal(scale=0.1, size=(10 * len(c), 3))).as_matrix().reshape(r.shape) @ r
    r1, r2 = r.copy(), r.copy()
    r1[::2], r2[1::2] = spoilt[::2], spoilt[1::2]  # each set of motions spoilt on half the frames
    pick, err, per_frame = si._closer_per_frame(v, (r1, off), (r2, off), si._Targets(v, w, r, off, meshes),
                                                (parts, a))
    d1 = np.linalg.norm(si._skin(v, r1, off, parts, a) - meshes, axis=-1)
    d2 = np.linalg.norm(si._skin(v, r2, off, parts, a) - meshes, axis=-1)
    want = d2.max(1) < d1.max(1)
    assert 0 < want.sum() < len(want)  # both kinds of frame occur
    np.testing.assert_array_equal(pick, want)
    np.testing.assert_allclose(err, np.where(want[:, None], d2, d1).max(0), atol=1e-15)
    np.testing.assert_allclose(per_frame, np.minimum(d1.max(1), d2.max(1)), atol=1e-15)
    rows = np.arange(0, len(v), 3)  # restricted to some vertices: the same on those
    pick_r, err_r, _ = si._closer_per_frame(v[rows], (r1, off), (r2, off), si._Targets(v, w, r, off, meshes),
                                            (parts[rows], a[rows]), rows)
    np.testing.assert_array_equal(pick_r, d2[:, rows].max(1) < d1[:, rows].max(1))
    np.testing.assert_allclose(err_r, np.where(pick_r[:, None], d2, d1)[:, rows].max(0), atol=1e-15)


def test_glb_file_carries_the_fitted_motion(tmp_path):
    """export_rigged_glb(refit="motion"), the default: the written file's skin (skinned back from its
    joints' animation) lands on the targets as closely as the summary says, and closer than
    refit="weights" (joints = the given transforms) and "off" (truncation); bad refit / targets
    arguments are refused."""
    v, w, c, r, t, meshes, _ = _sparse_truth()
    f = chain_parts(12, width=0.6, stand_up=False)[1]
    errs = {}
    for refit in ("motion", "weights", "off"):
        out = tmp_path / f"{refit}.glb"
        info = export_rigged_glb(out, v, f, w, c, r, t, refit=refit, targets=meshes)
        got = np.linalg.norm(skin_glb(load_rigged_glb(out)) - meshes, axis=-1).max()
        assert abs(info.max_skin_error - got) < 1e-5, refit
        assert info.motion_fitted == (refit == "motion")
        errs[refit] = got
    assert errs["motion"] < 0.5 * errs["weights"] < errs["off"], errs
    with pytest.raises(InputError, match="refit must be"):
        export_rigged_glb(tmp_path / "x.glb", v, f, w, c, r, t, refit="joints")
    with pytest.raises(InputError, match="targets must have shape"):
        export_rigged_glb(tmp_path / "x.glb", v, f, w, c, r, t, targets=meshes[:3])
    bad = meshes.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(InputError, match="targets"):
        export_rigged_glb(tmp_path / "x.glb", v, f, w, c, r, t, targets=bad)


def test_spd_solve_and_constrained_fit_match_lapack():
    """The written-out Cholesky equals numpy's solve; the eliminated KKT equals the bordered
    system solved directly (sum 1, the regulariser), with a dropped slot left at 0."""
    from sfpt_warp.skin_influences import _constrained_fit, _spd_solve

    rng = np.random.default_rng(5)
    G = rng.normal(size=(40, 4, 6))
    A = G @ np.swapaxes(G, 1, 2)
    B = rng.normal(size=(40, 4, 2))
    np.testing.assert_allclose(_spd_solve(A + 0.1 * np.eye(4), B), np.linalg.solve(A + 0.1 * np.eye(4), B), atol=1e-10)
    b = np.einsum("nij,nj->ni", A, np.full((40, 4), 0.25)) + 0.01 * rng.normal(size=(40, 4))
    w0 = rng.uniform(0.1, 1, size=(40, 4))
    w0[:, 3] = 0.0  # a slot left empty on purpose
    w0 /= w0.sum(1, keepdims=True)
    lam = 1e-3
    a = _constrained_fit(A, b, w0, lam)
    for n in range(40):
        M = np.zeros((4, 4))
        M[:3, :3] = 2 * (A[n, :3, :3] + lam * np.eye(3))
        M[:3, 3] = M[3, :3] = 1.0
        x = np.linalg.solve(M, np.concatenate([2 * (b[n, :3] + lam * w0[n, :3]), [1.0]]))[:3]
        if (x >= 0).all():
            np.testing.assert_allclose(a[n, :3], x, atol=1e-9)
        assert a[n, 3] == 0.0 and abs(a[n].sum() - 1) < 1e-12 and a[n].min() >= 0


def _moments(P, Q, wts, p0=0.0, q0=0.0):
    """The moments _kabsch takes, of P − p0 and Q − q0."""
    P, Q = P - p0, Q - q0
    return (wts.sum(1), np.einsum("tn,tni->ti", wts, P), np.einsum("tn,tni->ti", wts, Q),
            np.einsum("tn,tni,tnj->tij", wts, P, Q))


def test_rigid_fit_degenerate_cases():
    """The batched weighted rigid fit from moments: exact on random rotations including 180°
    turns, a planar point set (reflection ambiguity: a proper rotation comes back), zero-weight
    points ignored; and 1e4 units from the origin, moments about a nearby point stay exact."""
    from sfpt_warp.skin_influences import _kabsch

    rng = np.random.default_rng(9)
    P = rng.normal(size=(4, 20, 3))
    P[3, :, 2] = 0.0  # planar
    R = Rotation.from_rotvec(np.array([[0, 0, np.pi], [np.pi, 0, 0], [0.3, -0.2, 0.1], [0, np.pi / 2, 0]])).as_matrix()
    o = rng.normal(size=(4, 3))
    Q = np.einsum("tij,tnj->tni", R, P) + o[:, None]
    wts = rng.uniform(0.5, 2, size=(4, 20))
    wts[:, :3] = 0.0
    Q[:, :3] += 5.0  # outliers with zero weight
    R_fit, o_fit = _kabsch(*_moments(P, Q, wts))
    np.testing.assert_allclose(R_fit, R, atol=1e-9)
    np.testing.assert_allclose(o_fit, o, atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(R_fit), 1.0, atol=1e-12)
    far = np.array([1e4, -2e4, 3e4])
    Pf, Qf = 0.01 * P + far, 0.01 * (Q - o[:, None]) + far  # 1 cm parts 30 km out, about `far`
    R_f, o_f = _kabsch(*_moments(Pf, Qf, wts, far, far))
    np.testing.assert_allclose(R_f, R, atol=1e-9)
    np.testing.assert_allclose(far + o_f - np.einsum("tij,j->ti", R_f, far), far - np.einsum("tij,j->ti", R, far),
                               atol=1e-6)


def test_the_shipped_network_s_animation_glb_within_one_percent(tmp_path):
    """The bundled source's three poses as a 3-frame animation onto two bundled bodies: the GLB
    (4 joints a vertex) skins back onto the transferred meshes within 0.6 % of the height at the
    worst vertex and frame, at most half the weights-only refit's error."""
    import warnings

    from sfpt_warp.demo import ASSETS_DIR
    from sfpt_warp.motion import transfer_sequence
    from sfpt_warp.transfer import PoseTransfer

    frames = [ASSETS_DIR / f"source_{n}.ply" for n in ("wave", "arms_up", "lunge")]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pt = PoseTransfer.from_pretrained(device="cpu")
        for name in ("target_child.ply", "target_cartoon.ply"):
            seq = transfer_sequence(pt, ASSETS_DIR / "source_rest.ply", frames, ASSETS_DIR / name)
            h = np.ptp(seq.rest_vertices[:, 1])
            errs = {}
            for refit in ("weights", "motion"):
                out = tmp_path / f"{name}_{refit}.glb"
                seq.save(out, refit=refit)
                errs[refit] = np.linalg.norm(skin_glb(load_rigged_glb(out)) - seq.vertices, axis=-1).max() / h
            assert errs["motion"] < 0.006 and errs["motion"] < 0.5 * errs["weights"], (name, errs)
