"""The predicted skinning weights of a mesh in many pieces, smoothed over its edges and across
the pieces that touch (inference only).

EdgeConv passes no message between a mesh's connected pieces, so on a kitbashed character (a
rigged character modelled as dozens of separate pieces: armour plates, pockets, straps, boots)
the skinning predictor's weights are speckled within the small pieces and unrelated across
pieces that touch; linear blend skinning then throws those vertices far out (spikes).
:func:`smooth_piece_weights` averages each vertex's weights with its neighbours' (mesh edges,
plus pairs of vertices of different pieces closer than :data:`BRIDGE` median edge lengths) for
:data:`ITERATIONS` rounds, on meshes whose largest piece holds less than
``sfpt_warp.model.WHOLE_PIECE`` (half) of the vertices only: a body in one main piece (every
anny body; the fox) keeps its weights bit for bit.

Measured (docs/results.md, session 25): on the test humanoids the mean edge-length change falls
from 30.7 % to 9.5 % (the ground truth's own 4.35 %) and PMD from 4.694 to 4.655; every
validation set in one piece unchanged, the kitbashed validation characters 5.6885 → 5.5204.
The encoder's part pooling keeps the raw weights (the decoder was trained on those).
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["BRIDGE", "ITERATIONS", "smooth_piece_weights", "smoothing_graph"]

ITERATIONS = 10  # rounds of neighbour averaging (5 / 10 / 20 on the kitbashed validation characters: 5.53 / 5.52 / 5.61)
BRIDGE = 1.0  # vertices of different pieces closer than this many median edge lengths average too (2: 5.57, 4: 5.81)


def smoothing_graph(mesh, labels: list[np.ndarray], which: np.ndarray, bridge: float = BRIDGE
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """The directed averaging graph (dst, src) in the batch's global indices ``b · N + i``: the
    EdgeConv lists (both directions of every edge, a self-loop per vertex) plus, for the meshes
    ``which`` (B,) bool, both directions of every pair of vertices in different pieces (``labels``)
    closer than ``bridge`` × the mesh's median edge length at rest (``labels``:
    ``sfpt_warp.batch.piece_labels``)."""
    from scipy.spatial import cKDTree

    dst, src = [mesh.nbr_dst], [mesh.nbr_src]
    N = mesh.max_verts
    if bridge > 0 and which.any():
        verts = mesh.verts.detach().cpu().numpy().astype(np.float64)
        edges, n_edges = mesh.edges.detach().cpu().numpy(), mesh.n_edges.detach().cpu().numpy()
        for b in np.nonzero(which)[0]:
            lab = labels[b]
            v = verts[b, : len(lab)]
            e = edges[b, : int(n_edges[b] if len(n_edges) == len(labels) else n_edges[0])]
            if len(e) == 0:
                continue
            radius = bridge * float(np.median(np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)))
            pairs = cKDTree(v).query_pairs(radius, output_type="ndarray")
            pairs = pairs[lab[pairs[:, 0]] != lab[pairs[:, 1]]] + b * N
            if len(pairs):
                dev = mesh.nbr_dst.device
                dst += [torch.as_tensor(pairs[:, 0], device=dev), torch.as_tensor(pairs[:, 1], device=dev)]
                src += [torch.as_tensor(pairs[:, 1], device=dev), torch.as_tensor(pairs[:, 0], device=dev)]
    return torch.cat(dst), torch.cat(src)


def smooth_piece_weights(W: torch.Tensor, mesh, iterations: int = ITERATIONS, bridge: float = BRIDGE
                         ) -> torch.Tensor:
    """Skinning weights W (B, N, K) of the ``MeshBatch`` mesh, smoothed where it is in many pieces.

    Each round replaces every vertex's weights by the mean over itself and its neighbours in
    :func:`smoothing_graph` (rows stay on the simplex: a mean of simplex rows). Meshes whose
    largest piece holds at least ``sfpt_warp.model.WHOLE_PIECE`` of the vertices, and padded
    rows, are returned unchanged; so is everything with ``iterations`` 0."""
    from sfpt_warp.batch import largest_piece_fraction, piece_labels
    from sfpt_warp.model import WHOLE_PIECE

    if iterations <= 0:
        return W
    labels = piece_labels(mesh)
    which = largest_piece_fraction(mesh, labels) < WHOLE_PIECE
    if not which.any():
        return W
    B, N, K = W.shape
    dst, src = smoothing_graph(mesh, labels, which, bridge)
    deg = torch.bincount(dst, minlength=B * N).clamp_min(1).to(W.dtype)[:, None]
    flat = W.reshape(B * N, K)
    for _ in range(iterations):
        flat = torch.zeros_like(flat).index_add_(0, dst, flat[src]) / deg
    smoothed = flat.reshape(B, N, K) * mesh.mask.unsqueeze(-1).to(W.dtype)
    return torch.where(torch.as_tensor(which, device=W.device)[:, None, None], smoothed, W)
