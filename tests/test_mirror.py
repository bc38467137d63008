"""Test-time mirror augmentation (sfpt_warp.mirror): the mirror of meshes and rigid motions, the
part matching, the part-by-part average (hand-made cases, 180°, re-centring) and the whole
transfer's left-right equivariance, on every device."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from sfpt_warp.batch import collate_meshes
from sfpt_warp.demo import ASSETS_DIR
from sfpt_warp.mesh import load_mesh
from sfpt_warp.mirror import (average_parts, match_parts, mirror_mesh_batch, mirror_points, mirror_quats)
from sfpt_warp.model import OPS, quaternion_to_matrix
from sfpt_warp.transfer import PoseTransfer

pytestmark = pytest.mark.filterwarnings("ignore::sfpt_warp.transfer.TransferWarning")
S = torch.diag(torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64))


def _unit(q):
    return q / q.norm(dim=-1, keepdim=True)


def _axis_angle(axis, deg):
    a = torch.as_tensor(axis, dtype=torch.float64)
    a = a / a.norm()
    h = math.radians(deg) / 2
    return torch.cat([a * math.sin(h), torch.tensor([math.cos(h)], dtype=torch.float64)])


def test_mirrored_quaternion_is_the_mirrored_rotation(device):
    """quat(S R S) = mirror_quats(q) for S = diag(−1, 1, 1), xyzw, on random rotations."""
    q = _unit(torch.randn(64, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(0))).to(device)
    R = quaternion_to_matrix(q)
    Sd = S.to(device)
    torch.testing.assert_close(quaternion_to_matrix(mirror_quats(q)), Sd @ R @ Sd, atol=1e-12, rtol=0)
    p = torch.randn(5, 3, dtype=torch.float64, device=device)
    assert torch.equal(mirror_points(mirror_points(p)), p) and torch.equal(mirror_points(p)[:, 1:], p[:, 1:])
    x = np.arange(6.0).reshape(2, 3)
    assert np.array_equal(mirror_points(x), x * [-1, 1, 1])


def test_mirrored_batch_equals_the_mirrored_mesh_collated(device):
    """mirror_mesh_batch(collate(v, f)) = collate(S v, reversed f): vertices, outward normals,
    faces, edges and the EdgeConv graph."""
    m = load_mesh(ASSETS_DIR / "target_child.ply")
    a = mirror_mesh_batch(collate_meshes([(m.vertices, m.faces)], device))
    b = collate_meshes([(m.vertices * [-1.0, 1.0, 1.0], m.faces[:, ::-1].copy())], device)
    for k in ("verts", "normals", "faces", "edges", "nbr_dst", "nbr_src", "mask", "n_verts"):
        torch.testing.assert_close(getattr(a, k), getattr(b, k), atol=1e-6, rtol=0, msg=k)


def test_match_parts_recovers_a_permutation():
    g = torch.Generator().manual_seed(1)
    W = torch.softmax(4 * torch.randn(2, 300, 12, generator=g), -1)
    perm = torch.stack([torch.randperm(12, generator=g) for _ in range(2)])
    Wm = torch.empty_like(W)
    for b in range(2):
        Wm[b][:, perm[b]] = W[b]  # mirrored part perm[b, k] carries direct part k
    assert torch.equal(match_parts(W, Wm), perm)


def _case(device, K=3, N=200, T=2, seed=2):
    g = torch.Generator().manual_seed(seed)
    V = torch.randn(1, N, 3, dtype=torch.float64, generator=g)
    W = torch.softmax(3 * torch.randn(1, N, K, dtype=torch.float64, generator=g), -1)
    q = _unit(torch.randn(1, T, K, 4, dtype=torch.float64, generator=g))
    t = 0.1 * torch.randn(1, T, K, 3, dtype=torch.float64, generator=g)
    V, W, q, t = (x.to(device) for x in (V, W, q, t))
    return V, W, OPS.part_centroids(V, W), q, t


def test_average_of_a_prediction_with_its_permuted_copy_is_itself(device):
    """The same parts (in another order, centres written elsewhere) give back the prediction."""
    V, W, C, q, t = _case(device)
    perm = torch.tensor([2, 0, 1], device=device)
    inv = torch.argsort(perm)
    C_shift = C + 0.3  # the same rigid motions written about other centres
    t_shift = t + torch.einsum("btkij,bkj->btki", quaternion_to_matrix(q), C_shift - C) - (C_shift - C)
    w, c, qa, ta = average_parts(V, W, C, q, t, W[..., inv], C_shift[:, inv], -q[:, :, inv], t_shift[:, :, inv])
    torch.testing.assert_close(w, W, atol=1e-12, rtol=0)
    torch.testing.assert_close(c, C, atol=1e-12, rtol=0)
    torch.testing.assert_close(qa, q, atol=1e-12, rtol=0)  # −q is the same rotation: signs aligned
    torch.testing.assert_close(ta, t, atol=1e-12, rtol=0)
    pose = OPS.lbs(V, W, C, q[:, 0], t[:, 0])
    torch.testing.assert_close(OPS.lbs(V, w, c, qa[:, 0], ta[:, 0]), pose, atol=1e-12, rtol=0)


def test_average_of_two_motions_is_halfway(device):
    """Same weights, rotations 0° and 60° about z about one centre -> 30°; translations a and b
    with the same rotation -> (a + b) / 2; +90° and −90° -> identity; 180° apart stays finite."""
    V, W, C, _, _ = _case(device, K=3, T=1)
    ident = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64, device=device)
    z60, z30 = _axis_angle([0, 0, 1], 60).to(device), _axis_angle([0, 0, 1], 30).to(device)
    x90, xm90 = _axis_angle([1, 0, 0], 90).to(device), _axis_angle([1, 0, 0], -90).to(device)
    y180 = _axis_angle([0, 1, 0], 180).to(device)
    q1 = torch.stack([ident, x90, ident])[None, None]
    q2 = torch.stack([z60, xm90, y180])[None, None]
    t1 = torch.zeros(1, 1, 3, 3, dtype=torch.float64, device=device)
    t2 = t1.clone()
    t1[..., 0, :] = torch.tensor([0.2, 0.0, 0.0], dtype=torch.float64)
    t2[..., 0, :] = torch.tensor([0.0, 0.4, 0.0], dtype=torch.float64)
    _, c, qa, ta = average_parts(V, W, C, q1, t1, W, C, q2, t2)
    torch.testing.assert_close(c, C, atol=1e-12, rtol=0)
    torch.testing.assert_close(qa[0, 0, 0], z30, atol=1e-12, rtol=0)
    torch.testing.assert_close(qa[0, 0, 1], ident, atol=1e-12, rtol=0)
    assert torch.isfinite(qa).all() and torch.allclose(qa.norm(dim=-1), torch.ones_like(qa[..., 0]))
    # part 0: two rotations about its own centre plus translations: the halfway motion moves
    # the centre by (t1 + t2) / 2
    torch.testing.assert_close(ta[0, 0, 0], torch.tensor([0.1, 0.2, 0.0], dtype=torch.float64, device=device),
                               atol=1e-12, rtol=0)


def _mirrored(x):
    v, f = x
    return v * np.array([-1.0, 1.0, 1.0]), f[:, ::-1].copy()


def test_mirror_averaged_transfer_is_left_right_equivariant(device):
    """Transferring the mirrored pair gives the mirror image of the transfer (the average is
    symmetric in its two runs); the network alone is not exactly symmetric, and the averaged
    result is a proper K-part LBS of its own weights and transforms."""
    rest, pose, tgt = (load_mesh(ASSETS_DIR / n) for n in ("source_rest.ply", "source_wave.ply", "target_child.ply"))
    R, P, T = ((m.vertices, m.faces) for m in (rest, pose, tgt))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pt = PoseTransfer.from_pretrained(device=device, cache=0, mirror=True)
        a = pt.transfer(R, P, T)
        b = pt.transfer(_mirrored(R), _mirrored(P), _mirrored(T))
        pt.mirror = False
        c = pt.transfer(R, P, T)
        d = pt.transfer(_mirrored(R), _mirrored(P), _mirrored(T))
    h = np.ptp(tgt.vertices[:, 1])
    assert np.abs(b.vertices * [-1, 1, 1] - a.vertices).max() < 1e-4 * h
    assert np.abs(d.vertices * [-1, 1, 1] - c.vertices).max() > 1e-3 * h  # not symmetric alone
    assert np.abs(a.vertices - c.vertices).max() > 1e-3 * h  # the average moved the result
    np.testing.assert_allclose(a.weights.sum(1), 1.0, atol=1e-5)
    lbs = np.einsum("nk,nkj->nj", a.network_weights.astype(np.float64),
                    np.einsum("kij,nkj->nki", a.rotations, a.network_vertices[:, None] - a.centres)
                    + a.centres + a.translations)
    np.testing.assert_allclose(lbs, a.network_posed, atol=1e-5)


def test_mirror_rest_halves_are_cached_too():
    """With mirror=True each mesh keeps two rest halves (its own and its mirror image's): a
    repeated transfer runs no skinning and equals an uncached one exactly."""
    rest, pose, tgt = (load_mesh(ASSETS_DIR / n) for n in ("source_rest.ply", "source_wave.ply", "target_child.ply"))
    lunge = load_mesh(ASSETS_DIR / "source_lunge.ply")
    R, T = (rest.vertices, rest.faces), (tgt.vertices, tgt.faces)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pt = PoseTransfer.from_pretrained(device="cpu", mirror=True, cache=2)
        pt.transfer(R, (pose.vertices, pose.faces), T)
        assert len(pt._halves) == 4  # 2 meshes x (direct, mirrored), within 2 x cache
        calls = []
        skin = type(pt.model.skinning)
        real = skin.forward
        try:
            skin.forward = lambda self, *a, **k: calls.append(1) or real(self, *a, **k)
            again = pt.transfer(R, (lunge.vertices, lunge.faces), T)
        finally:
            skin.forward = real
        fresh = PoseTransfer(pt.model, "cpu", mirror=True, cache=0).transfer(R, (lunge.vertices, lunge.faces), T)
    assert calls == []
    np.testing.assert_array_equal(again.vertices, fresh.vertices)


def test_mirror_average_of_a_sequence_equals_its_frames_one_by_one():
    """T frames share the target's weights and part matching; each frame's transforms are
    averaged on their own: a 2-frame sequence equals the two single transfers."""
    from sfpt_warp.motion import transfer_sequence

    rest, tgt = (load_mesh(ASSETS_DIR / n) for n in ("source_rest.ply", "target_child.ply"))
    poses = [load_mesh(ASSETS_DIR / n).vertices for n in ("source_wave.ply", "source_lunge.ply")]
    R, T = (rest.vertices, rest.faces), (tgt.vertices, tgt.faces)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pt = PoseTransfer.from_pretrained(device="cpu", mirror=True)
        seq = transfer_sequence(pt, R, poses, T)
        singles = [pt.transfer(R, p, T) for p in poses]
    for i, s in enumerate(singles):
        np.testing.assert_allclose(seq.vertices[i], s.vertices, atol=1e-5)
    np.testing.assert_allclose(seq.weights, singles[0].weights, atol=1e-6)
