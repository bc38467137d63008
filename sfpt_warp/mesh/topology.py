"""Mesh topology in numpy: unique undirected edges and area-weighted vertex normals."""

from __future__ import annotations

import numpy as np


def unique_edges(faces: np.ndarray, n_verts: int | None = None) -> np.ndarray:
    """Unique undirected edges of a triangle mesh.

    Args:
        faces: (F, 3) integer vertex indices. Degenerate faces contribute their distinct edges.
        n_verts: if given, indices must be < n_verts (checked).
    Returns:
        (E, 2) int64, each row sorted (i < j), rows sorted lexicographically; self-edges dropped.
    """
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if n_verts is not None and faces.size and (faces.max() >= n_verts or faces.min() < 0):
        raise ValueError(f"face index out of range [0, {n_verts})")
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]], axis=0)
    e = np.sort(e, axis=1)
    e = e[e[:, 0] != e[:, 1]]
    if e.size == 0:
        return np.zeros((0, 2), dtype=np.int64)
    return np.unique(e, axis=0)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals.

    Args:
        vertices: (N, 3) float positions.
        faces: (F, 3) integer indices (counter-clockwise = outward).
    Returns:
        (N, 3) float32 unit normals; vertices with no (non-degenerate) face get (0, 0, 0).
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    n = np.zeros_like(v)
    if len(f):
        fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # length = 2 * area
        for c in range(3):
            np.add.at(n, f[:, c], fn)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    out = np.divide(n, length, out=np.zeros_like(n), where=length > 1e-20)
    return out.astype(np.float32)
