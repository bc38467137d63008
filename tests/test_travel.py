"""Root travel (sfpt_warp.travel): a source walking across the floor is transferred in place and the
walk put back on the target, scaled by the hip heights; in-place sources are untouched."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from sfpt_warp.demo import ASSETS_DIR
from sfpt_warp.mesh import load_mesh
from sfpt_warp.transfer import PoseTransfer
from sfpt_warp.travel import FREE_RADIUS, FULL_RADIUS, MAX_RATIO, hip_heights, travel_scale, travel_shift


def _rot_y(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def test_travel_shift_is_taken_off_between_the_radii_and_all_of_it_beyond():
    """Hand-made: a posed copy moved by (0.3, 0.5, 0.4) (horizontally 0.5, beyond the full radius)
    is taken off whole; within the free radius nothing; between, the smoothstep's share; padded
    rows ignored; the share is continuous at both radii; a source lying down keeps its offset."""
    g = torch.Generator().manual_seed(0)
    rest = torch.rand(1, 50, 3, generator=g, dtype=torch.float64)
    far = rest + torch.tensor([0.3, 0.5, 0.4], dtype=torch.float64)
    near = rest + torch.tensor([0.1, 0.9, -0.1], dtype=torch.float64)  # 0.14 horizontally
    mid_r = 0.5 * (FREE_RADIUS + FULL_RADIUS)
    mid = rest + torch.tensor([mid_r, 0.0, 0.0], dtype=torch.float64)
    s = travel_shift(rest, torch.cat([far, near, mid]))
    tol = dict(rtol=0, atol=1e-7)  # the centroid kernel's ε = 1e-6
    torch.testing.assert_close(s[0], torch.tensor([0.3, 0.0, 0.4], dtype=torch.float64), **tol)
    assert torch.equal(s[1], torch.zeros(3, dtype=torch.float64))
    torch.testing.assert_close(s[2], torch.tensor([0.5 * mid_r, 0.0, 0.0], dtype=torch.float64), **tol)
    assert torch.equal(travel_shift(rest, rest), torch.zeros(1, 3, dtype=torch.float64))
    # padded: rows beyond n_verts (here far away) do not count
    pad = torch.cat([far, torch.full((1, 10, 3), 50.0, dtype=torch.float64)], 1)
    rest_pad = torch.cat([rest, torch.zeros(1, 10, 3, dtype=torch.float64)], 1)
    torch.testing.assert_close(travel_shift(rest_pad, pad, torch.tensor([50])), s[:1], **tol)
    # continuous at both radii (an animation crossing them does not jump)
    for r, want in ((FREE_RADIUS, 0.0), (FULL_RADIUS, FULL_RADIUS)):
        got = [travel_shift(rest, rest + torch.tensor([r + e, 0.0, 0.0], dtype=torch.float64))[0, 0].item()
               for e in (-1e-5, 1e-5)]
        assert abs(got[0] - want) < 1e-4 and abs(got[1] - want) < 1e-4, (r, got)
    # a source lying down (turned 90° as a whole) moved as far: its displacement is the fall's,
    # part of the pose, and stays; turned 45°, half-way between the upright angles (30°, 60°)
    for deg, share in ((90.0, 0.0), (45.0, 0.5)):
        c, s_ = math.cos(math.radians(deg)), math.sin(math.radians(deg))
        Rx = torch.tensor([[1.0, 0, 0], [0, c, -s_], [0, s_, c]], dtype=torch.float64)
        c0 = rest.mean(1, keepdim=True)
        lying = (rest - c0) @ Rx.T + c0 + torch.tensor([0.3, 0.0, 0.4], dtype=torch.float64)
        torch.testing.assert_close(travel_shift(rest, lying)[0],
                                   share * torch.tensor([0.3, 0.0, 0.4], dtype=torch.float64), **tol)
    with pytest.raises(ValueError, match="radii"):
        travel_shift(rest, far, start=0.3, full=0.3)


def test_travel_scale_is_the_ratio_of_hip_heights_with_its_guards():
    """Two hand-made 'bodies' (floor at y = −0.5): the part nearest the source's vertex mean is
    the hip; the scale is the target's hip height over the source's; lying flat → 1; clipped."""
    rest = torch.tensor([[[0.0, -0.5, 0.0], [0.0, 0.5, 0.0], [0.1, -0.5, 0.0], [0.1, 0.5, 0.0]]],
                        dtype=torch.float64)  # vertex mean (0.05, 0, 0)
    src_c = torch.tensor([[[0.05, 0.0, 0.0], [0.5, 0.45, 0.6], [0.5, -0.45, 0.6]]], dtype=torch.float64)
    tgt_c = torch.tensor([[[0.0, -0.2, 0.0], [0.5, 0.45, 0.6], [0.5, -0.45, 0.6]]], dtype=torch.float64)
    part = torch.tensor([0])
    torch.testing.assert_close(hip_heights(rest, None, src_c, part), torch.tensor([0.5], dtype=torch.float64))
    torch.testing.assert_close(travel_scale(rest, None, src_c, rest, None, tgt_c),
                               torch.tensor([0.3 / 0.5], dtype=torch.float64))
    flat = tgt_c.clone()
    flat[0, 0, 1] = -0.48  # hip 0.02 above the floor: no stride ratio, height scaling
    assert travel_scale(rest, None, src_c, rest, None, flat).item() == 1.0
    low = src_c.clone()
    low[0, 0, 1] = -0.44  # source hip 0.06, target 0.3: 5×, clipped
    assert travel_scale(rest, None, low, rest, None, tgt_c).item() == MAX_RATIO
    # padded target rows (here far below) do not move its floor
    rest_pad = torch.cat([rest, torch.full((1, 3, 3), -9.0, dtype=torch.float64)], 1)
    torch.testing.assert_close(travel_scale(rest, None, src_c, rest_pad, torch.tensor([4]), tgt_c),
                               torch.tensor([0.6], dtype=torch.float64))


def _meshes(target="target_child.ply"):
    rest, pose, tgt = (load_mesh(ASSETS_DIR / n) for n in ("source_rest.ply", "source_wave.ply", target))
    # the pose with its own small horizontal offset removed: moved by D it is D off its rest place
    off = pose.vertices.mean(0) - rest.vertices.mean(0)
    off[1] = 0.0
    return rest, pose.vertices - off, tgt


def _transfer(pt, rest, posed, tgt):
    return pt.transfer((rest.vertices, rest.faces), (posed, rest.faces), (tgt.vertices, tgt.faces))


def test_a_travelling_source_moves_the_target_rigidly_by_the_scaled_travel():
    """The source walked 1 and 2.5 heights (along a diagonal): with travel on the two results
    differ by one rigid translation along the same diagonal, |Δ| = scale × 1.5 target heights
    (scale = the hip ratio, the same for both); without it the target is distorted as well."""
    rest, posed, tgt = _meshes()
    Hs, Ht = np.ptp(rest.vertices[:, 1]), np.ptp(tgt.vertices[:, 1])
    u = np.array([0.6, 0.0, 0.8])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pt = PoseTransfer.from_pretrained(device="cpu", cache=4)
        a, b = (_transfer(pt, rest, posed + k * Hs * u, tgt).vertices for k in (1.0, 2.5))
        pt.travel = False
        a0, b0 = (_transfer(pt, rest, posed + k * Hs * u, tgt).vertices for k in (1.0, 2.5))
        home = _transfer(pt, rest, posed, tgt).vertices
    delta = (b - a).mean(0)
    assert np.abs((b - a) - delta).max() < 1e-4 * Ht  # one rigid translation
    np.testing.assert_allclose(delta / np.linalg.norm(delta), u, atol=1e-5)
    scale = np.linalg.norm(delta) / (1.5 * Ht)
    assert 0.5 < scale < 2.0, scale  # child vs adult hip heights, in each one's height
    # the pose itself: beyond the full radius the network sees the source at home, so the
    # travelled result is the pose at home, moved
    lag = np.linalg.norm(a - a.mean(0) - (home - home.mean(0)), axis=1).mean() / Ht
    lag0 = np.linalg.norm(a0 - a0.mean(0) - (home - home.mean(0)), axis=1).mean() / Ht
    spread0 = np.linalg.norm((b0 - a0) - (b0 - a0).mean(0), axis=1).mean() / Ht
    assert lag < 1e-4 and lag0 > 0.01 and spread0 > 0.01, (lag, lag0, spread0)


def test_in_place_sources_are_untouched_bitwise():
    """A pose within the free radius: travel on = off, bitwise (the shipped evaluation numbers do
    not move), for a single transfer and for a sequence."""
    from sfpt_warp.motion import transfer_sequence

    rest, posed, tgt = _meshes("target_heavy.ply")
    Hs = np.ptp(rest.vertices[:, 1])
    frames = [posed + np.array([0.0, 0.0, z * Hs]) for z in (0.0, 0.1, 0.19)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pt = PoseTransfer.from_pretrained(device="cpu", cache=4)
        on = _transfer(pt, rest, frames[2], tgt)
        seq_on = transfer_sequence(pt, (rest.vertices, rest.faces), frames, (tgt.vertices, tgt.faces))
        pt.travel = False
        off = _transfer(pt, rest, frames[2], tgt)
        seq_off = transfer_sequence(pt, (rest.vertices, rest.faces), frames, (tgt.vertices, tgt.faces))
    np.testing.assert_array_equal(on.vertices, off.vertices)
    np.testing.assert_array_equal(seq_on.vertices, seq_off.vertices)


def test_a_walk_keeps_its_direction_through_the_heading_correction_and_into_the_rig():
    """A source turned 15° (the heading correction turns it to face +Z) walks along its own
    facing: the target (facing +Z) walks along +Z; the travel is in the part translations, so the
    result's parts pose it (what the rigged GLB's animation carries), and a sequence gets it
    frame by frame."""
    from sfpt_warp.motion import transfer_sequence

    rest, posed, tgt = _meshes()
    R = _rot_y(15.0)
    Hs, Ht = np.ptp(rest.vertices[:, 1]), np.ptp(tgt.vertices[:, 1])
    facing = R @ np.array([0.0, 0.0, 1.0])
    turned = load_mesh(ASSETS_DIR / "source_rest.ply")
    turned.vertices = rest.vertices @ R.T
    frames = [posed @ R.T + k * Hs * facing for k in (0.0, 1.0, 2.0)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pt = PoseTransfer.from_pretrained(device="cpu", cache=4)
        seq = transfer_sequence(pt, (turned.vertices, turned.faces), frames, (tgt.vertices, tgt.faces))
    step = seq.vertices[2].mean(0) - seq.vertices[1].mean(0)
    assert np.linalg.norm(step) > 0.5 * Ht
    np.testing.assert_allclose(step / np.linalg.norm(step), [0.0, 0.0, 1.0], atol=0.02)
    fr = seq.frame(2)
    lbs_np = np.einsum("nk,nkj->nj", fr.network_weights.astype(np.float64),
                       np.einsum("kij,nkj->nki", fr.rotations, fr.network_vertices[:, None] - fr.centres)
                       + fr.centres + fr.translations)
    np.testing.assert_allclose(lbs_np, fr.network_posed, atol=1e-5)


def test_evaluation_method_takes_the_travel_out_too():
    """SFPTMethod(travel=True), the harness path: the case moved 1 and 2 heights gives results
    one rigid translation apart, along the travel; off, they are not."""
    from sfpt_warp.data.sample import Character, PairSample
    from sfpt_warp.evaluate.network import SFPTMethod

    rest, posed, tgt = _meshes()
    norm = lambda v: (v - 0.5 * (v.min(0) + v.max(0))) / np.ptp(v[:, 1])  # noqa: E731
    c, h = 0.5 * (rest.vertices.min(0) + rest.vertices.max(0)), np.ptp(rest.vertices[:, 1])

    def sample(k):
        s1 = (posed - c) / h + np.array([0.0, 0.0, k])
        return PairSample(src=Character("s", norm(rest.vertices).astype(np.float32), rest.faces),
                          src_posed=s1.astype(np.float32),
                          tgt=Character("t", norm(tgt.vertices).astype(np.float32), tgt.faces))

    m = SFPTMethod(device="cpu", travel=True)
    a, b = (p.verts for p in m.predict_batch([sample(1.0), sample(2.0)]))
    d = (b - a).mean(0)
    assert np.abs((b - a) - d).max() < 1e-4 and d[2] > 0.5 and abs(d[0]) < 1e-4, d
    m.travel = False
    a0, b0 = (p.verts for p in m.predict_batch([sample(1.0), sample(2.0)]))
    assert np.abs((b0 - a0) - (b0 - a0).mean(0)).max() > 1e-2


def test_cli_walks_the_target_and_no_travel_gives_the_network_the_source_as_it_is(tmp_path):
    """`sfpt transfer` with a source frame 1.5 heights from its rest place: the output equals the
    API's (travel on by default); --no-travel: the network's own answer, which differs."""
    from sfpt_warp.cli import main
    from sfpt_warp.mesh import save_mesh

    rest, posed, tgt = _meshes()
    moved = tmp_path / "walked.obj"
    save_mesh(moved, posed + np.array([0.0, 0.0, 1.5 * np.ptp(rest.vertices[:, 1])]), rest.faces)
    argv = ["transfer", "--source-rest", str(ASSETS_DIR / "source_rest.ply"), "--source-posed", str(moved),
            "--target", str(ASSETS_DIR / "target_child.ply"), "--device", "cpu"]
    assert main(argv + ["--out", str(tmp_path / "on.obj")]) == 0
    assert main(argv + ["--out", str(tmp_path / "off.obj"), "--no-travel"]) == 0
    on, off = load_mesh(tmp_path / "on.obj").vertices, load_mesh(tmp_path / "off.obj").vertices
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        api = PoseTransfer.from_pretrained(device="cpu").transfer(ASSETS_DIR / "source_rest.ply", moved,
                                                                  ASSETS_DIR / "target_child.ply")
    np.testing.assert_allclose(on, api.vertices, atol=1e-5)
    Ht = np.ptp(tgt.vertices[:, 1])
    assert on.mean(0)[2] - tgt.vertices.mean(0)[2] > 0.5 * Ht  # it walked
    spread = np.linalg.norm((on - off) - (on - off).mean(0), axis=1).mean()
    assert spread > 0.005 * Ht  # not just another placement: the network's pose differs
    # --in-place: the API's in-place result; with --no-travel it is a usage error
    assert main(argv + ["--out", str(tmp_path / "here.obj"), "--in-place"]) == 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        here = PoseTransfer.from_pretrained(device="cpu", travel="in-place").transfer(
            ASSETS_DIR / "source_rest.ply", moved, ASSETS_DIR / "target_child.ply")
    np.testing.assert_allclose(load_mesh(tmp_path / "here.obj").vertices, here.vertices, atol=1e-5)
    with pytest.raises(SystemExit) as e:
        main(argv + ["--out", str(tmp_path / "x.obj"), "--in-place", "--no-travel"])
    assert e.value.code == 2


def test_rigid_angle_is_the_upright_fit_in_plain_torch():
    """The lying-down gate's angle equals sfpt_warp.upright's Warp Procrustes fit (float64), on
    random rigid motions plus noise, padded rows included; identity → 0, 180° → π."""
    from sfpt_warp.travel import rigid_angle
    from sfpt_warp.upright import global_motion

    g = torch.Generator().manual_seed(1)
    rest = torch.rand(4, 30, 3, generator=g, dtype=torch.float64)
    axes = torch.nn.functional.normalize(torch.randn(4, 3, generator=g, dtype=torch.float64), dim=-1)
    ang = torch.tensor([0.3, 1.2, 2.5, 3.0], dtype=torch.float64)
    K = torch.zeros(4, 3, 3, dtype=torch.float64)
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -axes[:, 2], axes[:, 1], -axes[:, 0]
    K = K - K.transpose(1, 2)
    R = torch.linalg.matrix_exp(K * ang[:, None, None])
    posed = rest @ R.transpose(1, 2) + 0.01 * torch.randn(4, 30, 3, generator=g, dtype=torch.float64) + 2.0
    n = torch.tensor([30, 25, 30, 20])
    posed = posed * (torch.arange(30)[None, :, None] < n[:, None, None])
    want = global_motion(rest, posed, n, 0.0, 0.0).angle
    torch.testing.assert_close(rigid_angle(rest, posed, n), want, rtol=0, atol=1e-6)
    assert rigid_angle(rest, rest)[0].abs().item() < 1e-6
    flip = rest * torch.tensor([-1.0, 1.0, -1.0], dtype=torch.float64)  # 180° about Y
    assert abs(rigid_angle(rest, flip)[0].item() - math.pi) < 1e-6


def test_target_travel_carries_the_shift_through_both_turns():
    """Hand-made: the source's canonicalising turn Q_s = R(20°), the target's Q_t = R(−10°) (about
    +Y): a step along the source's own +Z lands along Q_tᵀ Q_s ẑ = R(30°) ẑ, scaled; no turns: the
    shift times the scale."""
    from sfpt_warp.travel import target_travel

    shift = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]], dtype=torch.float64)
    scale = torch.tensor([0.5, 2.0], dtype=torch.float64)
    qs = torch.as_tensor(np.stack([_rot_y(20.0)] * 2))
    qt = torch.as_tensor(np.stack([_rot_y(-10.0)] * 2))
    got = target_travel(shift, scale, qs, qt)
    want = (scale[:, None] * shift).numpy() @ _rot_y(30.0).T
    np.testing.assert_allclose(got.numpy(), want, atol=1e-12)
    np.testing.assert_allclose(target_travel(shift, scale).numpy(), (scale[:, None] * shift).numpy())


def test_in_place_keeps_the_pose_and_drops_the_walk():
    """travel="in-place": the pose of the travelled transfer, without the travel (the target stays
    at its rest place), equal to "keep" minus its rigid shift; `sfpt transfer --in-place` is the
    same; a bad mode is an InputError; True / False are "keep" / "off"."""
    from sfpt_warp.errors import InputError

    rest, posed, tgt = _meshes()
    Hs, Ht = np.ptp(rest.vertices[:, 1]), np.ptp(tgt.vertices[:, 1])
    walked = posed + np.array([0.0, 0.0, 2.0 * Hs])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pt = PoseTransfer.from_pretrained(device="cpu", cache=4)
        keep = _transfer(pt, rest, walked, tgt).vertices
        pt.travel = "in-place"
        here = _transfer(pt, rest, walked, tgt)
        home = _transfer(pt, rest, posed, tgt).vertices
    d = (keep - here.vertices).mean(0)
    assert np.abs(keep - here.vertices - d).max() < 1e-4 * Ht and d[2] > 1.0 * Ht  # the walk only
    np.testing.assert_allclose(here.vertices, home, atol=1e-4 * Ht)  # at its rest place
    # the rig carries the same: its part translations have no travel
    assert np.abs(here.translations).max() < 0.5
    assert PoseTransfer.from_pretrained(device="cpu", travel=True).travel == "keep"
    assert PoseTransfer.from_pretrained(device="cpu", travel=False).travel == "off"
    with pytest.raises(InputError, match="travel must be"):
        pt.travel = "drop"
