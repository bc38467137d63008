"""Evaluation: metrics, non-learned baselines, the harness and its reports.

A method plugs in by implementing :class:`Method` (``name`` + ``predict(sample) -> Prediction``);
``evaluate(methods, datasets, out_dir)`` runs and scores it; ``main_eval(argv)`` is ``sfpt eval``.
"""

from sfpt_warp.evaluate.baselines import NNDisplacement, RestBaseline, RotationFieldTransfer
from sfpt_warp.evaluate.harness import Results, evaluate, main_eval, register_dataset, register_method
from sfpt_warp.evaluate.method import Method, Prediction

__all__ = ["Method", "Prediction", "RestBaseline", "NNDisplacement", "RotationFieldTransfer", "Results",
           "evaluate", "main_eval", "register_dataset", "register_method"]
