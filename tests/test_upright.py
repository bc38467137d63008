"""Undoing the source's global motion (sfpt_warp.upright): the fit, the fraction, redoing it on the
target's parts, and the network's transfer becoming equivariant to a whole-body rotation (the API
path with it on = SFPT.transfer: tests/test_transfer_api.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from _transfer_meshes import anny_characters, seeded_model, save_weights
from sfpt_warp.batch import collate_meshes
from sfpt_warp.model import SFPT, quaternion_to_matrix, with_optional_state
from sfpt_warp.reference import lbs as lbs_reference
from sfpt_warp.transfer import load_model
from sfpt_warp.upright import global_motion, undo_fraction, vertex_centroid


def _rot(axis, deg):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    th = math.radians(deg)
    S = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(th) * S + (1 - math.cos(th)) * S @ S


def _move(x, R, c, d):
    """Rows x ↦ R (x − c) + c + d."""
    return (x - c) @ R.T + c + d


@pytest.fixture(scope="module")
def chars():
    return anny_characters()


@pytest.mark.parametrize("deg", [0.0, 30.0, 95.0, 180.0])
@pytest.mark.parametrize("shape", ["body", "planar"])
def test_fit_recovers_a_rigid_motion_and_undo_inverts_it(chars, deg, shape):
    """A rigidly moved mesh (any angle, 180° included; a flat mesh too): the fitted angle is the
    true one, and with the fraction 1 undoing the motion gives the rest back (float64 oracle)."""
    sv = chars[0].astype(np.float64)
    if shape == "planar":
        sv = sv.copy()
        sv[:, 2] = 0.0
    c = sv.mean(0)
    R, d = _rot([0.3, -1.0, 0.5], deg), np.array([0.1, -0.4, 0.25])
    posed = _move(sv, R, c, d)
    x, y = torch.tensor(sv)[None], torch.tensor(posed)[None]
    mask = torch.ones(1, len(sv))
    m = global_motion(x, y, None, 0.0, 0.0)  # a hard step at 0°: every motion is undone in full
    assert abs(math.degrees(float(m.angle[0])) - deg) < 1e-6
    assert float(m.fraction[0]) == 1.0
    if 0 < deg < 180:  # at 180° the rotation, not its axis sign, is what is determined
        np.testing.assert_allclose(m.rot[0].numpy(), R, atol=1e-9)
    np.testing.assert_allclose(m.shift[0].numpy(), d, atol=1e-9)
    np.testing.assert_allclose(m.undo_points(y, mask)[0].numpy(), sv, atol=1e-9)


def test_padding_is_ignored_and_stays_zero(chars):
    """A padded batch: the padded rows change neither the fit nor stay anything but zero."""
    sv = chars[0].astype(np.float64)
    R, d = _rot([1, 0, 0], 90), np.array([0.0, -0.3, 0.2])
    posed = _move(sv, R, sv.mean(0), d)
    n = len(sv)
    x = torch.zeros(1, n + 7, 3, dtype=torch.float64)
    y = torch.zeros_like(x)
    x[0, :n], y[0, :n] = torch.tensor(sv), torch.tensor(posed)
    y[0, n:] = 5.0  # garbage in the padding
    mask = (torch.arange(n + 7) < n)[None].double()
    m = global_motion(x, y, torch.tensor([n]), 0.0, 0.0)
    assert abs(math.degrees(float(m.angle[0])) - 90) < 1e-6
    out = m.undo_points(y, mask)[0]
    np.testing.assert_allclose(out[:n].numpy(), sv, atol=1e-9)
    assert float(out[n:].abs().max()) == 0.0


def test_fraction_is_smooth_and_partial_motion_is_a_fraction_of_the_angle(chars):
    a = torch.deg2rad(torch.tensor([0.0, 39.9, 40.0, 50.0, 60.0, 70.0, 80.0, 120.0], dtype=torch.float64))
    f = undo_fraction(a, 40, 80)
    np.testing.assert_allclose(f.numpy(), [0, 0, 0, 0.15625, 0.5, 0.84375, 1, 1], atol=1e-12)
    np.testing.assert_array_equal(undo_fraction(a, 60, 60).numpy(), [0, 0, 0, 0, 1, 1, 1, 1])
    # 60° about z with undoing from 40° to 80°: half of it (30°) and half the shift are undone
    sv = chars[0].astype(np.float64)
    c = sv.mean(0)
    posed = _move(sv, _rot([0, 0, 1], 60), c, np.array([0.2, 0.0, 0.0]))
    m = global_motion(torch.tensor(sv)[None], torch.tensor(posed)[None], None, 40, 80)
    assert float(m.fraction[0]) == pytest.approx(0.5)
    np.testing.assert_allclose(m.rot[0].numpy(), _rot([0, 0, 1], 30), atol=1e-9)
    np.testing.assert_allclose(m.shift[0].numpy(), [0.1, 0, 0], atol=1e-9)


def test_redone_parts_move_the_lbs_result_rigidly():
    """LBS with the redone part transforms = the LBS result moved by the motion about the pivot."""
    g = torch.Generator().manual_seed(0)
    B, N, K = 2, 50, 5
    v = torch.randn(B, N, 3, generator=g, dtype=torch.float64)
    W = torch.softmax(3 * torch.randn(B, N, K, generator=g, dtype=torch.float64), -1)
    C = torch.randn(B, K, 3, generator=g, dtype=torch.float64)
    q = torch.nn.functional.normalize(torch.randn(B, K, 4, generator=g, dtype=torch.float64), dim=-1)
    t = 0.1 * torch.randn(B, K, 3, generator=g, dtype=torch.float64)
    x, y = torch.randn(B, N, 3, generator=g, dtype=torch.float64), None
    R = torch.tensor(np.stack([_rot([1, 2, 3], 70), _rot([0, 1, 0], 180)]))
    y = torch.einsum("bij,bnj->bni", R, x) + torch.tensor([[0.0, 0.1, 0.0], [0.3, 0.0, -0.2]])[:, None]
    m = global_motion(x, y, None, 0.0, 0.0)
    pivot = vertex_centroid(v)
    torch.testing.assert_close(pivot, v.mean(1), atol=1e-12, rtol=0)
    q2, t2 = m.redo_transforms(q, t, C, pivot)
    before = lbs_reference(v, W, C, q, t)
    after = lbs_reference(v, W, C, q2, t2)
    expect = torch.einsum("bij,bnj->bni", m.rot, before - pivot[:, None]) + pivot[:, None] + m.shift[:, None]
    torch.testing.assert_close(after, expect, atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(quaternion_to_matrix(q2), m.rot[:, None] @ quaternion_to_matrix(q), atol=1e-12, rtol=0)


@pytest.fixture(scope="module")
def upright_model(chars):
    sv, sp, sf, tv, tf = chars
    m = seeded_model(0, calibrate=[(sv, sf), (sp, sf), (tv, tf)])
    m.upright_setting = (0.0, 0.0)
    return m


def test_transfer_is_equivariant_to_a_whole_body_rotation_when_fully_undone(chars, upright_model, device):
    """With the motion fully undone (hard step at 1°), turning the posed source as a whole (here
    by 90° about x: lying down) turns the prediction the same way about the target's centroid, the
    source centroid's displacement carried over; without it, the network's answer is not turned."""
    sv, sp, sf, tv, tf = chars
    m = upright_model.to(device)
    src, tgt = collate_meshes([(sv, sf)], device), collate_meshes([(tv, tf)], device)
    G, c = _rot([1, 0, 0], 90), sp.mean(0)
    lying = _move(sp.astype(np.float64), G, c, np.array([0.0, -0.3, 0.1])).astype(np.float32)

    def run(pose, setting):
        m.upright_setting = setting
        with torch.no_grad():
            return m.transfer(src, collate_meshes([(pose, sf)], device), tgt).tgt_pred[0].double().cpu().numpy()

    a, b = run(sp, (1.0, 1.0)), run(lying, (1.0, 1.0))
    ct = tv.astype(np.float64).mean(0)
    # the source centroid's motion, rest → posed and rest → lying
    d_a, d_b = sp.mean(0) - sv.mean(0), lying.mean(0) - sv.mean(0)
    expect = _move(a - d_a, G, ct, d_b)  # un-shift a, turn about the target centroid, shift like the source
    err = np.abs(b - expect).max()
    assert err < 2e-4, err
    off = run(lying, (0.0, 0.0))
    assert np.abs(off - expect).max() > 10 * err + 1e-3  # the plain network is not equivariant
    m.upright_setting = (0.0, 0.0)
    m.to("cpu")


def test_setting_is_validated_saved_and_defaults_off(tmp_path):
    m = SFPT()
    assert m.upright_setting == (0.0, 0.0)
    for bad in [(50, 40), (-1, 10), (10, 200)]:
        with pytest.raises(ValueError, match="upright"):
            m.upright_setting = bad
    m.upright_setting = (40, 80)
    path = tmp_path / "w.safetensors"
    save_weights(m, path)
    assert load_model(path).upright_setting == (40.0, 80.0)
    state = {k: v for k, v in m.state_dict().items() if k != "upright"}  # weights from before the option
    m2 = SFPT()
    m2.load_state_dict(with_optional_state(state))
    assert m2.upright_setting == (0.0, 0.0)
