"""Metrics on hand-made cases with known answers."""

import numpy as np
import pytest
import torch

from sfpt_warp.errors import InputError
from sfpt_warp.evaluate import metrics as M


def _cube(height=1.0):
    v = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=np.float64)
    return v * np.array([0.5, height, 0.3])


def test_pmd_known_distances():
    gt = np.zeros((2, 3))
    pred = np.array([[0.03, 0.0, 0.0], [0.0, 0.0, 0.04]])
    rest = np.array([[0.0, -0.5, 0.0], [0.0, 0.5, 0.0]])  # height 1
    assert M.pmd(pred, gt, rest) == pytest.approx(3.5)
    assert M.pmd_squared(pred, gt, rest) == pytest.approx((9 + 16) / 2)
    # the height is taken from the rest mesh: height 2 halves PMD and quarters NPT
    assert M.pmd(pred, gt, 2 * rest) == pytest.approx(1.75)
    assert M.pmd_squared(pred, gt, 2 * rest) == pytest.approx(12.5 / 4)


def test_pmd_translation_and_centring():
    rest = _cube()
    gt = rest + np.array([0.1, -0.2, 0.05])
    pred = gt + np.array([0.01, 0.02, 0.02])  # |t| = 0.03
    assert M.pmd(pred, gt, rest) == pytest.approx(3.0)
    assert M.pmd_squared(pred, gt, rest) == pytest.approx(9.0)
    assert M.pmd(pred, gt, rest, centred=True) == pytest.approx(0.0, abs=1e-12)
    assert M.pmd_squared(pred, gt, rest, centred=True) == pytest.approx(0.0, abs=1e-12)


def test_pmd_centred_keeps_non_translation_error():
    rest = _cube()
    pred = rest.copy()
    pred[0] += [0.08, 0.0, 0.0]  # one vertex off: mean moves by 0.01
    d = np.linalg.norm(pred - pred.mean(0) - (rest - rest.mean(0)), axis=1)
    assert M.pmd(pred, rest, rest, centred=True) == pytest.approx(100 * d.mean())
    assert M.pmd(pred, rest, rest) == pytest.approx(100 * 0.08 / 8)


def test_pmd_accepts_torch_and_rejects_bad_input():
    rest = _cube()
    assert M.pmd(torch.tensor(rest + 0.01), torch.tensor(rest), rest) == pytest.approx(100 * 0.01 * np.sqrt(3))
    with pytest.raises(InputError, match="vertices"):
        M.pmd(rest[:-1], rest, rest)
    bad = rest.copy()
    bad[0, 0] = np.nan
    with pytest.raises(InputError, match="NaN"):
        M.pmd(bad, rest, rest)
    with pytest.raises(InputError, match="zero height"):
        M.pmd(rest, rest, rest * [1, 0, 1])


def test_edge_length_change():
    rest = _cube()
    edges = np.array([[0, 1], [0, 2], [0, 4], [3, 7], [5, 6]])
    q, _ = np.linalg.qr(np.random.default_rng(0).normal(size=(3, 3)))
    assert M.edge_length_change(rest @ q.T + 3.0, rest, edges) == pytest.approx(0.0, abs=1e-12)
    assert M.edge_length_change(1.1 * rest, rest, edges) == pytest.approx(0.1)
    tri = np.array([[0.0, 0, 0], [1, 0, 0], [0, 2, 0]])
    posed = tri.copy()
    posed[1, 0] = 1.5  # edge (0,1): 1 -> 1.5 (+50 %); edge (1,2): sqrt(5) -> sqrt(6.25)
    e = np.array([[0, 1], [1, 2], [0, 2]])
    want = (0.5 + (2.5 - np.sqrt(5)) / np.sqrt(5) + 0.0) / 3
    assert M.edge_length_change(posed, tri, e) == pytest.approx(want)
    with pytest.raises(InputError, match="out of range"):
        M.edge_length_change(tri, tri, [[0, 3]])


def test_jitter_constant_velocity_and_known_acceleration():
    rest = _cube()
    t = np.arange(6, dtype=np.float64)[:, None, None]
    gt = rest[None] + t * np.array([0.0, 0.0, 0.02])
    pred = rest[None] + 0.3 + t * np.array([0.01, 0.0, 0.0])  # offset and another velocity
    j = M.jitter(pred, gt, rest)
    assert j["acc_error"] == pytest.approx(0.0, abs=1e-12)
    assert j["acc_pred"] == pytest.approx(0.0, abs=1e-12)
    # x_t = a t^2 along x: acceleration 2a per frame^2 -> 100 * 2a % of height
    quad = rest[None] + (0.005 * t**2) * np.array([1.0, 0.0, 0.0])
    j = M.jitter(quad, np.broadcast_to(rest, quad.shape), rest)
    assert j["acc_pred"] == pytest.approx(1.0)
    assert j["acc_error"] == pytest.approx(1.0)
    assert j["acc_gt"] == pytest.approx(0.0)
    with pytest.raises(InputError, match="3 frames"):
        M.jitter(quad[:2], quad[:2], rest)


def test_semantic_consistency_known_answers():
    gt = [np.array([0, 0, 1, 1])] * 3
    swapped = [np.array([5, 5, 7, 7]), np.array([5, 5, 7, 7]), np.array([7, 7, 5, 5])]
    s = M.semantic_consistency(swapped, gt)
    assert s["pred_to_gt"] == pytest.approx(2 / 3)
    assert s["gt_to_pred"] == pytest.approx(2 / 3)
    assert (s["n_characters"], s["n_pred_parts"], s["n_gt_parts"]) == (3, 2, 2)
    # asymmetric: every predicted part is consistent, but GT part 1 maps to pred 0 (tie -> lowest)
    # in character 1 and to pred 1 in character 2.
    gt2 = [np.array([0, 0, 1, 1]), np.array([0, 0, 1, 1])]
    pred2 = [np.array([0, 0, 0, 1]), np.array([0, 1, 1, 1])]
    s = M.semantic_consistency(pred2, gt2)
    assert s["pred_to_gt"] == pytest.approx(1.0)
    assert s["gt_to_pred"] == pytest.approx(0.75)


def test_semantic_consistency_permutation_unlabelled_and_empty_parts():
    rng = np.random.default_rng(1)
    gt = [rng.integers(0, 6, size=50) for _ in range(4)]
    perm = rng.permutation(6) + 10
    s = M.semantic_consistency([perm[g] for g in gt], gt)
    assert s["pred_to_gt"] == 1.0 and s["gt_to_pred"] == 1.0
    # vertices labelled -1 are ignored; a part present in one character only scores over that one
    gt3 = [np.array([0, 0, 1, -1]), np.array([0, 0, 1, 1])]
    pred3 = [np.array([0, 0, 1, 2]), np.array([0, 0, 1, 1])]
    s = M.semantic_consistency(pred3, gt3)
    assert s["pred_to_gt"] == 1.0 and s["n_pred_parts"] == 2
    # labels from weights
    w = np.eye(3)[[2, 0, 1, 1]] * 0.9 + 0.1 / 3
    assert M.labels_from_weights(torch.tensor(w)).tolist() == [2, 0, 1, 1]
    with pytest.raises(InputError, match="labels"):
        M.semantic_consistency([np.zeros(3)], [np.zeros(4)])


def test_summarize_drops_nan():
    s = M.summarize([1.0, 3.0, float("nan"), 8.0])
    assert (s["mean"], s["median"], s["count"]) == (4.0, 3.0, 3)
    assert M.summarize([])["count"] == 0
