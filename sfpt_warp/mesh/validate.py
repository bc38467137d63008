"""Input validation for meshes: fatal problems raise InputError, fixable ones come back as warnings.

Fatal (``InputError``, message = file + problem + what to do): no vertices, no faces,
NaN / Inf coordinates, face indices out of range, malformed arrays.
Warnings (returned as strings; the pipeline logs them and goes on): degenerate faces (dropped
from the graph by ``drop_degenerate_faces``), unreferenced vertices (mapped back by closest
point), several connected components (counted with coincident vertices merged, as the network
sees the mesh), a tiny or huge scale.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from sfpt_warp.errors import InputError
from sfpt_warp.mesh.weld import weld

MIN_HEIGHT = 1e-4
MAX_HEIGHT = 1e4


def degenerate_faces(vertices: np.ndarray, faces: np.ndarray, rel_area: float = 1e-14
                     ) -> np.ndarray:
    """(F,) bool: faces with a repeated index or area < rel_area x bbox diagonal^2."""
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(f) == 0:
        return np.zeros(0, dtype=bool)
    rep = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    diag2 = float(np.sum((v.max(axis=0) - v.min(axis=0)) ** 2)) if len(v) else 0.0
    area2 = np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    return rep | (area2 <= 2.0 * rel_area * diag2)


def drop_degenerate_faces(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F', 3) int64: ``faces`` without degenerate ones (for the graph and decimation)."""
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    return f[~degenerate_faces(vertices, f)]


def connected_component_labels(n_verts: int, faces: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected components of the face graph: (count, (N,) int labels).

    Unreferenced vertices are components of their own.
    """
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]]], axis=0)
    g = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n_verts, n_verts))
    return connected_components(g, directed=False)


def check_mesh(vertices, faces, path: str | None = None, name: str = "target") -> list[str]:
    """Check a mesh before it enters the pipeline.

    Args:
        vertices: (N, 3) float positions (file units, project frame).
        faces: (F, 3) int triangles.
        path: the source file (named in messages), or None.
        name: the mesh's role in messages ("target", "source", ...).
    Returns:
        Warnings (possibly empty), each a full sentence: degenerate faces, unreferenced
        vertices, several components, tiny / huge height.
    Raises:
        InputError: wrong shapes, no vertices, no faces, NaN / Inf coordinates, face indices
        out of range.
    """
    v = np.asarray(vertices)
    f = np.asarray(faces)
    what = f"the {name} mesh"
    if v.ndim != 2 or v.shape[1] != 3:
        raise InputError(f"{what}: vertices must be an (N, 3) array, got shape {v.shape}", path)
    if f.size and (f.ndim != 2 or f.shape[1] != 3):
        raise InputError(f"{what}: faces must be an (F, 3) triangle array, got shape {f.shape}",
                         path)
    if len(v) == 0:
        raise InputError(f"{what} is empty (no vertices): check that the file holds the "
                         "character's geometry", path)
    if f.size == 0:
        raise InputError(f"{what} has {len(v)} vertices but no faces: a point cloud cannot be "
                         "posed; export the mesh with its triangles", path)
    if not np.issubdtype(f.dtype, np.integer):
        if not np.all(np.isfinite(f)) or not np.all(f == np.round(f)):
            raise InputError(f"{what}: face indices must be integers", path)
    f = f.astype(np.int64)
    bad = ~np.isfinite(np.asarray(v, dtype=np.float64)).all(axis=1)
    if bad.any():
        idx = np.nonzero(bad)[0]
        raise InputError(f"{what} has {len(idx)} vertices with NaN or Inf coordinates (first: "
                         f"vertex {idx[0]}): repair or re-export the mesh", path)
    if f.min() < 0 or f.max() >= len(v):
        off = int(f.min()) if f.min() < 0 else int(f.max())
        raise InputError(f"{what}: face index {off} is out of range for {len(v)} vertices: the "
                         "faces do not belong to these vertices; re-export the mesh", path)
    v = np.asarray(v, dtype=np.float64)
    warnings: list[str] = []
    deg = degenerate_faces(v, f)
    if deg.any():
        warnings.append(f"{what}: {int(deg.sum())} of {len(f)} faces are degenerate (zero area "
                        "or repeated corners); they are ignored for the graph")
    used = np.zeros(len(v), dtype=bool)
    used[f[~deg].reshape(-1)] = True
    if (~used).any():
        warnings.append(f"{what}: {int((~used).sum())} of {len(v)} vertices are not used by any "
                        "face; they follow the nearest surface point")
    good = f[~deg]
    if len(good) and used.any() and len(np.unique(connected_component_labels(len(v), good)[1][used])) > 1:
        # pieces as the network sees them: coincident vertices merged (UV / normal seams split
        # a game asset's surface into many islands that are one piece once welded); a mesh in one
        # piece before merging is one after it (the weld only for those that are not)
        _, welded, to_welded = weld(v, good)
        n_comp, labels = connected_component_labels(int(to_welded.max()) + 1, welded)
        sizes = np.bincount(labels[np.unique(to_welded[used])], minlength=n_comp)  # merged vertices
        sizes = sizes[sizes > 0]
        if len(sizes) > 1:
            warnings.append(f"{what} has {len(sizes)} connected components (coincident vertices "
                            f"merged; the largest holds {100 * sizes.max() / sizes.sum():.0f} % of "
                            "the vertices)")
    height = float(np.ptp(v[:, 1]))
    if height < MIN_HEIGHT:
        warnings.append(f"{what} is only {height:.3g} units tall (Y extent): is the up axis "
                        "right (declare up=/front=) and the scale sensible?")
    elif height > MAX_HEIGHT:
        warnings.append(f"{what} is {height:.3g} units tall (Y extent): unusually large; check "
                        "the file's units")
    return warnings


def check_pair(rest, posed, path: str | None = None, name: str = "source") -> None:
    """Check that a posed frame matches its rest mesh (same vertex count, finite, (N, 3)).

    Raises:
        InputError: naming ``path`` and the two counts when they differ.
    """
    r = np.asarray(rest)
    p = np.asarray(posed)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"the posed {name} must be an (N, 3) array, got shape {p.shape}", path)
    if r.ndim != 2 or len(r) != len(p):
        raise InputError(f"the posed {name} has {len(p)} vertices but its rest mesh has "
                         f"{len(r) if r.ndim == 2 else r.shape}: the pose must come from the same "
                         "mesh (same vertices, same order)", path)
    if not np.isfinite(np.asarray(p, dtype=np.float64)).all():
        raise InputError(f"the posed {name} has NaN or Inf coordinates", path)
