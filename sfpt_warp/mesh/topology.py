"""Mesh topology in numpy: unique undirected edges, 1-ring neighbours, area-weighted normals.

All functions are vectorised and robust to unreferenced vertices, degenerate faces (repeated
corners or zero area) and any number of connected components.
"""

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
    if faces.size and faces.min() < 0:
        raise ValueError("negative face index")
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]], axis=0)
    e = np.sort(e, axis=1)
    e = e[e[:, 0] != e[:, 1]]
    if e.size == 0:
        return np.zeros((0, 2), dtype=np.int64)
    base = int(e.max()) + 1
    key = np.unique(e[:, 0] * base + e[:, 1])  # sorted = lexicographic order of (i, j)
    return np.stack([key // base, key % base], axis=1)


def one_ring(edges: np.ndarray, n_verts: int) -> tuple[np.ndarray, np.ndarray]:
    """1-ring neighbours in CSR form from undirected edges.

    Args:
        edges: (E, 2) int unique undirected edges (``unique_edges``).
        n_verts: N; vertices without edges get an empty ring.
    Returns:
        offsets (N + 1,) int64 and neighbours (2E,) int64: the ring of vertex i is
        ``neighbours[offsets[i]:offsets[i + 1]]``, sorted ascending.
    """
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    src = np.concatenate([e[:, 0], e[:, 1]])
    dst = np.concatenate([e[:, 1], e[:, 0]])
    order = np.lexsort((dst, src))
    counts = np.bincount(src, minlength=n_verts)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return offsets, dst[order]


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals.

    Args:
        vertices: (N, 3) float positions.
        faces: (F, 3) integer indices (counter-clockwise = outward).
    Returns:
        (N, 3) float32 unit normals; vertices with no (non-degenerate) face get (0, 0, 0).
    """
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    n = np.zeros_like(v)
    if len(f):
        fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # length = 2 * area
        idx = f.reshape(-1)
        for d in range(3):
            n[:, d] = np.bincount(idx, np.repeat(fn[:, d], 3), minlength=len(v))
    length = np.linalg.norm(n, axis=1, keepdims=True)
    out = np.divide(n, length, out=np.zeros_like(n), where=length > 1e-20)
    return out.astype(np.float32)
