"""Test-time heading correction (sfpt_warp.heading): the symmetry estimate on real bodies turned by
known angles, the gates (dead band, asymmetric meshes), the map of part transforms to and from the
canonical frame (LBS-equivariant, quaternions and matrices, 180° parts), and the whole transfer's
invariance to the turn of the source and the target, with the check and the caches."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from sfpt_warp.batch import collate_meshes
from sfpt_warp.demo import ASSETS_DIR
from sfpt_warp.heading import (DEADBAND_DEG, MAX_DEG, MAX_SCORE, Turn, estimate_heading, heading_turn,
                               turn_mesh_batch, turn_parts)
from sfpt_warp.mesh import load_mesh
from sfpt_warp.model import OPS, matrix_to_quaternion, quaternion_to_matrix
from sfpt_warp.reference import lbs
from sfpt_warp.transfer import PoseTransfer

pytestmark = pytest.mark.filterwarnings("ignore::sfpt_warp.transfer.TransferWarning")


def _rot_y(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _body(name="target_heavy.ply"):
    m = load_mesh(ASSETS_DIR / name)
    v = m.vertices - 0.5 * (m.vertices.min(0) + m.vertices.max(0))
    return v / np.ptp(v[:, 1]), m.faces


@pytest.mark.parametrize("deg", [-28.0, -7.5, 0.0, 4.0, 12.0, 25.0])
def test_the_heading_of_a_turned_body_is_found(deg):
    v, _ = _body()
    est, score = estimate_heading(v @ _rot_y(deg).T)
    assert abs(est - deg) < 0.1 and score < 0.05  # the bundled bodies are mirror-symmetric


def test_brute_force_distances_equal_the_kd_tree(device, monkeypatch):
    """The GPU's nearest-vertex cost (torch, brute force, in blocks) equals the CPU's KD-tree one,
    so the estimate is the same on every device."""
    import sfpt_warp.heading as heading

    v, _ = _body()
    v = v @ _rot_y(11.0).T
    v = v - v.mean(0)
    p = v[::7]
    monkeypatch.setattr(heading, "_CHUNK", 1000)  # several blocks (4,910 vertices)
    monkeypatch.setattr(heading, "_BLOCK", 1000 * 700)  # and several pieces of the mirrored samples
    tree, brute = heading._kdtree_cost(v, p), heading._brute_cost(v, p, device)
    degs = (-30.0, -3.3, 0.0, 10.7, 11.0, 29.0)
    np.testing.assert_allclose(brute(degs), tree(degs), rtol=1e-9, atol=1e-12)
    for deg in degs:  # one angle at a time: the same costs as in one evaluation
        assert brute([deg])[0] == pytest.approx(brute(degs)[degs.index(deg)], rel=1e-12)
        assert tree([deg])[0] == pytest.approx(tree(degs)[degs.index(deg)], rel=1e-12)
    # against a direct computation: each mirrored sample's nearest vertex, by hand
    n = np.array([np.cos(np.radians(10.7)), 0.0, -np.sin(np.radians(10.7))])
    q = p - 2.0 * np.outer(p @ n, n)
    d = np.sqrt(((q[:, None] - v[None]) ** 2).sum(-1)).min(1).mean()
    assert tree([10.7])[0] == pytest.approx(d, rel=1e-12)
    est, score = estimate_heading(v, device)
    ref, ref_score = estimate_heading(v)
    assert abs(est - ref) < 1e-6 and score == pytest.approx(ref_score, rel=1e-6)
    assert abs(est - 11.0) < 0.1


def test_search_is_four_evaluations_and_finds_the_finest_minimum(monkeypatch):
    """The search evaluates the cost 4 times (the grid, then three finer combs: on a GPU 4 host
    reads), and lands within its last spacing (0.08°) of the minimum of a dense 0.01° scan of the
    same cost over the grid's best bracket; the score is the cost there over the grid's median."""
    import sfpt_warp.heading as heading

    v, _ = _body()
    v = v @ _rot_y(-13.3).T
    calls = []
    real = heading._kdtree_cost

    def counting(v_, p_):
        costs = real(v_, p_)
        return lambda degs: calls.append(len(degs)) or costs(degs)

    monkeypatch.setattr(heading, "_kdtree_cost", counting)
    est, score = estimate_heading(v)
    assert calls == [13, 6, 6, 6]
    vc = v - v.mean(0)
    costs = real(vc, vc[np.linspace(0, len(vc) - 1, 500).astype(np.int64)])
    grid = np.arange(-MAX_DEG, MAX_DEG + 1e-9, 5.0)
    dense = np.arange(-20.0, -5.0 + 1e-9, 0.01)  # the bracket about the grid's best, -15°
    assert grid[costs(grid).argmin()] == -15.0
    assert abs(est - dense[costs(dense).argmin()]) <= 0.08
    assert score == pytest.approx(costs([est])[0] / np.median(costs(grid)), rel=1e-12)


def test_dead_band_and_asymmetric_meshes_are_left_alone():
    v, _ = _body("target_child.ply")
    assert not heading_turn(v).active and not heading_turn(v @ _rot_y(0.6 * DEADBAND_DEG).T).active
    t = heading_turn(v @ _rot_y(1.5 * DEADBAND_DEG).T)
    assert t.active and abs(t.deg - 1.5 * DEADBAND_DEG) < 0.1
    # a body in an asymmetric pose given as a rest mesh (the bundled lunge: the search's best plane
    # is ~19° off) has no clear mirror plane: left alone, turned or not
    lunge, _ = _body("source_lunge.ply")
    assert estimate_heading(lunge)[1] > MAX_SCORE
    assert not heading_turn(lunge).active and not heading_turn(lunge @ _rot_y(10).T).active
    # no clear mirror plane: a random cloud (and too few points, NaN) -> identity
    g = np.random.default_rng(0)
    cloud = g.normal(size=(600, 3)) * [0.3, 0.5, 0.2]
    assert not estimate_heading(cloud)[1] <= MAX_SCORE and not heading_turn(cloud @ _rot_y(10).T).active
    assert not heading_turn(np.full((10, 3), np.nan)).active and not heading_turn(v[:3]).active
    # beyond MAX_DEG the search stops at its edge (front and back share the plane: no flip)
    assert abs(estimate_heading(v @ _rot_y(MAX_DEG + 20).T)[0]) <= MAX_DEG + 1e-9


def test_canonical_frame_faces_front_and_is_centred():
    v, _ = _body()
    t = heading_turn(v @ _rot_y(15.0).T)
    w = t.apply(v @ _rot_y(15.0).T)
    np.testing.assert_allclose(0.5 * (w.min(0) + w.max(0))[[0, 2]], 0.0, atol=1e-12)
    np.testing.assert_allclose(w, v + (w.mean(0) - v.mean(0)), atol=3e-3)  # v itself, up to ~0.01°


def _random_turns(B, seed=0):
    g = np.random.default_rng(seed)
    out = []
    for b in range(B):
        deg = float(g.uniform(-30, 30))
        out.append(Turn(deg, _rot_y(-deg), np.array([g.normal() * 0.05, 0.0, g.normal() * 0.05])))
    out[-1] = Turn(0.0, np.eye(3), np.zeros(3))  # one identity in the batch
    return out


def test_parts_found_in_the_canonical_frame_pose_the_mesh_in_its_own(device):
    """LBS in the canonical frame, mapped back, = LBS in the mesh's own frame with the parts
    turned back (matrices and xyzw quaternions, a 180° part included); there and back is the
    identity; centres are the part centroids of the mesh's own vertices."""
    B, N, K = 3, 200, 6
    g = torch.Generator().manual_seed(3)
    x = (torch.randn(B, N, 3, generator=g, dtype=torch.float64) * 0.3).to(device)
    W = torch.softmax(torch.randn(B, N, K, generator=g, dtype=torch.float64) * 3, -1).to(device)
    turns = _random_turns(B)
    Q = torch.as_tensor(np.stack([t.Q for t in turns]), dtype=torch.float64, device=device)
    d = torch.as_tensor(np.stack([t.d for t in turns]), dtype=torch.float64, device=device)
    xc = torch.einsum("bij,bnj->bni", Q, x) + d[:, None]
    Cc = OPS.part_centroids(xc, W)
    q = F_unit(torch.randn(B, K, 4, generator=g, dtype=torch.float64)).to(device)
    q[:, 2] = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64)  # 180° about x
    Rc, tc = quaternion_to_matrix(q), (torch.randn(B, K, 3, generator=g, dtype=torch.float64) * 0.1).to(device)
    yc = lbs(xc, W, Cc, Rc, tc)
    y_own = torch.einsum("bji,bnj->bni", Q, yc - d[:, None])  # Qᵀ (ỹ − d)
    c, R, qb, t = turn_parts(turns, Cc, Rc, q, tc)
    torch.testing.assert_close(c, OPS.part_centroids(x, W), atol=1e-12, rtol=0)
    torch.testing.assert_close(lbs(x, W, c, R, t), y_own, atol=1e-12, rtol=0)
    torch.testing.assert_close(quaternion_to_matrix(qb), R, atol=1e-12, rtol=0)
    c2, R2, q2, t2 = turn_parts(turns, c, R, qb, t, back=False)
    for a, b in ((c2, Cc), (R2, Rc), (t2, tc)):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=0)
    torch.testing.assert_close(quaternion_to_matrix(q2), Rc, atol=1e-12, rtol=0)
    # frames axes: (B, T, K, 4) quaternions and (B, T, K, 3, 3) rotations map per mesh b
    _, R5, q5, t5 = turn_parts(turns, None, Rc[:, None].expand(B, 2, K, 3, 3), q[:, None].expand(B, 2, K, 4),
                               tc[:, None].expand(B, 2, K, 3))
    torch.testing.assert_close(R5[:, 1], R, atol=1e-12, rtol=0)
    torch.testing.assert_close(quaternion_to_matrix(q5[:, 1]), R, atol=1e-12, rtol=0)
    torch.testing.assert_close(t5[:, 0], t, atol=1e-12, rtol=0)


def F_unit(q):
    return q / q.norm(dim=-1, keepdim=True)


def test_turned_mesh_batch_is_the_turned_mesh_collated(device):
    (v1, f1), (v2, f2) = _body(), _body("target_child.ply")
    turns = [heading_turn(v1 @ _rot_y(12).T), Turn(0.0, np.eye(3), np.zeros(3))]
    batch = collate_meshes([(v1 @ _rot_y(12).T, f1), (v2, f2)], device)
    got = turn_mesh_batch(batch, turns)
    want = collate_meshes([(turns[0].apply(v1 @ _rot_y(12).T), f1), (v2, f2)], device)
    torch.testing.assert_close(got.verts, want.verts, atol=1e-5, rtol=0)
    torch.testing.assert_close(got.normals, want.normals, atol=1e-4, rtol=0)
    assert got.edges is batch.edges and (got.verts[1, len(v2):] == 0).all()
    assert turn_mesh_batch(batch, [Turn(0.0, np.eye(3), np.zeros(3))] * 2) is batch


def _pair(name="target_child.ply"):
    rest, pose, tgt = (load_mesh(ASSETS_DIR / n) for n in ("source_rest.ply", "source_wave.ply", name))
    return rest, pose, tgt


def test_transfer_is_invariant_to_the_turn_of_source_and_target(device):
    """The pair turned (source +14°, target −11°): with heading correction the result is the
    unturned pair's result turned with the target, within the estimate's error; without it the
    network is far off (it was trained facing +Z)."""
    rest, pose, tgt = _pair()
    Rs, Rt = _rot_y(14.0), _rot_y(-11.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pt = PoseTransfer.from_pretrained(device=device, cache=0)
        base = pt.transfer((rest.vertices, rest.faces), (pose.vertices, pose.faces), (tgt.vertices, tgt.faces))
        args = ((rest.vertices @ Rs.T, rest.faces), (pose.vertices @ Rs.T, pose.faces), (tgt.vertices @ Rt.T, tgt.faces))
        on = pt.transfer(*args)
        pt.heading = False
        off = pt.transfer(*args)
    h = np.ptp(tgt.vertices[:, 1])
    want = base.vertices @ Rt.T
    err_on = np.linalg.norm(on.vertices - want, axis=1).mean() / h
    err_off = np.linalg.norm(off.vertices - want, axis=1).mean() / h
    assert err_on < 1e-4 and err_off > 100 * err_on, (err_on, err_off)
    np.testing.assert_allclose(on.weights, base.weights, atol=2e-3)
    # the result's parts pose its own network mesh (the rig export reads them)
    lbs_np = np.einsum("nk,nkj->nj", on.network_weights.astype(np.float64),
                       np.einsum("kij,nkj->nki", on.rotations, on.network_vertices[:, None] - on.centres)
                       + on.centres + on.translations)
    np.testing.assert_allclose(lbs_np, on.network_posed, atol=1e-5)


def test_heading_leaves_a_front_facing_pair_unchanged_and_checks_in_the_turned_frame():
    """Bodies facing +Z: heading on = off, bitwise. Turned: the cycle check (the way back through
    the network) runs in the canonical frames too: its error is the unturned pair's."""
    rest, pose, tgt = _pair("target_heavy.ply")
    a = ((rest.vertices, rest.faces), (pose.vertices, pose.faces), (tgt.vertices, tgt.faces))
    Rs, Rt = _rot_y(-9.0), _rot_y(16.0)
    b = ((rest.vertices @ Rs.T, rest.faces), (pose.vertices @ Rs.T, pose.faces), (tgt.vertices @ Rt.T, tgt.faces))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pt = PoseTransfer.from_pretrained(device="cpu", cache=4)
        on = pt.transfer(*a, check=True)
        turned = pt.transfer(*b, check=True)
        pt.heading = False
        off = pt.transfer(*a, check=True)
        turned_off = pt.transfer(*b, check=True)  # cached meshes: the unturned rest halves this time
    np.testing.assert_array_equal(on.vertices, off.vertices)
    assert abs(turned.cycle_error - on.cycle_error) < 0.01 * on.cycle_error
    assert abs(turned_off.cycle_error - on.cycle_error) > 0.1 * on.cycle_error  # off: the way back errs too
    fresh = PoseTransfer(pt.model, "cpu", cache=0, heading=False).transfer(*b)
    np.testing.assert_array_equal(turned_off.vertices, fresh.vertices)


def test_evaluation_method_corrects_the_heading_too():
    """SFPTMethod(heading=True) on a turned case = the unturned case turned (the harness path)."""
    from sfpt_warp.data.sample import Character, PairSample
    from sfpt_warp.evaluate.network import SFPTMethod

    rest, pose, tgt = _pair()
    Rs, Rt = _rot_y(-13.0), _rot_y(8.0)

    def sample(Ra, Rb):
        norm = lambda v: (v - 0.5 * (v.min(0) + v.max(0))) / np.ptp(v[:, 1])  # noqa: E731
        s0, s1, t0 = norm(rest.vertices), None, norm(tgt.vertices)
        s1 = (pose.vertices - 0.5 * (rest.vertices.min(0) + rest.vertices.max(0))) / np.ptp(rest.vertices[:, 1])
        return PairSample(src=Character("s", (s0 @ Ra.T).astype(np.float32), rest.faces),
                          src_posed=(s1 @ Ra.T).astype(np.float32),
                          tgt=Character("t", (t0 @ Rb.T).astype(np.float32), tgt.faces))

    m = SFPTMethod(device="cpu", heading=True)
    base = m.predict(sample(np.eye(3), np.eye(3))).verts
    on = m.predict(sample(Rs, Rt)).verts
    m.heading = False
    off = m.predict(sample(Rs, Rt)).verts
    err_on = np.linalg.norm(on - base @ Rt.T, axis=1).mean()
    err_off = np.linalg.norm(off - base @ Rt.T, axis=1).mean()
    assert err_on < 1e-4 and err_off > 100 * err_on, (err_on, err_off)


def test_cli_reports_the_turn_and_no_heading_keeps_it(tmp_path, capsys):
    """`sfpt transfer` on a turned target: a warning names the file and the angle, the output
    equals the API's; --no-heading: no warning, the network's own (worse) answer."""
    from sfpt_warp.cli import main
    from sfpt_warp.mesh import save_mesh

    rest, pose, tgt = _pair()
    t_path = tmp_path / "turned_target.obj"
    save_mesh(t_path, tgt.vertices @ _rot_y(12.0).T, tgt.faces)
    argv = ["transfer", "--source-rest", str(ASSETS_DIR / "source_rest.ply"), "--source-posed",
            str(ASSETS_DIR / "source_wave.ply"), "--target", str(t_path), "--device", "cpu"]
    assert main(argv + ["--out", str(tmp_path / "on.obj")]) == 0
    err = capsys.readouterr().err
    assert "turned_target.obj" in err and "faces 12.0° off the front axis, towards +X" in err
    assert main(argv + ["--out", str(tmp_path / "off.obj"), "--no-heading"]) == 0
    assert "off the front axis" not in capsys.readouterr().err
    on, off = load_mesh(tmp_path / "on.obj").vertices, load_mesh(tmp_path / "off.obj").vertices
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        api = PoseTransfer.from_pretrained(device="cpu").transfer(ASSETS_DIR / "source_rest.ply",
                                                                  ASSETS_DIR / "source_wave.ply", t_path)
    np.testing.assert_allclose(on, api.vertices, atol=1e-5)
    assert np.abs(on - off).max() > 1e-2 * np.ptp(tgt.vertices[:, 1])
    assert any("off the front axis" in w for w in api.warnings)


def test_turned_sequence_and_refinement_follow_the_turn():
    """A 2-frame sequence of a turned pair = its frames one by one; the refinement (whose pseudo
    ground truth is the source's transforms, turned back with the target) on the turned pair =
    the unturned pair's refinement turned."""
    from sfpt_warp.motion import transfer_sequence

    rest, pose, tgt = _pair()
    lunge = load_mesh(ASSETS_DIR / "source_lunge.ply")
    Rs, Rt = _rot_y(-17.0), _rot_y(9.0)
    R0, T0 = (rest.vertices, rest.faces), (tgt.vertices, tgt.faces)
    R1, T1 = (rest.vertices @ Rs.T, rest.faces), (tgt.vertices @ Rt.T, tgt.faces)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pt = PoseTransfer.from_pretrained(device="cpu")
        poses = [p.vertices @ Rs.T for p in (pose, lunge)]
        seq = transfer_sequence(pt, R1, poses, T1)
        singles = [pt.transfer(R1, p, T1) for p in poses]
        ref0 = pt.transfer(R0, (pose.vertices, pose.faces), T0, refine=True)
        ref1 = pt.transfer(R1, (pose.vertices @ Rs.T, pose.faces), T1, refine=True)
    for i, s in enumerate(singles):
        np.testing.assert_allclose(seq.vertices[i], s.vertices, atol=1e-5)
    h = np.ptp(tgt.vertices[:, 1])
    assert np.linalg.norm(ref1.vertices - ref0.vertices @ Rt.T, axis=1).mean() < 2e-4 * h


def test_mirror_average_runs_in_the_turned_frame():
    """mirror=True on a turned pair = the unturned pair's mirror-averaged result, turned: the
    mirror (x -> -x) is taken in the canonical frame, where it is the character's left-right."""
    rest, pose, tgt = _pair()
    Rs, Rt = _rot_y(11.0), _rot_y(-14.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pt = PoseTransfer.from_pretrained(device="cpu", mirror=True)
        a = pt.transfer((rest.vertices, rest.faces), (pose.vertices, pose.faces), (tgt.vertices, tgt.faces))
        b = pt.transfer((rest.vertices @ Rs.T, rest.faces), (pose.vertices @ Rs.T, pose.faces),
                        (tgt.vertices @ Rt.T, tgt.faces))
    h = np.ptp(tgt.vertices[:, 1])
    assert np.linalg.norm(b.vertices - a.vertices @ Rt.T, axis=1).mean() < 1e-4 * h
