"""SFPT run in halves on one (source, target) pair: what each rest mesh gives alone (skinning
weights, rest encoding, part centres) computed once, then the pose half per frame, frames batched;
all in network space (+Y up, +Z front, height 1) on the model's device."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Sequence

import numpy as np
import torch

__all__ = ["MeshHalf", "Prediction", "RestHalves", "lbs_frames", "mesh_half", "mesh_halves", "pair_halves",
           "predict_transforms", "rest_halves"]



@dataclass
class Prediction:
    """Network-space outputs for T frames of one (source, target) pair (torch, on the device).

    Attributes:
        weights: (M, K) target skinning weights on its network vertices.
        centres: (K, 3) target part centres (network space).
        quats: (T, K, 4) xyzw, translations: (T, K, 3): target part transforms.
        src_rot: (T, K, 3, 3), src_trans: (T, K, 3): source part transforms (Procrustes and the
            joint fit); after ``PoseTransfer``'s heading correction, expressed in the target's
            frame (they serve as the refinement's pseudo ground truth on the target).
        refine_info: what ``refine_transforms`` reported, or None.
        cycle_errors: (T,) cycle-check errors (% of the source's height), or None.
        cycle_source: (T, N_s) the round-trip distances on the source file's vertices (same
            units; the preview's colours), or None.
        src_centres: (K, 3) the source's part centres in the frame the network saw it in (its
            heading turn's canonical frame where ``PoseTransfer`` turned it), or None.
    """

    weights: torch.Tensor
    centres: torch.Tensor
    quats: torch.Tensor
    translations: torch.Tensor
    src_rot: torch.Tensor
    src_trans: torch.Tensor
    refine_info: Any = None
    cycle_errors: np.ndarray | None = None
    cycle_source: np.ndarray | None = None
    src_centres: torch.Tensor | None = None

    @property
    def rotations(self) -> torch.Tensor:
        """(T, K, 3, 3) rotation matrices of ``quats``."""
        from sfpt_warp.model import quaternion_to_matrix

        return quaternion_to_matrix(self.quats)


def _progress(total: int, desc: str):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="frame", disable=None, leave=False)


@dataclass
class RestHalves:
    """What SFPT computes from the two rest meshes alone (network space, on the model's device):
    the source's skinning weights ``Ws`` (1, Ms, K) and their column-normalised pooling weights
    ``Ws_pool``, the target's ``Wt`` (1, Mt, K), the encodings ``z_rest`` / ``z_tgt`` (1, K, 128),
    the target's part centres ``centres`` and the source's ``src_centres`` (1, K, 3)."""

    Ws: torch.Tensor
    Ws_pool: torch.Tensor
    Wt: torch.Tensor
    z_rest: torch.Tensor
    z_tgt: torch.Tensor
    centres: torch.Tensor
    src_centres: torch.Tensor


@dataclass
class MeshHalf:
    """What SFPT computes from one rest mesh alone (network space, on the model's device): its
    skinning weights ``W`` (1, M, K), their column-normalised pooling weights ``W_pool``, its
    rest encoding ``z`` (1, K, 128) and its part centres (1, K, 3). Independent of the other
    character (eval mode), so a mesh's half serves it as a source and as a target."""

    W: torch.Tensor
    W_pool: torch.Tensor
    z: torch.Tensor
    centres: torch.Tensor


@torch.no_grad()
def mesh_half(model, rest) -> MeshHalf:
    """The rest-mesh half of SFPT for one mesh (``MeshBatch`` of one mesh)."""
    from sfpt_warp.model import OPS

    _, W, W_pool = model.skinning(rest)
    z = model.encoder(rest, W_pool)
    centres = OPS.part_centroids(rest.verts, W.to(rest.verts.dtype), n_verts=rest.n_verts)  # (1, K, 3)
    return MeshHalf(W, W_pool, z, centres)


@torch.no_grad()
def mesh_halves(model, rests) -> list[MeshHalf]:
    """:func:`mesh_half` of several meshes (one-mesh ``MeshBatch``es) as one padded network batch:
    the same halves (eval mode: every layer acts per mesh; tested), about half the operations for
    two meshes, which is host time on a GPU (on the CPU, where the arithmetic dominates, the
    padding of the smaller mesh would cost more than it saves: :class:`PoseTransfer` batches
    only on CUDA)."""
    from sfpt_warp.batch import stack_meshes

    if len(rests) == 1:
        return [mesh_half(model, rests[0])]
    both = mesh_half(model, stack_meshes(rests))
    out = []
    for j, r in enumerate(rests):
        n = r.max_verts
        out.append(MeshHalf(both.W[j:j + 1, :n].contiguous(), both.W_pool[j:j + 1, :n].contiguous(),
                            both.z[j:j + 1].contiguous(), both.centres[j:j + 1].contiguous()))
    return out


def pair_halves(src: MeshHalf, tgt: MeshHalf) -> RestHalves:
    """The :class:`RestHalves` of a (source, target) pair from the two meshes' halves."""
    return RestHalves(src.W, src.W_pool, tgt.W.to(tgt.centres.dtype), src.z, tgt.z, tgt.centres, src.centres)


def rest_halves(model, src_rest, tgt_rest) -> RestHalves:
    """The rest-mesh half of SFPT for one source and one target (``MeshBatch`` of one mesh each)."""
    return pair_halves(mesh_half(model, src_rest), mesh_half(model, tgt_rest))


@torch.no_grad()
def predict_transforms(model, src_rest, src_frames: Sequence[np.ndarray], src_faces: np.ndarray,
                       tgt_rest, batch_size: int = 8, halves: RestHalves | None = None) -> Prediction:
    """SFPT's prediction for T posed frames of one source and one target, rest halves computed once.

    Same result as ``model.transfer`` on each frame (tested), but the skinning of both rest
    meshes and the encodings of the source rest and the target run once (or not at all when
    ``halves`` from :func:`rest_halves` is given); only the posed source is encoded per frame,
    ``batch_size`` frames per batch (B = frames).
    Args:
        model: an ``SFPT`` in eval mode.
        src_rest, tgt_rest: ``MeshBatch`` of one mesh each (network space), on the model's device.
        src_frames: T arrays (M_s, 3) of the posed source at the network's resolution.
        src_faces: (F_s, 3) the source's network faces.
        batch_size: frames per network batch.
        halves: this pair's :class:`RestHalves` (None = computed here).
    """
    from sfpt_warp.batch import collate_frames

    h = rest_halves(model, src_rest, tgt_rest) if halves is None else halves
    src_c = h.src_centres
    quats, trans, s_rot, s_trans = [], [], [], []
    bar = _progress(len(src_frames), "network") if len(src_frames) > batch_size else None
    for a in range(0, len(src_frames), batch_size):
        chunk = src_frames[a:a + batch_size]
        B = len(chunk)
        posed = collate_frames(src_rest, chunk, src_faces, "posed source")  # the rest's graph, no new edges
        rest_b = replace(src_rest, verts=src_rest.verts.expand(B, -1, -1).contiguous(),
                         n_verts=src_rest.n_verts.expand(B).contiguous())
        R, t, _, tq, tt = model.pose_parts(rest_b, posed, h.Ws.expand(B, -1, -1).contiguous(),
                                           h.Ws_pool.expand(B, -1, -1).contiguous(), src_c.expand(B, -1, -1),
                                           h.z_rest.expand(B, -1, -1), h.z_tgt.expand(B, -1, -1), tgt_rest,
                                           h.centres.expand(B, -1, -1))
        quats.append(tq)
        trans.append(tt)
        s_rot.append(R)
        s_trans.append(t)
        if bar is not None:
            bar.update(B)
    if bar is not None:
        bar.close()
    return Prediction(h.Wt[0], h.centres[0], torch.cat(quats), torch.cat(trans), torch.cat(s_rot),
                      torch.cat(s_trans), src_centres=src_c[0])


def lbs_frames(verts: torch.Tensor, weights: torch.Tensor, centres: torch.Tensor,
               quats: torch.Tensor, trans: torch.Tensor) -> torch.Tensor:
    """LBS of one rest mesh (M, 3) by T frames of part transforms -> (T, M, 3) (Warp op)."""
    from sfpt_warp.model import OPS

    T = quats.shape[0]
    return OPS.lbs(verts.expand(T, -1, -1).contiguous(), weights.contiguous(),
                   centres.expand(T, -1, -1).contiguous(), quats.contiguous(), trans.contiguous())
