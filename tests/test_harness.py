"""The harness end to end on the tiny tube set: rows, summaries, semantic scores, jitter, files."""

import json

import numpy as np
import pytest

from sfpt_warp.data.sample import PairSample
from sfpt_warp.errors import InputError
from sfpt_warp.evaluate import NNDisplacement, Prediction, RestBaseline, RotationFieldTransfer, evaluate, main_eval
from sfpt_warp.evaluate.metrics import pmd
from sfpt_warp.evaluate.synthetic import tube_pairs


class LabelOracle:
    """Test method: exact ground truth plus one-hot weights of the target's labels in a permuted
    label space (so both semantic scores must be 1.0). Batched, to exercise predict_batch."""

    name = "oracle"

    def __init__(self):
        self.batch_sizes = []

    def predict(self, sample):
        w = np.eye(4)[3 - np.asarray(sample.tgt.labels)]  # labels 0, 1 -> parts 3, 2
        return Prediction(np.asarray(sample.tgt_posed, np.float64), w)

    def predict_batch(self, samples):
        self.batch_sizes.append(len(samples))
        return [self.predict(s) for s in samples]


def test_evaluate_end_to_end(tmp_path):
    pairs = tube_pairs(n_frames=4)
    unpaired = PairSample(pairs[0].src, pairs[0].src_posed, pairs[0].tgt, None)
    oracle = LabelOracle()
    methods = [RestBaseline(), NNDisplacement(), RotationFieldTransfer(), oracle]
    res = evaluate(methods, {"tubes": pairs + [unpaired]}, tmp_path, batch_size=3, progress=False)

    rows = [r for r in res.rows if r["method"] == "rest"]
    assert len(rows) == len(pairs)
    for r, s in zip(rows, pairs):
        assert r["pmd"] == pytest.approx(pmd(s.tgt.rest, s.tgt_posed, s.tgt.rest))
        assert r["edge"] == pytest.approx(0.0, abs=1e-12)
    summ = {s["method"]: s for s in res.table("tubes")}
    assert summ["rest"]["count"] == len(pairs) and summ["rest"]["skipped"] == 1
    assert summ["rest"]["pmd_mean"] == pytest.approx(np.mean([r["pmd"] for r in rows]))
    assert summ["oracle"]["pmd_mean"] == pytest.approx(0.0, abs=1e-5)
    assert summ["rotfield"]["pmd_mean"] < summ["nn_disp"]["pmd_mean"] < summ["rest"]["pmd_mean"]
    # semantic scores only where weights exist: oracle over the 2 distinct targets
    assert summ["oracle"]["sem_pred_to_gt"] == 1.0 and summ["oracle"]["sem_gt_to_pred"] == 1.0
    assert summ["oracle"]["sem_characters"] == 2
    assert np.isnan(summ["rest"]["sem_pred_to_gt"])
    # jitter per sequence (2 sequences x 4 frames): the oracle has none, rest's error = GT's motion
    assert summ["oracle"]["jitter_sequences"] == 2
    assert summ["oracle"]["jitter_acc_error"] == pytest.approx(0.0, abs=1e-5)
    assert summ["rest"]["jitter_acc_gt"] > 0
    assert summ["rest"]["jitter_acc_error"] == pytest.approx(summ["rest"]["jitter_acc_gt"])
    assert oracle.batch_sizes and max(oracle.batch_sizes) == 3
    # the example case is the one that moves most (the last frame), with every prediction
    ex = res.examples["tubes"]
    assert ex.sample.meta["frame"] == 3 and set(ex.predictions) == {m.name for m in methods}

    for f in ("results.md", "results.json", "pmd_tubes.png", "hist_tubes.png", "case_tubes.png"):
        assert (tmp_path / f).stat().st_size > 0, f
    doc = json.loads((tmp_path / "results.json").read_text())
    assert len(doc["rows"]) == 4 * len(pairs) and doc["summary"][0]["method"] == "rest"
    assert doc["summary"][0]["sem_pred_to_gt"] is None  # NaN -> null
    md = (tmp_path / "results.md").read_text()
    assert "| rotfield |" in md and "![tubes](case_tubes.png)" in md
    assert (tmp_path / "case_tubes.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bad_predictions_and_duplicate_names_are_input_errors(tmp_path):
    class Broken:
        name = "broken"

        def predict(self, sample):
            return Prediction(np.zeros((3, 3)))

    with pytest.raises(InputError, match="'broken'.*shape"):
        evaluate([Broken()], {"t": tube_pairs(n_frames=2)}, write=False)
    with pytest.raises(InputError, match="unique"):
        evaluate([RestBaseline(), RestBaseline()], {"t": []}, write=False)
    with pytest.raises(InputError, match="PairSample"):
        evaluate([RestBaseline()], {"t": [42]}, write=False)


def test_main_eval_cli(tmp_path, capsys):
    assert main_eval(["--list"]) == 0
    assert "rotfield" in capsys.readouterr().out
    out = tmp_path / "rep"
    assert main_eval(["--datasets", "synthetic", "--methods", "rest,nn_disp", "--out", str(out),
                      "--limit", "4", "--quiet"]) == 0
    doc = json.loads((out / "results.json").read_text())
    assert [s["count"] for s in doc["summary"]] == [4, 4]
    with pytest.raises(InputError, match="unknown method"):
        main_eval(["--methods", "nope", "--out", str(out)])
