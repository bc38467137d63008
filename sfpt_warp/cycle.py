"""Cycle check: a ground-truth-free reliability score for a transfer.

The transferred target, posed, is transferred back onto the source with the same network, and
the result is compared with the posed source the user gave. Where the network understood both
characters, the round trip lands close to where it started; where it did not (a target far from
anything it was trained on, parts matched wrongly), the error of the forward transfer shows up
again on the way back. On the validation split the cycle error follows the true error of the
forward transfer (correlation 0.83-0.84 within the stylized-body and character sets, rank
correlation 0.84 over all 96 cases), and every case with a forward error above 5 % of the
height had a cycle error above :data:`UNRELIABLE_ABOVE`; on the test split 21 of the 24 such
cases were flagged, with 20 false alarms among the other 88 (docs/results.md). It is a warning
light, not a measurement of the forward error.

The backward pass uses the two meshes' rest halves (skinning weights, rest encodings, part
centres: ``sfpt_warp.halves.MeshHalf``) in swapped roles, ``pair_halves(target, source)``, so it
costs one encoder pass over the posed target, the source fit and the decoder per frame: no second
skinning or rest encoding.

Units: the error is the mean per-vertex distance on the source's network mesh, in % of the
source's height (network space is height-normalised, +Y up); the same measure as the
evaluation harness's PMD.
"""

from __future__ import annotations

import numpy as np
import torch

from sfpt_warp.batch import MeshBatch
from sfpt_warp.halves import Prediction, RestHalves, lbs_frames, predict_transforms

__all__ = ["UNRELIABLE_ABOVE", "cycle_distances", "cycle_errors"]

UNRELIABLE_ABOVE = 2.0
"""Cycle error (% of the source's height) above which a transfer is flagged as likely unreliable
(chosen on the validation split: docs/results.md)."""


@torch.no_grad()
def cycle_distances(model, src_rest: MeshBatch, tgt_rest: MeshBatch, tgt_faces: np.ndarray,
                    back_halves: RestHalves, pred: Prediction, src_frames: list[np.ndarray],
                    batch_size: int = 8) -> np.ndarray:
    """Per-frame, per-vertex round-trip distances of a forward prediction, % of the source's height.

    Args:
        model: the ``SFPT`` that made ``pred`` (eval mode).
        src_rest, tgt_rest: ``MeshBatch`` of one mesh each (network space) on the model's device.
        tgt_faces: (F_t, 3) the target's network faces.
        back_halves: the rest halves of the reversed pair (target → source), e.g.
            ``pair_halves(mesh_half(model, tgt_rest), mesh_half(model, src_rest))``.
        pred: the forward :class:`~sfpt_warp.halves.Prediction` for T frames (refined or not).
        src_frames: the T posed source frames (M_s, 3), network space, that ``pred`` was made from.
        batch_size: frames per network batch.
    Returns:
        (T, M_s) float64: ‖back_i − posed_i‖ · 100 on the source's network vertices, where
        ``back`` is the source rest posed by the network from the target posed by ``pred``.
    """
    n_t, n_s = int(tgt_rest.n_verts[0]), int(src_rest.n_verts[0])
    dt = tgt_rest.verts.dtype
    posed_t = lbs_frames(tgt_rest.verts[0, :n_t], pred.weights.to(dt), pred.centres.to(dt),
                         pred.quats.to(dt), pred.translations.to(dt))  # (T, M_t, 3)
    frames_t = [f for f in posed_t.to("cpu", torch.float64).numpy()]
    back = predict_transforms(model, tgt_rest, frames_t, tgt_faces, src_rest, batch_size,
                              halves=back_halves)
    posed_s = lbs_frames(src_rest.verts[0, :n_s], back.weights.to(dt), back.centres.to(dt),
                         back.quats.to(dt), back.translations.to(dt)).to("cpu", torch.float64).numpy()
    given = np.stack([np.asarray(f, np.float64) for f in src_frames])
    return 100.0 * np.linalg.norm(posed_s - given, axis=-1)


def cycle_errors(*args, **kwargs) -> np.ndarray:
    """(T,) the cycle error per frame: the mean over the source's network vertices of
    :func:`cycle_distances` (same arguments), % of the source's height."""
    return cycle_distances(*args, **kwargs).mean(-1)
