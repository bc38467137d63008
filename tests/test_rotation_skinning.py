"""Rotation-blend skinning and the LBS collapse measure (``sfpt_warp.rotation_skinning``): float64
references and hand-made cases (a rigid part, one shared rotation, the 180° twist that collapses
LBS, quaternion signs), on every device; the API's switch and its collapse warning with the
shipped network on the bundled characters."""

from __future__ import annotations

import warnings
from dataclasses import replace

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from sfpt_warp.halves import lbs_frames
from sfpt_warp.rotation_skinning import COLLAPSED_BELOW, collapse_share, lbs_shrink, rotation_blend_frames


def _case(device, seed=0, n=60, k=5):
    g = torch.Generator().manual_seed(seed)
    f64 = dict(dtype=torch.float64)
    v = torch.randn(n, 3, generator=g, **f64)
    w = torch.softmax(2 * torch.randn(n, k, generator=g, **f64), 1)
    c = torch.randn(k, 3, generator=g, **f64)
    t = 0.3 * torch.randn(2, k, 3, generator=g, **f64)
    return v.to(device), w.to(device), c.to(device), t.to(device)


def _quats(rotvecs, device):
    return torch.as_tensor(Rotation.from_rotvec(np.reshape(rotvecs, (-1, 3))).as_quat(),
                           dtype=torch.float64).reshape(*np.shape(rotvecs)[:-1], 4).to(device)


def test_equals_lbs_where_a_vertex_s_parts_share_a_rotation(device):
    """One rotation for every part in each frame (different translations): exactly LBS; and a
    vertex on one part alone moves rigidly with it whatever the other parts do."""
    v, w, c, t = _case(device)
    q = _quats(np.repeat([[[0.2, 0.9, -0.4]], [[1.5, 0.0, 0.3]]], 5, axis=1), device)  # (2, 5, 4)
    np.testing.assert_allclose(rotation_blend_frames(v, w, c, q, t).cpu(), lbs_frames(v, w, c, q, t).cpu(),
                               atol=1e-12)
    one = torch.zeros_like(w)
    one[:, 2] = 1.0
    q = _quats(np.random.default_rng(1).normal(size=(2, 5, 3)), device)
    R = Rotation.from_quat(q[:, 2].cpu().numpy()).as_matrix()
    rigid = np.einsum("tij,nj->tni", R, (v - c[2]).cpu().numpy()) + (c[2] + t[:, None, 2]).cpu().numpy()
    np.testing.assert_allclose(rotation_blend_frames(v, one, c, q, t).cpu(), rigid, atol=1e-12)
    np.testing.assert_allclose(lbs_shrink(one, q).cpu(), 1.0, atol=1e-12)
    np.testing.assert_array_equal(collapse_share(one, q).cpu(), 0.0)  # no vertex can collapse: none measured


def test_a_180_degree_twist_collapses_lbs_but_not_the_rotation_blend(device):
    """A bar along x in two parts, the right one twisted 180° about x: LBS puts the vertices
    blended 50 / 50 onto the axis (shrink 0); the rotation blend turns them 90° about x about
    their pivot and keeps their distance to it."""
    f64 = dict(dtype=torch.float64, device=device)
    v = torch.tensor([[0.0, 0.3, 0.0], [0.0, 0.0, 0.3], [0.0, -0.2, 0.1]], **f64)
    w = torch.tensor([[0.5, 0.5]] * 3, **f64)
    c = torch.tensor([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]], **f64)
    q = torch.tensor([[[0.0, 0.0, 0.0, 1.0], [1.0, 0.0, 0.0, 0.0]]], **f64)  # identity, 180° about x
    t = torch.zeros(1, 2, 3, **f64)
    lbs = lbs_frames(v, w, c, q, t)[0]
    np.testing.assert_allclose(lbs[:, 1:].cpu(), 0.0, atol=1e-12)  # on the axis
    np.testing.assert_allclose(lbs_shrink(w, q).cpu(), 0.0, atol=1e-12)
    np.testing.assert_allclose(collapse_share(w, q).cpu(), [1.0])
    out = rotation_blend_frames(v, w, c, q, t)[0]
    turn = Rotation.from_euler("x", 90, degrees=True).as_matrix()
    np.testing.assert_allclose(out.cpu(), v.cpu().numpy() @ turn.T, atol=1e-12)  # pivot (0, 0, 0) stays


def test_quaternion_signs_do_not_matter_and_rows_stay_rigid(device):
    """q and −q are one rotation: flipping some parts' signs changes nothing; the result's
    distances to the pivots are the rest's (the vertices' offsets are only turned)."""
    v, w, c, t = _case(device, seed=3)
    q = _quats(np.random.default_rng(2).normal(size=(2, 5, 3)) * 1.5, device)
    flip = torch.tensor([1.0, -1.0, 1.0, -1.0, -1.0], dtype=torch.float64, device=device)[None, :, None]
    a, b = rotation_blend_frames(v, w, c, q, t), rotation_blend_frames(v, w, c, q * flip, t)
    np.testing.assert_allclose(a.cpu(), b.cpu(), atol=1e-12)
    pivots = w @ c
    moved = lbs_frames(pivots, w, c, q, t)
    np.testing.assert_allclose((a - moved).norm(dim=-1).cpu(), (v - pivots).norm(dim=-1).expand(2, -1).cpu(),
                               atol=1e-12)
    s = lbs_shrink(w, q).cpu().numpy()
    assert s.shape == (2, 60) and (s >= 0).all() and (s <= 1 + 1e-12).all()
    np.testing.assert_allclose(collapse_share(w, q).cpu(), (s < COLLAPSED_BELOW).mean(1))


@pytest.fixture(scope="module")
def bundled():
    from sfpt_warp.demo import ASSETS_DIR
    from sfpt_warp.transfer import PoseTransfer

    pt = PoseTransfer.from_pretrained(device="cpu", precision="float32")
    return pt, ASSETS_DIR


def test_api_switch_and_collapse_warning(bundled):
    """PoseTransfer(skinning=...): a bad value is an InputError; the bundled wave onto the child
    warns of no collapse and poses it by the rotation blend within 2 % of its height of LBS (the
    network's parts mostly agree); the same prediction with every other part spun 180° warns,
    and the rotation blend keeps those vertices from collapsing."""
    from sfpt_warp.errors import InputError
    from sfpt_warp.transfer import PoseTransfer, TransferWarning, _warn_collapse

    pt, assets = bundled
    with pytest.raises(InputError, match="skinning"):
        PoseTransfer(pt.model, "cpu", skinning="dual-quaternion")
    files = assets / "source_rest.ply", assets / "source_wave.ply", assets / "target_child.ply"
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        src, tgt, _, pred, _ = pt.run(files[0], [files[1]], files[2])
    assert not [w for w in seen if "collapses" in str(w.message)]  # an ordinary pose
    h = float(np.ptp(tgt.net.vertices[:, 1]))
    linear = pt.pose(tgt, pred)[1]
    pt.skinning = "rotation"
    try:
        rotated = pt.pose(tgt, pred)[1]
    finally:
        pt.skinning = "linear"
    gap = np.linalg.norm(rotated - linear, axis=-1) / h
    assert 0 < gap.mean() < 0.02, gap.mean()

    # every other part spun 180° about +Y: LBS collapses what neighbours of the two kinds share
    q = pred.quats.clone()
    q[:, ::2] = torch.tensor([0.0, 1.0, 0.0, 0.0], dtype=q.dtype)
    spun = replace(pred, quats=q)
    with pytest.warns(TransferWarning, match="linear blend skinning collapses"):
        _warn_collapse(spun, tgt)
    share = float(collapse_share(pred.weights, q)[0])
    assert share >= 0.05, share
    s = lbs_shrink(pred.weights, q)[0] < COLLAPSED_BELOW
    verts = torch.as_tensor(tgt.net.vertices, dtype=q.dtype)
    pivots = pred.weights.to(q.dtype) @ pred.centres
    moved = rotation_blend_frames(verts, pred.weights, pred.centres, q, pred.translations)[0]
    lbs = lbs_frames(verts, pred.weights, pred.centres, q, pred.translations)[0]
    moved_p = lbs_frames(pivots, pred.weights, pred.centres, q, pred.translations)[0]
    keep = (moved - moved_p).norm(dim=-1)[s] / (verts - pivots).norm(dim=-1)[s]
    squash = (lbs - moved_p).norm(dim=-1)[s] / (verts - pivots).norm(dim=-1)[s]
    np.testing.assert_allclose(keep.numpy(), 1.0, atol=1e-5)  # float32
    assert float(squash.median()) < 0.6, float(squash.median())


def test_real_clip_that_spins_a_head_round(shared_dir, bundled):
    """RobotExpressive's Dance onto Quaternius' Platformer character (real files): in frame 22
    the robot's head turns 180°; the transfer warns for that frame only (of 20 and 22), LBS
    collapses ≥ 5 % of the network mesh there (none in frame 20) and flattens those vertices, and
    the rotation blend (what --skinning rotation writes) keeps their thickness."""
    from sfpt_warp.inputs import clip_frames
    from sfpt_warp.transfer import TransferWarning

    pt, _ = bundled
    chars = shared_dir / "data" / "characters"
    src, tgt = chars / "singles" / "RobotExpressive.glb", chars / "quaternius" / "misc" / "Platformer_Character.glb"
    if not (src.is_file() and tgt.is_file()):
        pytest.skip("RobotExpressive / Platformer_Character not in the shared folder")
    frames, _, _ = clip_frames(src, 10, "Dance")
    with pytest.warns(TransferWarning, match=r"collapses .* in frame 1 of 2"):
        _, t, _, pred, _ = pt.run(src, [frames[20], frames[22]], tgt)
    share = collapse_share(pred.weights, pred.quats).numpy()
    assert share[0] == 0 and share[1] >= 0.05, share
    verts = torch.as_tensor(t.net.vertices, dtype=pred.quats.dtype)
    s = lbs_shrink(pred.weights, pred.quats)[1] < COLLAPSED_BELOW
    rot = rotation_blend_frames(verts, pred.weights, pred.centres, pred.quats, pred.translations)[1]
    lbs = lbs_frames(verts, pred.weights, pred.centres, pred.quats, pred.translations)[1]
    pivots = pred.weights.to(verts.dtype) @ pred.centres
    moved = lbs_frames(pivots, pred.weights, pred.centres, pred.quats, pred.translations)[1]
    size = (verts - pivots).norm(dim=-1)[s]
    np.testing.assert_allclose(((rot - moved).norm(dim=-1)[s] / size).numpy(), 1.0, atol=1e-4)
    # the collapsed vertices as a cloud: LBS flattens it (its thinnest principal extent less than
    # half the rest's), the rotation blend keeps its thickness
    def extents(x):
        return torch.linalg.svdvals(x[s] - x[s].mean(0)).numpy()

    e0, e_lin, e_rot = extents(verts), extents(lbs), extents(rot)
    assert e_lin[2] < 0.5 * e0[2] and e_rot[2] > 0.8 * e0[2], (e0, e_lin, e_rot)


def test_long_clips_in_chunks_equal_frame_by_frame():
    """70 frames (two chunks of the blend, two of the shrink): each frame as if alone."""
    v, w, c, _ = _case("cpu", seed=5)
    rng = np.random.default_rng(4)
    q = _quats(rng.normal(size=(70, 5, 3)), "cpu")
    t = torch.as_tensor(rng.normal(scale=0.1, size=(70, 5, 3)))
    both, shrink = rotation_blend_frames(v, w, c, q, t), lbs_shrink(w, q)
    for i in (0, 63, 64, 69):
        np.testing.assert_allclose(both[i], rotation_blend_frames(v, w, c, q[i:i + 1], t[i:i + 1])[0], atol=1e-12)
        np.testing.assert_allclose(shrink[i], lbs_shrink(w, q[i:i + 1])[0], atol=1e-12)
