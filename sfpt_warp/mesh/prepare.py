"""From a file's mesh to the network's mesh and back: weld -> normalise -> decimate, and inverses.

``prepare_for_network`` is what the pose-transfer pipeline calls on a target (or source) mesh.
The returned ``NetworkMesh`` knows how to
- bring file-frame points (the rest, or a posed frame with the same vertices) into network
  space at the network's resolution (``to_network``), and
- bring network-space results (positions or per-vertex values at the network's resolution)
  back onto every vertex of the file, in the file's axes and units (``to_file``,
  ``values_to_file``).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Callable

import numpy as np

from sfpt_warp.mesh.decimate import (DEFAULT_MAX_FACES, MapBack, build_map_back, decimate,
                                     identity_map_back)
from sfpt_warp.mesh.io import Mesh, axis_rotation
from sfpt_warp.mesh.normalize import Normalization, normalization
from sfpt_warp.mesh.validate import check_mesh, drop_degenerate_faces
from sfpt_warp.mesh.weld import weld


@dataclass
class NetworkMesh:
    """A mesh at the network's resolution, in network space, with the maps to and from the file.

    Unpacks as ``vertices, faces, norm, map_back = prepare_for_network(mesh)``.

    Attributes:
        vertices: (M, 3) float32 low-resolution vertices, normalised (rest bbox centre at the
            origin, height 1, +Y up, +Z front).
        faces: (F, 3) int64 low-resolution triangles (F <= max_faces unless decimation failed).
        norm: the rest mesh's Normalization (project frame, file units).
        map_back: MapBack from the M low-resolution vertices to the N file vertices
            (network space).
        map_down: MapBack from the welded full-resolution mesh to the M low-resolution
            vertices (network space), for posed frames of the same mesh. Built on first use
            (a closest-point search: a pose transfer's target never needs it).
        weld_map: (N,) int64 file vertex -> welded vertex.
        weld_first: (W,) int64 a file vertex of each welded vertex (its representative).
        up, front: the file's declared axes.
        warnings: check_mesh's warnings for the input.
        decimated: whether the mesh was decimated (False: welded mesh used as is).
    """

    vertices: np.ndarray
    faces: np.ndarray
    norm: Normalization
    map_back: MapBack
    _map_down: MapBack | Callable[[], MapBack]  # a MapBack, or what builds it on first use
    weld_map: np.ndarray
    weld_first: np.ndarray
    up: str = "+y"
    front: str = "+z"
    warnings: tuple[str, ...] = ()
    decimated: bool = False

    def __iter__(self):
        return iter((self.vertices, self.faces, self.norm, self.map_back))

    @property
    def map_down(self) -> MapBack:
        if not isinstance(self._map_down, MapBack):
            self._map_down = self._map_down()
        return self._map_down

    @property
    def n_file_verts(self) -> int:
        return int(len(self.weld_map))

    def to_network(self, file_points: np.ndarray) -> np.ndarray:
        """(N, 3) file-frame points of this mesh (e.g. a posed frame) -> (M, 3) float32 network space.

        The file's axes are rotated away, the *rest* normalisation applied, seams welded
        (representative vertices) and the result carried to the low-resolution vertices.
        """
        p = np.asarray(file_points, dtype=np.float64).reshape(-1, 3)
        if len(p) != self.n_file_verts:
            from sfpt_warp.errors import InputError

            raise InputError(f"expected {self.n_file_verts} vertices (the prepared mesh's), got "
                             f"{len(p)}")
        q = self.norm.apply(p @ axis_rotation(self.up, self.front).T)[self.weld_first]
        return np.asarray(self.map_down.apply_positions(q), dtype=np.float32)

    def to_file(self, network_positions):
        """(…, M, 3) network-space positions -> (…, N, 3) file vertices, file axes and units.

        numpy or torch (device kept, differentiable).
        """
        full = self.norm.invert(self.map_back.apply_positions(network_positions))
        r = axis_rotation(self.up, self.front)  # project = r @ file  ->  file = r.T @ project
        if isinstance(full, np.ndarray):
            return full @ r
        import torch

        return full @ torch.as_tensor(r, dtype=full.dtype, device=full.device)

    def values_to_file(self, values):
        """(…, M, D) per-vertex values (weights, ...) -> (…, N, D) on the file's vertices."""
        return self.map_back.apply(values)


def prepare_for_network(mesh: Mesh | tuple[np.ndarray, np.ndarray],
                        max_faces: int = DEFAULT_MAX_FACES, weld_tol: float = 1e-6,
                        name: str = "target", device: str | None = None) -> NetworkMesh:
    """Weld -> normalise -> decimate a mesh for the network, keeping exact maps back.

    Args:
        mesh: a loaded ``Mesh`` (project frame; its ``up`` / ``front`` are remembered for
            ``to_file``) or a (vertices (N, 3), faces (F, 3)) pair in the project frame.
        max_faces: the network's face budget (default 5000).
        weld_tol: weld tolerance relative to the bbox diagonal.
        name: the mesh's role in check_mesh's messages ("target", "source rest", ...).
        device: the Warp device of the closest-point searches of the maps (``closest_triangles``;
            None: Warp's CPU backend). The pose-transfer pipeline passes its CUDA device.
    Returns:
        NetworkMesh (see its attributes; ``warnings`` = check_mesh's). Raises InputError for
        unusable meshes (check_mesh).
    """
    if isinstance(mesh, Mesh):
        v, f, path, up, front = mesh.vertices, mesh.faces, mesh.path, mesh.up, mesh.front
    else:
        v, f = mesh
        path, up, front = None, "+y", "+z"
    warnings = tuple(check_mesh(v, f, path=path, name=name))  # before any conversion: raw input
    v = np.asarray(v, dtype=np.float64)
    f = np.asarray(f, dtype=np.int64)
    norm = normalization(v, path=path)
    wv, wf, wmap = weld(v, f, tol=weld_tol)
    first = np.full(len(wv), len(v), dtype=np.int64)
    np.minimum.at(first, wmap, np.arange(len(v)))
    wv = norm.apply(wv)
    wf = drop_degenerate_faces(wv, wf)
    if len(wf) == 0:
        from sfpt_warp.errors import InputError

        raise InputError("every face is degenerate after welding: nothing to pose", path)
    lv, lf = decimate(wv, wf, max_faces)
    decimated = len(lf) < len(wf)
    if decimated:
        map_back = build_map_back(wv, lv, lf, device=device).compose(wmap)
        map_down = partial(build_map_back, lv, wv, wf, device=device)  # built lazily (NetworkMesh.map_down)
    else:
        lv, lf = wv, wf
        map_back = identity_map_back(wmap, lf)
        map_down = identity_map_back(np.arange(len(wv)), wf)
    return NetworkMesh(lv.astype(np.float32), lf, norm, map_back, map_down, wmap, first, up,
                       front, warnings, decimated)
