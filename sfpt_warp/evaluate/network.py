"""The trained SFPT network as an evaluation :class:`~sfpt_warp.evaluate.method.Method` ("sfpt").

``SFPTMethod`` loads weights (default: the shipped ``sfpt_warp/weights/sfpt_default.safetensors``)
and predicts, in network space, the target posed like the source plus the target's predicted
skinning weights (for the semantic-consistency scores). Cases are collated in padded batches
(``sfpt_warp.batch.collate_pairs``) and run with ``cycle=False`` under ``torch.no_grad``.

The ground truth never reaches the network: each sample is copied with ``tgt_posed=None`` before
collation.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from sfpt_warp.data.sample import PairSample
from sfpt_warp.errors import InputError
from sfpt_warp.evaluate.method import Prediction


def _default_weights() -> Path:
    from sfpt_warp.weights import DEFAULT_WEIGHTS

    return DEFAULT_WEIGHTS


class SFPTMethod:
    """The SFPT network, batched over cases.

    Args:
        weights: a ``.safetensors`` state dict or training checkpoint (None = the shipped
            weights); or ``model``: an already-built ``SFPT`` module (used as given, set to eval).
        device: torch device ("cpu", "cuda", "cuda:N"; "auto" = CUDA when present).
        batch_size: cases per forward pass inside :meth:`predict_batch`.
        name: the method's name in the tables.
        refine: also run test-time refinement of the part transforms (``sfpt_warp.refine`` with
            its defaults and the source's part transforms as pseudo ground truth), batched; the
            prediction is then the refined LBS.
        refine_options: keyword arguments for ``refine_transforms`` (e.g. ``{"w_edge": 100}``).
        mirror: also run each case mirrored left-right and average the two predictions part by
            part (``sfpt_warp.mirror``; twice the network time), before any refinement.
        heading: turn a source or target that faces a little away from +Z to face it before the
            network, and the answer back (``sfpt_warp.heading``; a no-op on meshes that face +Z).
        precision: "float32" (default: the same numbers on every machine), "bfloat16" or "auto"
            (what ``PoseTransfer`` uses: bfloat16 on a CPU with AMX): the dtype of the network's
            per-message products (``SFPT.set_message_precision``).
        travel: give the network each source in place and put its horizontal travel back on the
            target, scaled by the hip heights (``sfpt_warp.travel``, as ``PoseTransfer`` runs it;
            a no-op for sources within 0.2 of their height of their rest place, or lying down).
        skinning: "linear" (default: LBS, the method's) or "rotation" (one blended rotation per
            vertex, ``sfpt_warp.rotation_skinning``, as ``PoseTransfer(skinning="rotation")``).
    Raises:
        InputError: missing / unreadable weights, or weights that do not fit the network.
    """

    def __init__(self, weights=None, device="cpu", batch_size: int = 8, name: str = "sfpt", model=None,
                 refine: bool = False, refine_options: dict | None = None, mirror: bool = False,
                 heading: bool = False, precision: str = "float32", travel: bool = False,
                 skinning: str = "linear"):
        from sfpt_warp.transfer import _pick_device, load_model

        if batch_size < 1:
            raise InputError(f"SFPTMethod: batch_size must be >= 1, got {batch_size}")
        self.name = name
        self.refine = bool(refine)
        self.mirror = bool(mirror)
        self.heading = bool(heading)
        self.travel = bool(travel)
        from sfpt_warp.rotation_skinning import check_skinning

        self.skinning = check_skinning(skinning, "SFPTMethod")
        self.refine_options = dict(refine_options or {})
        self.batch_size = int(batch_size)
        self.device = _pick_device(device)
        if model is not None:
            self.model = model.to(self.device).eval()
            self.weights = None
        else:
            path = Path(weights) if weights is not None else _default_weights()
            if not path.is_file():
                raise InputError(f"SFPT weights not found: {path} (pass a .safetensors file)")
            self.weights = path
            self.model = load_model(path, self.device)
        self.model.set_message_precision(precision, self.device)

    @property
    def precision(self) -> str:
        """The network's message precision now in use ("float32" or "bfloat16"; the model's own)."""
        return self.model.message_precision

    def predict(self, sample: PairSample) -> Prediction:
        """One case: target posed (Nt, 3) in the target's network space + weights (Nt, K)."""
        return self._forward([sample])[0]

    def predict_batch(self, samples: Sequence[PairSample]) -> list[Prediction]:
        """Many cases, run ``batch_size`` at a time (padded batches); order kept."""
        out: list[Prediction] = []
        for i in range(0, len(samples), self.batch_size):
            out.extend(self._forward(list(samples[i:i + self.batch_size])))
        return out

    def _forward(self, samples: list[PairSample]) -> list[Prediction]:
        from sfpt_warp.batch import collate_pairs

        blind = [replace(s, tgt_posed=None) for s in samples]  # the network never sees the GT
        batch = collate_pairs(blind, self.device)
        net_batch, shift = self._in_place(batch)
        src_turns = turns = None
        if self.heading:
            from sfpt_warp.heading import turn_pair_batch, turn_parts

            net_batch, src_turns, turns = turn_pair_batch(net_batch)
        with torch.no_grad():
            out = self.model(net_batch, cycle=False)
            parts = out.tgt_weights, out.tgt_centres, out.tgt_quat, out.tgt_trans
            source = out.src_rot, out.src_trans
            if self.mirror:
                parts = self._mirror_averaged(net_batch, parts)
            if turns is not None:  # back to the target's own frame (the source's transforms too:
                # the refinement applies them to the target)
                W, (C, _, q, t) = parts[0], turn_parts(turns, parts[1], None, parts[2], parts[3])
                parts, source = (W, C, q, t), turn_parts(turns, None, source[0], None, source[1])[1::2]
        tgt = batch.tgt_rest
        if self.refine:
            parts = self._refined(parts, source, tgt, self.refine_options)
        with torch.no_grad():
            pred = self._pose(tgt, *parts)
        if shift is not None:  # the source's travel, put back on the target (every vertex: Σ_k w_k = 1)
            move = self._target_travel(shift, net_batch, out.src_centres, tgt, parts[1], src_turns, turns)
            pred = (pred + move[:, None].to(pred.dtype)) * tgt.mask[..., None].to(pred.dtype)
        verts = pred.detach().to("cpu", torch.float64).numpy()
        weights = parts[0].detach().to("cpu", torch.float64).numpy()
        preds = []
        for b, s in enumerate(samples):
            n = len(s.tgt.rest)
            preds.append(Prediction(verts=np.ascontiguousarray(verts[b, :n]),
                                    weights=np.ascontiguousarray(weights[b, :n])))
        return preds

    def _in_place(self, batch):
        """(batch with each posed source's horizontal travel taken off, (B, 3) the travel) where
        ``travel`` is on and some source travels (``sfpt_warp.travel.travel_shift``), else (batch, None)."""
        if not self.travel:
            return batch, None
        from sfpt_warp.travel import travel_shift

        sp = batch.src_posed
        shift = travel_shift(batch.src_rest.verts, sp.verts, batch.src_rest.n_verts)
        if not bool(shift.any()):
            return batch, None
        moved = (sp.verts - shift[:, None]) * sp.mask[..., None].to(sp.verts.dtype)
        return replace(batch, src_posed=replace(sp, verts=moved)), shift

    @staticmethod
    def _target_travel(shift, net_batch, src_centres, tgt, tgt_centres, src_turns, tgt_turns):
        """(B, 3) the target's travel: ``shift`` scaled by the hip heights
        (``sfpt_warp.travel.travel_scale``; the source as the network saw it, the target in its own
        frame) and turned from the source's heading to the target's."""
        from sfpt_warp.travel import target_travel, travel_scale

        sr = net_batch.src_rest
        scale = travel_scale(sr.verts, sr.n_verts, src_centres, tgt.verts, tgt.n_verts, tgt_centres)
        qs, qt = (None if turns is None else torch.as_tensor(np.stack([t.Q for t in turns]))
                  for turns in (src_turns, tgt_turns))
        return target_travel(shift, scale, qs, qt)

    def _mirror_averaged(self, batch, parts):
        """(weights, centres, quats, trans) of the direct run averaged with the mirrored run's
        (``sfpt_warp.mirror``): (B, Nt, K), (B, K, 3), (B, K, 4) xyzw, (B, K, 3)."""
        from sfpt_warp.mirror import average_mirrored_run, mirror_pair_batch

        om = self.model(mirror_pair_batch(batch), cycle=False)
        W, C, q, t = parts
        mirrored = om.tgt_weights, om.tgt_centres, om.tgt_quat[:, None], om.tgt_trans[:, None]
        W, C, q, t = average_mirrored_run(batch.tgt_rest.verts, (W, C, q[:, None], t[:, None]), mirrored,
                                          n_verts=batch.tgt_rest.n_verts)
        return W, C, q[:, 0], t[:, 0]

    def _pose(self, tgt, W, C, q, t) -> torch.Tensor:
        """(B, Nt, 3) the targets posed by their part transforms (padded rows zero): LBS, or with
        :attr:`skinning` "rotation" the rotation blend, target by target."""
        from sfpt_warp.model import OPS

        if self.skinning == "linear":
            return OPS.lbs(tgt.verts, W, C, q, t, n_verts=tgt.n_verts)
        from sfpt_warp.rotation_skinning import rotation_blend_frames

        out = torch.zeros_like(tgt.verts)
        for b, n in enumerate(tgt.n_verts.tolist()):
            out[b, :n] = rotation_blend_frames(tgt.verts[b, :n], W[b, :n], C[b], q[b:b + 1], t[b:b + 1])[0]
        return out

    @staticmethod
    def _refined(parts, source, tgt, options: dict) -> tuple:
        """The parts (weights, centres, quats, trans) of the target with refined transforms (padded
        targets, counts respected); source = its (rotations, translations)."""
        from sfpt_warp.refine import refine_transforms

        W, C, q0, t0 = parts
        q, t, _ = refine_transforms(tgt.verts, W, C, q0, t0, tgt.edges, n_verts=tgt.n_verts,
                                    n_edges=tgt.n_edges, source=source, **options)
        return W, C, q, t
