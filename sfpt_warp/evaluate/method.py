"""The one interface a pose-transfer method implements to be evaluated (baselines, the network)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from sfpt_warp.data.sample import PairSample
from sfpt_warp.errors import InputError


@dataclass
class Prediction:
    """A method's output for one PairSample.

    Attributes:
        verts: (Nt, 3) float, the target posed, in the target's network space (same frame and
            vertex order as ``sample.tgt.rest``).
        weights: (Nt, K) predicted skinning weights of the target (rows on the simplex), or None
            for methods without parts. Used for the semantic-consistency scores.
    """

    verts: np.ndarray
    weights: np.ndarray | None = None


@runtime_checkable
class Method(Protocol):
    """A pose-transfer method. ``predict`` must not read ``sample.tgt_posed`` (the ground truth).

    Optionally a method may also define ``predict_batch(samples: list[PairSample]) ->
    list[Prediction]``; the harness then calls it with batches of cases.
    """

    name: str

    def predict(self, sample: PairSample) -> Prediction: ...


def _to_numpy(x) -> np.ndarray:
    if hasattr(x, "detach"):  # torch tensor on any device
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def check_prediction(pred: Prediction, sample: PairSample, method_name: str) -> Prediction:
    """Validate a method's output against the sample; returns it with numpy float64 arrays.

    Raises:
        InputError: wrong type or shape, or non-finite values (naming the method and target).
    """
    where = f"method {method_name!r} on target {sample.tgt.name!r}"
    if not isinstance(pred, Prediction):
        raise InputError(f"{where}: predict() must return a Prediction, got {type(pred).__name__}")
    n = sample.tgt.rest.shape[0]
    v = _to_numpy(pred.verts)
    if v.shape != (n, 3):
        raise InputError(f"{where}: predicted verts have shape {v.shape}, expected ({n}, 3)")
    if not np.all(np.isfinite(v)):
        raise InputError(f"{where}: predicted verts contain NaN or infinite values")
    w = None
    if pred.weights is not None:
        w = _to_numpy(pred.weights)
        if w.ndim != 2 or w.shape[0] != n:
            raise InputError(f"{where}: predicted weights have shape {w.shape}, expected ({n}, K)")
        if not np.all(np.isfinite(w)):
            raise InputError(f"{where}: predicted weights contain NaN or infinite values")
    return Prediction(v, w)
