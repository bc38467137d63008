"""Welding by position: merge coincident vertices (UV / normal seams) for the graph, keep the map.

Game assets split vertices wherever UVs or normals are discontinuous; the network needs one
vertex per surface point. ``weld`` merges vertices closer than a tolerance and returns the map
from the file's vertices to the welded ones, so that a result on the welded mesh comes back
1:1 onto the file as ``result[map]``.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from sfpt_warp.errors import InputError


def weld(vertices: np.ndarray, faces: np.ndarray, tol: float = 1e-6
         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Merge vertices closer than ``tol`` x the bounding-box diagonal.

    Groups are the connected components of the "closer than the tolerance" graph (so a chain
    of near points merges as one: harmless at the default 1e-6). Each group is represented by
    its first file vertex (its position is kept exactly); welded vertices are numbered in order
    of first appearance, so an already-welded mesh comes back unchanged (``map`` = identity).

    Args:
        vertices: (N, 3) float positions (finite; see ``check_mesh``).
        faces: (F, 3) int triangles.
        tol: merge distance relative to the bounding-box diagonal (0 = exact duplicates only).
    Returns:
        welded_vertices: (M, 3) float64, M <= N.
        welded_faces: (F, 3) int64, the same faces in the same order, re-indexed (a face can
            become degenerate when two of its corners merge; ``drop_degenerate_faces``).
        map: (N,) int64 file vertex -> welded vertex, ``welded_vertices[map] ~ vertices``.
    """
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if not np.isfinite(v).all():
        raise InputError("cannot weld: vertex coordinates contain NaN or Inf (run check_mesh)")
    n = len(v)
    if n == 0:
        return v.copy(), f.copy(), np.zeros(0, dtype=np.int64)
    diag = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))
    if tol > 0 and diag > 0:
        pairs = cKDTree(v).query_pairs(tol * diag, output_type="ndarray")
    else:  # exact duplicates only
        _, inv = np.unique(v, axis=0, return_inverse=True)
        order = np.argsort(inv.reshape(-1), kind="stable")
        inv_s = inv.reshape(-1)[order]
        same = inv_s[1:] == inv_s[:-1]
        pairs = np.stack([order[:-1][same], order[1:][same]], axis=1)
    if len(pairs) == 0:
        return v.copy(), f.copy(), np.arange(n, dtype=np.int64)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, comp = connected_components(graph, directed=False)
    # number groups by first appearance, representative = first member
    first = np.full(comp.max() + 1, n, dtype=np.int64)
    np.minimum.at(first, comp, np.arange(n))
    rank = np.empty_like(first)
    rank[np.argsort(first, kind="stable")] = np.arange(len(first))
    mapping = rank[comp]
    welded = v[np.sort(first)]
    return welded, mapping[f] if f.size else f.copy(), mapping.astype(np.int64)


def unweld(values, mapping: np.ndarray):
    """Values on welded vertices (…, M, D) -> the file's vertices (…, N, D): ``values[..., map, :]``.

    Works for numpy arrays and torch tensors (indices moved to the tensor's device).
    """
    if hasattr(values, "device") and not isinstance(values, np.ndarray):  # torch
        import torch

        idx = torch.as_tensor(np.asarray(mapping), dtype=torch.long, device=values.device)
        return values.index_select(-2, idx)
    return np.asarray(values)[..., np.asarray(mapping), :]
