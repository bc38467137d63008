"""Meshes in and out: reading without reordering, welding, normalising, decimating, topology."""

from sfpt_warp.mesh.decimate import (DEFAULT_MAX_FACES, MapBack, build_map_back,
                                     closest_point_on_triangles, closest_triangles, decimate)
from sfpt_warp.mesh.io import (Mesh, MeshPiece, axis_rotation, from_project_frame, load_mesh,
                               save_mesh, to_project_frame)
from sfpt_warp.mesh.normalize import Normalization, normalization
from sfpt_warp.mesh.prepare import NetworkMesh, prepare_for_network
from sfpt_warp.mesh.topology import one_ring, unique_edges, vertex_normals
from sfpt_warp.mesh.validate import check_mesh, check_pair, drop_degenerate_faces
from sfpt_warp.mesh.weld import unweld, weld

__all__ = [
    "DEFAULT_MAX_FACES", "MapBack", "Mesh", "MeshPiece", "NetworkMesh", "Normalization",
    "axis_rotation", "build_map_back", "check_mesh", "check_pair", "closest_point_on_triangles",
    "closest_triangles", "decimate", "drop_degenerate_faces", "from_project_frame", "load_mesh",
    "normalization", "one_ring", "prepare_for_network", "save_mesh", "to_project_frame",
    "unique_edges", "unweld", "vertex_normals", "weld",
]
