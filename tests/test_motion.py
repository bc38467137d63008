"""Temporal smoothing of part transforms (references: exact cases, 1-D angle filtering, scipy
rotations) and sequence transfer (batched = per frame, jitter on a real anny clip)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from _transfer_meshes import anny_characters, low_res, seeded_model
from sfpt_warp.errors import InputError
from sfpt_warp.evaluate.metrics import jitter
from sfpt_warp.motion import (gaussian_kernel, smooth_rotations, smooth_transforms, smooth_translations,
                              transfer_sequence)
from sfpt_warp.quaternions import align_quaternion_signs, quat_exp, quat_log
from sfpt_warp.transfer import PoseTransfer

pytestmark = pytest.mark.filterwarnings("ignore::sfpt_warp.transfer.TransferWarning")


def _angle(a, b):
    """Geodesic angle (radians) between unit quaternions (..., 4)."""
    return 2 * np.arccos(np.clip(np.abs(np.sum(a * b, -1)), 0, 1))


def test_log_exp_match_scipy():
    rng = np.random.default_rng(0)
    R = Rotation.random(200, random_state=1)
    q = R.as_quat()  # xyzw
    q[rng.uniform(size=200) < 0.5] *= -1
    r = quat_log(q)
    ref = R.as_rotvec()
    assert np.allclose(r, ref, atol=1e-9)
    assert np.allclose(Rotation.from_quat(quat_exp(r)).as_matrix(), R.as_matrix(), atol=1e-9)
    assert np.allclose(quat_log(np.array([0.0, 0, 0, 1])), 0)
    assert np.allclose(quat_exp(np.zeros(3)), [0, 0, 0, 1])


def test_constant_velocity_passes_unchanged():
    """Constant angular velocity about a fixed axis and constant linear velocity (random sign
    flips of q) come out unchanged, ends included (odd reflection)."""
    T = 25
    rng = np.random.default_rng(2)
    axes = rng.normal(size=(3, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    rv = np.arange(T)[:, None, None] * 0.15 * axes[None]  # (T, K=3, 3)
    q = Rotation.from_rotvec(rv.reshape(-1, 3)).as_quat().reshape(T, 3, 4)
    q0 = Rotation.from_rotvec(rng.normal(size=(3, 3))).as_quat()
    q = np.stack([[(Rotation.from_quat(q[t, k]) * Rotation.from_quat(q0[k])).as_quat() for k in range(3)]
                  for t in range(T)])
    q[rng.uniform(size=(T, 3)) < 0.4] *= -1
    t = 0.3 + np.arange(T)[:, None, None] * rng.normal(size=(1, 3, 3))
    qs, ts = smooth_transforms(q, t, 2.5)
    assert _angle(qs, q).max() < 1e-6 and np.abs(ts - t).max() < 1e-9
    assert (np.sum(qs[1:] * qs[:-1], -1) >= 0).all()  # sign-continuous output


def test_single_axis_equals_1d_gaussian_of_the_angle():
    """Rotations about one fixed axis: the manifold filter = the 1-D Gaussian (odd reflection) of
    the angle, computed independently here."""
    T, sigma = 40, 1.7
    rng = np.random.default_rng(3)
    theta = np.cumsum(rng.normal(0, 0.2, T))
    axis = np.array([0.0, 0.6, 0.8])
    q = Rotation.from_rotvec(theta[:, None] * axis).as_quat()[:, None]
    g = gaussian_kernel(sigma)
    r = len(g) // 2
    ext = np.concatenate([2 * theta[0] - theta[r:0:-1], theta, 2 * theta[-1] - theta[-2:-r - 2:-1]])
    ref = np.array([np.dot(g, ext[i:i + len(g)]) for i in range(T)])
    qs = smooth_rotations(q, sigma)[:, 0]
    assert np.allclose(Rotation.from_quat(qs).as_rotvec(), ref[:, None] * axis, atol=1e-9)
    tr = smooth_translations(theta[:, None, None] * np.ones((1, 1, 3)), sigma)
    assert np.allclose(tr[:, 0, 0], ref, atol=1e-12)


def test_noise_is_reduced_and_signs_do_not_matter():
    T = 60
    rng = np.random.default_rng(4)
    t_axis = np.linspace(0, 1, T)
    true_rv = np.stack([np.sin(3 * t_axis), 0.5 * np.cos(2 * t_axis), t_axis], -1)[:, None, :].repeat(2, 1)
    q_true = Rotation.from_rotvec(true_rv.reshape(-1, 3)).as_quat().reshape(T, 2, 4)
    noise = Rotation.from_rotvec(rng.normal(0, 0.05, (T * 2, 3)))
    q_noisy = (noise * Rotation.from_quat(q_true.reshape(-1, 4))).as_quat().reshape(T, 2, 4)
    t_true = true_rv * 0.3
    t_noisy = t_true + rng.normal(0, 0.02, t_true.shape)
    qs, ts = smooth_transforms(q_noisy, t_noisy, 2.0)
    assert _angle(qs, q_true).mean() < 0.5 * _angle(q_noisy, q_true).mean()
    assert np.abs(ts - t_true).mean() < 0.5 * np.abs(t_noisy - t_true).mean()
    flipped = q_noisy * np.where(rng.uniform(size=(T, 2, 1)) < 0.5, -1.0, 1.0)
    assert _angle(smooth_rotations(flipped, 2.0), qs).max() < 1e-6
    a = align_quaternion_signs(flipped)
    assert (np.sum(a[1:] * a[:-1], -1) >= 0).all() and _angle(a, flipped).max() < 1e-6


def test_smoothing_arguments_and_torch(device):
    q = torch.tensor([[[0.0, 0, 0, 1]]] * 5, device=device)
    t = torch.zeros(5, 1, 3, device=device)
    qs, ts = smooth_transforms(q, t, 1.0)
    assert qs.device == q.device and qs.dtype == q.dtype and torch.allclose(qs, q)
    q0, t0 = smooth_transforms(q.cpu().numpy(), t.cpu().numpy(), 0)
    assert np.array_equal(q0, q.cpu().numpy())
    for bad in (-1, float("nan"), "x"):
        with pytest.raises(InputError, match="sigma"):
            smooth_transforms(q, t, bad)
    with pytest.raises(InputError, match="expected"):
        smooth_transforms(q, t[:, :, :2], 1.0)


def test_sequence_batched_equals_single_transfers():
    """transfer_sequence (B = frames, target predicted once) = one transfer() per frame."""
    sv, sp, sf, tv, tf = anny_characters()
    model = seeded_model(5, calibrate=[(sv, sf), (sp, sf), (tv, tf)])
    pt = PoseTransfer(model, "cpu", batch_size=2)
    frames = [sv + a * (sp - sv) for a in (0.2, 0.5, 0.8)]
    seq = transfer_sequence(pt, (sv, sf), frames, (tv, tf))
    h = np.ptp(tv[:, 1])
    for i in (2,):
        one = pt.transfer((sv, sf), frames[i], (tv, tf))
        assert np.abs(seq.vertices[i] - one.vertices).max() < 1e-5 * h
        assert np.allclose(seq.frame(i).vertices, seq.vertices[i])
        assert np.allclose(seq.weights, one.weights, atol=1e-6)
    with pytest.raises(InputError, match="no source frames"):
        transfer_sequence(pt, (sv, sf), [], (tv, tf))


@pytest.mark.shared
def test_smoothing_reduces_jitter_on_a_real_clip(shared_dir):
    """Consecutive frames of a real mocap clip on anny bodies: smoothing the part transforms lowers
    the jitter (acceleration error against the ground-truth target motion)."""
    pytest.importorskip("anny")
    from sfpt_warp.data import anny_bodies as ab
    from sfpt_warp.data.anny_pairs import AnnyPairSampler, PoseRef
    from sfpt_warp.data.motion_bank import MotionBank

    clip = "cmu/131_02"
    model_anny = ab.load_anny()
    bank = MotionBank.from_bvh(shared_dir / "data" / "motion", [clip], model_anny, progress=False)
    sampler = AnnyPairSampler(bank, range(10), stylize=0.0, rest_variation=False, model=model_anny)
    T = 12
    pairs = sampler.generate([3] * T, [5] * T, [PoseRef(clip, 100 + i) for i in range(T)])
    faces = pairs[0].src.faces
    sv, sf, src_frames = low_res(pairs[0].src.rest, [p.src_posed for p in pairs], faces, 600)
    tv, tf, gt = low_res(pairs[0].tgt.rest, [p.tgt_posed for p in pairs], faces, 600)
    net = seeded_model(6, calibrate=[(sv, sf), (src_frames[0], sf), (tv, tf)])
    pt = PoseTransfer(net, "cpu", batch_size=T)
    raw = transfer_sequence(pt, (sv, sf), src_frames, (tv, tf))
    smooth = transfer_sequence(pt, (sv, sf), src_frames, (tv, tf), smooth=2.0)
    j_raw, j_smooth = jitter(raw.vertices, np.stack(gt), tv), jitter(smooth.vertices, np.stack(gt), tv)
    assert j_smooth["acc_pred"] < j_raw["acc_pred"]
    assert j_smooth["acc_error"] < j_raw["acc_error"]
    assert np.allclose(smooth.raw_quats, raw.quats)
