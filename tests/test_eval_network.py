"""The trained network as an evaluation method: batching, blindness to the ground truth, harness
and CLI plumbing, the test-split datasets, and the shipped weights against the rest baseline."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from sfpt_warp.data.sample import PairSample
from sfpt_warp.errors import InputError
from sfpt_warp.evaluate import RestBaseline, evaluate, main_eval
from sfpt_warp.evaluate.method import check_prediction
from sfpt_warp.evaluate.network import SFPTMethod
from sfpt_warp.evaluate.synthetic import bend, tube_character, tube_pairs


@pytest.fixture(scope="module")
def shipped():
    return SFPTMethod(batch_size=8)


def _mixed_sizes() -> list[PairSample]:
    """Tube pairs with targets of 252 and 372 vertices (so batches are really padded)."""
    pairs = tube_pairs(n_frames=2)
    long = tube_character("tube/thick31", 0.12, 0.0, n_rings=31)
    src = pairs[0].src
    for ang in (0.5,):
        pairs.append(PairSample(src, bend(src.rest.astype(np.float64), 0.0, ang).astype(np.float32), long,
                                bend(long.rest.astype(np.float64), 0.0, ang).astype(np.float32),
                                {"id": f"long#{ang}"}))
    return pairs


@pytest.mark.parametrize("mirror", [False, True])
def test_batched_equals_one_by_one_and_ignores_ground_truth(device, mirror):
    net = SFPTMethod(device=device, batch_size=3, mirror=mirror)
    pairs = _mixed_sizes()
    assert len({len(p.tgt.rest) for p in pairs}) == 2
    batched = net.predict_batch(pairs)
    assert len(batched) == len(pairs)
    # one by one, and with a wrong ground truth: the network never sees it
    singles = [net.predict(s) for s in pairs[:3]] + [net.predict(replace(pairs[-1], tgt_posed=pairs[-1].tgt.rest))]
    for s, pb, p1 in zip(pairs[:3] + pairs[-1:], batched[:3] + batched[-1:], singles):
        p1 = check_prediction(p1, s, "sfpt")
        pb = check_prediction(pb, s, "sfpt")
        assert pb.verts.shape == (len(s.tgt.rest), 3)
        np.testing.assert_allclose(pb.verts, p1.verts, atol=2e-5)
        np.testing.assert_allclose(pb.weights.sum(axis=1), 1.0, atol=1e-5)
        assert np.all(pb.weights >= 0)
    # the input pose matters: an unbent (frame 0) and a bent (frame 1) source give different predictions
    assert np.abs(batched[0].verts - batched[1].verts).max() > 1e-3
    if mirror:  # the mirror average changes the prediction
        plain = SFPTMethod(model=net.model, device=device, batch_size=3).predict_batch(pairs)
        assert max(np.abs(p.verts - q.verts).max() for p, q in zip(plain, batched)) > 1e-4


def test_sfpt_plugs_into_harness(tmp_path, shipped):
    pairs = _mixed_sizes()
    res = evaluate([RestBaseline(), shipped], {"tubes": pairs}, tmp_path, batch_size=4, progress=False)
    summ = {s["method"]: s for s in res.table("tubes")}
    assert summ["sfpt"]["count"] == len(pairs)
    rows = [r for r in res.rows if r["method"] == "sfpt"]
    assert all(np.isfinite(r["pmd"]) for r in rows)
    # the network returns weights and the tubes have labels: semantic scores over the 3 targets
    assert summ["sfpt"]["sem_characters"] == 3  # thin, thick, thick31
    assert 0.0 < summ["sfpt"]["sem_pred_to_gt"] <= 1.0
    assert np.isnan(summ["rest"]["sem_pred_to_gt"])
    assert "| sfpt |" in (tmp_path / "results.md").read_text()
    assert (tmp_path / "case_tubes.png").is_file()


def test_cli_runs_the_registered_method(tmp_path, capsys):
    assert main_eval(["--list"]) == 0
    listed = capsys.readouterr().out
    for name in ("sfpt", "sfpt_heading", "test-humanoids", "test-animals"):
        assert name in listed
    assert main_eval(["--datasets", "synthetic", "--methods", "rest,sfpt,sfpt_heading", "--limit", "3",
                      "--batch-size", "2", "--out", str(tmp_path), "--quiet"]) == 0
    table = (tmp_path / "results.md").read_text()
    assert "| sfpt | 3 |" in table and "| sfpt_heading | 3 |" in table


def test_bad_weights_raise_input_error(tmp_path):
    with pytest.raises(InputError, match="not found"):
        SFPTMethod(tmp_path / "missing.safetensors")
    bad = tmp_path / "w.pt"
    bad.write_bytes(b"not a safetensors file")
    with pytest.raises(InputError, match="safetensors"):
        SFPTMethod(bad)
    with pytest.raises(InputError, match="batch_size"):
        SFPTMethod(batch_size=0)


# --------------------------------------------------------------------------- shared-folder data
def test_character_pairs_both_directions_deterministic(shared_dir):
    from sfpt_warp.evaluate.datasets import HUMANOID_TEST_GROUPS, character_pairs

    a = character_pairs(HUMANOID_TEST_GROUPS, 4, shared_dir, seed=3)
    b = character_pairs(HUMANOID_TEST_GROUPS, 4, shared_dir, seed=3)
    assert [s.meta["id"] for s in a] == [s.meta["id"] for s in b]
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.tgt_posed, y.tgt_posed)
    # cases 0 and 1 are one pair in both directions
    assert (a[0].src.name, a[0].tgt.name) == (a[1].tgt.name, a[1].src.name)
    for s in a:
        assert s.paired and s.tgt.labels is None and s.src.labels is None
        assert s.tgt_posed.shape == s.tgt.rest.shape
        assert np.abs(s.tgt_posed - s.tgt.rest).max() > 1e-3  # really posed
        assert s.meta["group"] in HUMANOID_TEST_GROUPS


def test_shipped_weights_beat_rest_on_anny_test_pairs(shared_dir, shipped):
    pytest.importorskip("anny")
    from sfpt_warp.evaluate.datasets import anny_split_pairs

    pairs = anny_split_pairs(8, "test", "ordinary", shared_dir, n_clips=3, seed=1, progress=False)
    assert all(s.meta["split"] == "test" for s in pairs)
    res = evaluate([RestBaseline(), shipped], {"anny": pairs}, write=False, batch_size=8, progress=False)
    summ = {s["method"]: s for s in res.table("anny")}
    # measured: rest ~13, sfpt ~4.4 % of height on 64 test pairs (docs/results.md)
    assert summ["sfpt"]["pmd_mean"] < 0.6 * summ["rest"]["pmd_mean"]
    per_case = {m: np.array([r["pmd"] for r in res.rows if r["method"] == m]) for m in ("rest", "sfpt")}
    assert np.mean(per_case["sfpt"] < per_case["rest"]) >= 0.75
    # its parts follow anny's rig consistently across bodies (measured 0.92 / 0.92 on 62 bodies)
    assert summ["sfpt"]["sem_pred_to_gt"] > 0.8 and summ["sfpt"]["sem_gt_to_pred"] > 0.8


def test_refined_method_is_batched_like_single_cases_and_changes_the_prediction():
    """sfpt_refine: padded batches give what single cases give (refinement is per target), the
    prediction moves away from the network's and keeps edge lengths at least as well."""
    pairs = _mixed_sizes()
    plain = SFPTMethod(batch_size=4)
    refined = SFPTMethod(batch_size=4, refine=True, name="sfpt_refine")
    batched = refined.predict_batch(pairs)
    base = plain.predict_batch(pairs)
    for s, pb, p0 in zip(pairs, batched, base):
        p1 = refined.predict(s)
        assert pb.verts.shape == p0.verts.shape and np.isfinite(pb.verts).all()
        # the network's batched and single outputs differ by ~2e-5 (float32 summation order) and
        # Adam's normalised steps amplify that to ~1e-3 of the height; per-target independence
        # with identical inputs is exact (tests/test_refine.py)
        np.testing.assert_allclose(pb.verts, p1.verts, atol=3e-3)
        np.testing.assert_array_equal(pb.weights, p0.weights)  # refinement keeps the weights
    moved = max(np.abs(pb.verts - p0.verts).max() for pb, p0 in zip(batched, base))
    assert moved > 1e-4

    def edge_err(s, v):
        from sfpt_warp.mesh.topology import unique_edges

        e = unique_edges(s.tgt.faces, len(s.tgt.rest))
        rest = np.linalg.norm(s.tgt.rest[e[:, 0]] - s.tgt.rest[e[:, 1]], axis=1)
        return np.abs(np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1) - rest).mean()

    assert np.mean([edge_err(s, pb.verts) for s, pb in zip(pairs, batched)]) <= \
        np.mean([edge_err(s, p0.verts) for s, p0 in zip(pairs, base)]) * 1.001


def test_rotation_skinning_method_is_batched_like_single_cases(device):
    """SFPTMethod(skinning="rotation"): padded batches give what single cases give, the same
    weights as LBS and a pose near it but not equal (the tubes bend, their parts turn apart);
    a bad value is an InputError."""
    pairs = _mixed_sizes()
    plain = SFPTMethod(device=device, batch_size=4)
    rot = SFPTMethod(model=plain.model, device=device, batch_size=4, skinning="rotation")
    batched, base = rot.predict_batch(pairs), plain.predict_batch(pairs)
    for s, pb, p0 in zip(pairs, batched, base):
        np.testing.assert_allclose(pb.verts, rot.predict(s).verts, atol=2e-5)
        np.testing.assert_array_equal(pb.weights, p0.weights)
        h = np.ptp(s.tgt.rest[:, 1])
        assert np.abs(pb.verts - p0.verts).max() < 0.2 * h
    assert max(np.abs(pb.verts - p0.verts).max() for pb, p0 in zip(batched, base)) > 1e-4
    with pytest.raises(InputError, match="skinning"):
        SFPTMethod(model=plain.model, skinning="dq")
