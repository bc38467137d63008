"""Baselines on tiny synthetic characters (bent tubes) with known answers."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sfpt_warp.data.sample import Character, PairSample
from sfpt_warp.errors import InputError
from sfpt_warp.evaluate.baselines import (NNDisplacement, RestBaseline, RotationFieldTransfer, integrate_rotations,
                                          local_rotations, project_to_rotation)
from sfpt_warp.evaluate.metrics import pmd
from sfpt_warp.evaluate.synthetic import bend, tube_character, tube_pairs
from sfpt_warp.mesh.topology import unique_edges


def _pair(src, src_posed, tgt, tgt_posed):
    return PairSample(src, np.asarray(src_posed, np.float32), tgt, np.asarray(tgt_posed, np.float32))


def test_rest_baseline_known_pmd():
    tube = tube_character("t", 0.1, 0.0)
    rest = tube.rest.astype(np.float64)
    s = _pair(tube, rest, tube, rest + [0.03, 0.0, 0.04])
    assert pmd(RestBaseline().predict(s).verts, s.tgt_posed, rest) == pytest.approx(5.0, abs=1e-5)
    # a hard hinge (no blend): vertices above y = 0 move by the chord 2 sin(a/2) * dist to the axis
    a = 0.7
    posed = bend(rest, 0.0, a, blend=0.0)
    up = rest[:, 1] >= 0
    want = 100 * np.where(up, 2 * np.sin(a / 2) * np.linalg.norm(rest[:, :2], axis=1), 0.0).mean()
    s = _pair(tube, posed, tube, posed)
    assert pmd(RestBaseline().predict(s).verts, s.tgt_posed, rest) == pytest.approx(want, rel=1e-5)


def test_nn_transfer_exact_when_target_is_source():
    for s in tube_pairs(n_frames=3)[:3]:
        same = _pair(s.src, s.src_posed, s.src, s.src_posed)
        np.testing.assert_allclose(NNDisplacement().predict(same).verts, s.src_posed, atol=1e-6)
    # also when the target is the source moved and scaled (both are re-normalised)
    s = tube_pairs(n_frames=3)[2]
    tgt = Character("moved", s.src.rest * 2.0 + 1.0, s.src.faces)
    pred = NNDisplacement().predict(_pair(s.src, s.src_posed, tgt, None)).verts
    np.testing.assert_allclose(pred, s.src_posed.astype(np.float64) * 2.0 + 1.0, atol=1e-5)


def test_project_and_local_rotations_recover_rigid_motion():
    rng = np.random.default_rng(0)
    r = Rotation.random(5, random_state=1).as_matrix()
    noisy = r + 0.01 * rng.normal(size=r.shape)
    p = project_to_rotation(noisy)
    np.testing.assert_allclose(p @ np.swapaxes(p, 1, 2), np.broadcast_to(np.eye(3), (5, 3, 3)), atol=1e-12)
    assert np.allclose(np.linalg.det(p), 1.0)
    np.testing.assert_allclose(project_to_rotation(r), r, atol=1e-12)
    tube = tube_character("t", 0.1, 0.0)
    rest = tube.rest.astype(np.float64)
    edges = unique_edges(tube.faces)
    rot = r[0]
    got = local_rotations(rest, rest @ rot.T + [0.3, -1.0, 2.0], edges, ring=2)
    np.testing.assert_allclose(got, np.broadcast_to(rot, got.shape), atol=1e-9)
    mirrored = local_rotations(rest, rest * [-1, 1, 1], edges, ring=1)  # a reflection in: proper rotations out
    assert np.allclose(np.linalg.det(mirrored), 1.0)


def test_integrate_rotations_reproduces_rigid_motion():
    tube = tube_character("t", 0.1, 0.0)
    rest = tube.rest.astype(np.float64)
    rot = Rotation.from_euler("xyz", [0.3, -0.5, 1.1]).as_matrix()
    moved = rest @ rot.T + [0.1, 0.2, 0.3]
    anchor = moved + np.random.default_rng(0).normal(scale=0.01, size=moved.shape).mean(0)  # only a shift off
    x = integrate_rotations(rest, unique_edges(tube.faces), np.broadcast_to(rot, (len(rest), 3, 3)), anchor, 1e-6)
    np.testing.assert_allclose(x - x.mean(0), moved - moved.mean(0), atol=1e-6)


def test_rotfield_exact_for_rigid_pose_and_close_for_same_character():
    tube = tube_character("t", 0.08, 0.0)
    rest = tube.rest.astype(np.float64)
    rot = Rotation.from_euler("z", 0.8).as_matrix()
    moved = rest @ rot.T + [0.05, 0.0, 0.0]
    s = _pair(tube, moved, tube, moved)
    np.testing.assert_allclose(RotationFieldTransfer().predict(s).verts, moved, atol=1e-5)
    s = tube_pairs(n_frames=3)[2]  # 90 degree elbow
    same = _pair(s.src, s.src_posed, s.src, s.src_posed)
    # not exact: the LBS elbow of the ground truth is not rigid, the edge solve keeps edges rigid
    assert pmd(RotationFieldTransfer().predict(same).verts, s.src_posed, s.src.rest) < 1.0


def test_rotfield_beats_nn_displacement_on_thin_to_thick_tubes():
    pairs = tube_pairs()
    scores = {}
    for m in (RestBaseline(), NNDisplacement(), RotationFieldTransfer()):
        scores[m.name] = np.mean([pmd(m.predict(s).verts, s.tgt_posed, s.tgt.rest) for s in pairs])
    assert scores["rotfield"] < 0.8 * scores["nn_disp"] < 0.8 * scores["rest"]


def test_baselines_reject_mismatched_source():
    s = tube_pairs(n_frames=2)[1]
    bad = PairSample(s.src, s.src_posed[:-1], s.tgt, s.tgt_posed)
    for m in (NNDisplacement(), RotationFieldTransfer()):
        with pytest.raises(InputError, match="does not match rest"):
            m.predict(bad)
    with pytest.raises(InputError, match="align"):
        NNDisplacement(align="nope").predict(s)
