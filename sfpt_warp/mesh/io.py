"""Reading and writing plain triangle geometry without reordering vertices.

Formats: OBJ, OFF (own parsers), PLY, STL (trimesh, ``process=False, maintain_order=True``),
glTF / GLB (own reader: accessors, scene-graph flattening, node transforms). What "the file's
vertex order" means per format (docs/meshes.md):

- OBJ: the ``v`` lines in file order, all of them (unreferenced ones included); ``vt``/``vn``
  indices are ignored, so vertices are never split at UV seams on load (the GLB export reads
  the materials and, where each vertex has one, the texture coordinates: ``obj_look``).
- OFF, PLY: the vertex list in file order.
- STL: a triangle soup; the vertices are the 3F triangle corners in file order (vertex
  ``3f + c`` is corner ``c`` of facet ``f``). Weld them (``sfpt_warp.mesh.weld``) for a graph.
- glTF / GLB: the POSITION accessors of every triangle primitive of every mesh node of the
  default scene, concatenated by ascending node index, then primitive order (the order of
  ``sfpt_warp.rig.gltf``); a mesh used by two nodes appears twice. Node transforms applied;
  skinned meshes in their bind pose (``load_gltf_primitives``).

Faces keep the file's order (each polygon fan-triangulated in place) for OBJ, OFF, STL, glTF;
PLY faces come in trimesh's order (triangles of the same polygon size grouped).

All positions are returned in the project frame (+Y up, +Z front, docs/conventions.md): the
``up`` / ``front`` arguments declare the file's axes and are rotated away on load and back on
save. Units are untouched.
"""

from __future__ import annotations

import json
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sfpt_warp.atomic import atomic_path
from sfpt_warp.errors import InputError
from sfpt_warp.mesh.gltf_file import (GltfDocument, inverse_binds, node_local, primitive_faces, read_gltf,
                                      skin_attributes, skin_bind_frames)

MESH_EXTENSIONS = (".obj", ".off", ".ply", ".stl", ".gltf", ".glb")

_AXES = {
    "+x": (1.0, 0.0, 0.0), "-x": (-1.0, 0.0, 0.0),
    "+y": (0.0, 1.0, 0.0), "-y": (0.0, -1.0, 0.0),
    "+z": (0.0, 0.0, 1.0), "-z": (0.0, 0.0, -1.0),
}


# ----------------------------------------------------------------------------- conventions
def axis_rotation(up: str = "+y", front: str = "+z") -> np.ndarray:
    """Rotation from a file's axis convention into the project frame (+Y up, +Z front).

    Args:
        up: the file's up axis, one of "+x", "-x", "+y", "-y", "+z", "-z".
        front: the direction the character faces in the file, perpendicular to ``up``.
    Returns:
        (3, 3) float64 proper rotation R with ``v_project = R @ v_file``. Examples:
        ("+y", "+z") -> identity (glTF); ("+z", "-y") -> anny / Blender characters.
    """
    try:
        u = np.array(_AXES[up.strip().lower()])
        f = np.array(_AXES[front.strip().lower()])
    except (KeyError, AttributeError):
        raise InputError(f"axis convention up={up!r}, front={front!r}: each must be one of "
                         f"{', '.join(_AXES)}") from None
    if abs(float(u @ f)) > 0.5:
        raise InputError(f"axis convention up={up!r}, front={front!r}: up and front must be "
                         "perpendicular axes (e.g. up='+z', front='-y')")
    left = np.cross(u, f)  # +X = the character's left = up x front (right-handed)
    return np.stack([left, u, f]).astype(np.float64)


def to_project_frame(points: np.ndarray, up: str = "+y", front: str = "+z") -> np.ndarray:
    """(…, 3) points in the file's axes -> project frame (+Y up, +Z front)."""
    return np.asarray(points, dtype=np.float64) @ axis_rotation(up, front).T


def from_project_frame(points: np.ndarray, up: str = "+y", front: str = "+z") -> np.ndarray:
    """(…, 3) points in the project frame -> the file's axes (inverse of to_project_frame)."""
    return np.asarray(points, dtype=np.float64) @ axis_rotation(up, front)


# ----------------------------------------------------------------------------- data
@dataclass
class MeshPiece:
    """A contiguous block of a loaded mesh that came from one source element.

    Attributes:
        name: glTF "<node name>/<primitive index>", OBJ object/group name, or the file stem.
        vertex_start, vertex_count: the block's rows in ``Mesh.vertices``.
        face_start, face_count: the block's rows in ``Mesh.faces``.
        node: glTF node index (-1 for other formats).
        mesh: glTF mesh index (-1 for other formats).
        primitive: glTF primitive index within the mesh (-1 for other formats).
        skinned: True when the glTF node has a skin (placed as ``load_gltf_primitives`` says).
        placement: glTF only: (4, 4) the matrix that placed the block's file positions (before
            the axes; ``GltfPrimitive.placement``), None where they were skinned or not glTF.
    """

    name: str
    vertex_start: int
    vertex_count: int
    face_start: int
    face_count: int
    node: int = -1
    mesh: int = -1
    primitive: int = -1
    skinned: bool = False
    placement: np.ndarray | None = None


@dataclass
class Mesh:
    """A triangle mesh as read from a file, in the project frame, file vertex order kept.

    Attributes:
        vertices: (N, 3) float64 positions, +Y up, +Z front, the file's units.
        faces: (F, 3) int64 triangles into ``vertices`` (counter-clockwise = outward).
        path: the source file, or None.
        up, front: the axis convention declared for the file (to write results back).
        pieces: per source element (glTF primitive, OBJ group, ...) vertex / face blocks.
    """

    vertices: np.ndarray
    faces: np.ndarray
    path: str | None = None
    up: str = "+y"
    front: str = "+z"
    pieces: list[MeshPiece] = field(default_factory=list)

    @property
    def n_verts(self) -> int:
        return int(len(self.vertices))

    @property
    def n_faces(self) -> int:
        return int(len(self.faces))

    def to_file_frame(self, points: np.ndarray) -> np.ndarray:
        """(…, 3) project-frame points (e.g. a posed result) -> this file's declared axes."""
        return from_project_frame(points, self.up, self.front)


# ----------------------------------------------------------------------------- helpers
def _fan(poly: list[int]) -> list[tuple[int, int, int]]:
    """Fan-triangulate one polygon (k >= 3 indices) in place: (p0, p_i, p_i+1)."""
    return [(poly[0], poly[i], poly[i + 1]) for i in range(1, len(poly) - 1)]


def _as_faces(tris) -> np.ndarray:
    return np.asarray(tris, dtype=np.int64).reshape(-1, 3)


def _check_faces_in_range(faces: np.ndarray, n: int, path) -> None:
    if faces.size and (faces.min() < 0 or faces.max() >= n):
        bad = int(faces.max()) if faces.max() >= n else int(faces.min())
        raise InputError(f"face index {bad} out of range for {n} vertices: the file is "
                         "corrupt or truncated; re-export it", path)


# ----------------------------------------------------------------------------- OBJ / OFF
def obj_index(i: int, count: int) -> int:
    """An OBJ index (1-based, or negative: relative to the ``count`` elements read so far) as a
    0-based one."""
    return i - 1 if i > 0 else count + i


def _read_obj(path: Path) -> tuple[np.ndarray, np.ndarray, list[MeshPiece]]:
    """OBJ: every ``v`` line in order; ``f`` polygons fan-triangulated; 1-based / negative indices."""
    verts: list[list[float]] = []
    tris: list[tuple[int, int, int]] = []
    groups: list[tuple[str, int]] = []  # (name, first face index)
    with open(path, encoding="utf-8", errors="replace") as fh:
        for lineno, line in enumerate(fh, 1):
            parts = line.split()
            if not parts:
                continue
            tag = parts[0]
            try:
                if tag == "v":
                    verts.append([float(x) for x in parts[1:4]])
                    if len(verts[-1]) != 3:
                        raise ValueError("a vertex needs 3 coordinates")
                elif tag == "f":
                    poly = []
                    for tok in parts[1:]:
                        i = int(tok.split("/")[0])
                        poly.append(obj_index(i, len(verts)))
                        if i == 0:
                            raise ValueError("OBJ indices start at 1")
                    if len(poly) < 3:
                        raise ValueError("a face needs at least 3 vertices")
                    tris.extend(_fan(poly))
                elif tag in ("o", "g"):
                    groups.append((" ".join(parts[1:]) or tag, len(tris)))
            except ValueError as e:
                raise InputError(f"line {lineno} is not valid OBJ ({e}): {line.strip()[:80]!r}",
                                 path) from None
    v = np.asarray(verts, dtype=np.float64).reshape(-1, 3)
    f = _as_faces(tris)
    _check_faces_in_range(f, len(v), path)
    return v, f, _obj_pieces(groups, v, f, path)


def _obj_pieces(groups, v, f, path) -> list[MeshPiece]:
    """Face blocks per OBJ object/group (vertices are shared: each piece spans all of them)."""
    starts = [(n, s) for n, s in groups if s < len(f)]
    if not starts or starts[0][1] != 0:
        starts.insert(0, (Path(path).stem, 0))
    # consecutive groups starting at the same face: keep the last name
    dedup: list[tuple[str, int]] = []
    for n, s in starts:
        if dedup and dedup[-1][1] == s:
            dedup[-1] = (n, s)
        else:
            dedup.append((n, s))
    ends = [s for _, s in dedup[1:]] + [len(f)]
    return [MeshPiece(n, 0, len(v), s, e - s) for (n, s), e in zip(dedup, ends)]


def _read_off(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """OFF / COFF / NOFF: header, counts, vertices (extra columns ignored), polygon faces."""
    with open(path, encoding="utf-8", errors="replace") as fh:
        lines = [ln.split("#", 1)[0].strip() for ln in fh]
    lines = [ln for ln in lines if ln]
    if not lines or not lines[0].upper().lstrip("CNST4").startswith("OFF"):
        raise InputError("not an OFF file (no 'OFF' header)", path)
    head = lines[0].split()
    rest = head[1:] + []  # counts may follow the keyword on the same line
    body = lines[1:]
    if len(rest) < 2:
        rest, body = body[0].split(), body[1:]
    try:
        nv, nf = int(rest[0]), int(rest[1])
        v = np.array([[float(x) for x in body[i].split()[:3]] for i in range(nv)], dtype=np.float64)
        tris = []
        for i in range(nf):
            tok = body[nv + i].split()
            k = int(tok[0])
            poly = [int(t) for t in tok[1:1 + k]]
            if k < 3 or len(poly) != k:
                raise ValueError(f"face {i} has {len(poly)} of {k} indices")
            tris.extend(_fan(poly))
    except (ValueError, IndexError) as e:
        raise InputError(f"broken OFF body ({e}): the file is corrupt or truncated", path) from None
    v = v.reshape(-1, 3)
    f = _as_faces(tris)
    _check_faces_in_range(f, len(v), path)
    return v, f


# ----------------------------------------------------------------------------- PLY / STL
def _read_trimesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """PLY / STL through trimesh without processing (no merging, vertex order kept)."""
    import trimesh

    try:
        m = trimesh.load(str(path), process=False, maintain_order=True, force="mesh")
    except Exception as e:  # trimesh raises many types on garbage
        raise InputError(f"could not read the mesh ({type(e).__name__}: {e}); is it a valid "
                         f"{path.suffix[1:].upper()} file?", path) from None
    v = np.asarray(getattr(m, "vertices", np.zeros((0, 3))), dtype=np.float64).reshape(-1, 3)
    f = np.asarray(getattr(m, "faces", np.zeros((0, 3))), dtype=np.int64).reshape(-1, 3)
    _check_faces_in_range(f, len(v), path)
    return v, f


# ----------------------------------------------------------------------------- glTF


@dataclass
class GltfPrimitive:
    """One triangle primitive of one mesh node, positions already in scene (world) space.

    Attributes:
        node, mesh, primitive: glTF indices; name "<node name>/<primitive index>".
        world: (4, 4) float64 world matrix of the node at the file's (non-animated) TRS.
        skinned: whether the node has a skin.
        positions: (n, 3) float64 POSITION accessor placed in the scene (world matrix, or
            for skinned nodes as ``load_gltf_primitives``'s ``skinned`` says).
        faces: (f, 3) int64 local triangle indices (strips and fans converted).
        position_accessor: index of the POSITION accessor (to fetch matching attributes,
            e.g. JOINTS_0 / WEIGHTS_0, with ``GltfDocument.accessor``).
        placement: (4, 4) the matrix that placed ``positions`` (normals follow its inverse
            transpose), or None where they were skinned (``skinned="rest"``).
    """

    node: int
    mesh: int
    primitive: int
    name: str
    world: np.ndarray
    skinned: bool
    positions: np.ndarray
    faces: np.ndarray
    position_accessor: int
    placement: np.ndarray | None = None


def gltf_scene_nodes(doc: GltfDocument, scene: int | None = None) -> list[tuple[int, np.ndarray]]:
    """Flatten the scene graph: [(node index, (4, 4) world matrix)] in depth-first order.

    Uses ``scene`` (default: the file's ``scene``, else scene 0; with no scenes at all, every
    root node in index order). Children follow their parent in listed order; world matrices
    use each node's rest TRS / matrix (no animation). Cycles raise InputError.
    """
    js = doc.json
    nodes = js.get("nodes", [])
    scenes = js.get("scenes", [])
    if scene is None:
        scene = js.get("scene", 0)
    if scenes:
        try:
            roots = list(scenes[scene].get("nodes", []))
        except (IndexError, TypeError):
            raise InputError(f"scene {scene} does not exist ({len(scenes)} scenes)", doc.path) \
                from None
    else:
        children = {c for n in nodes for c in n.get("children", [])}
        roots = [i for i in range(len(nodes)) if i not in children]
    out: list[tuple[int, np.ndarray]] = []
    stack = [(r, np.eye(4), ()) for r in reversed(roots)]
    while stack:
        i, parent, ancestors = stack.pop()
        if i in ancestors or not 0 <= i < len(nodes):
            raise InputError(f"node {i} is out of range or in a cycle of the scene graph",
                             doc.path)
        world = parent @ node_local(nodes[i])
        out.append((i, world))
        for c in reversed(nodes[i].get("children", [])):
            stack.append((c, world, ancestors + (i,)))
    return out


SKINNED_MODES = ("bind", "rest", "node", "raw")


def _world_of(doc: GltfDocument, worlds: dict[int, np.ndarray]):
    """node -> world matrix: ``worlds`` where given, else the node's own chain of file TRS."""
    nodes = doc.json.get("nodes", [])
    parent = {c: i for i, n in enumerate(nodes) for c in n.get("children", [])}

    def world(j: int) -> np.ndarray:
        if j in worlds:
            return worlds[j]
        m = node_local(nodes[j])
        return world(parent[j]) @ m if j in parent else m

    return world


def gltf_skin_matrices(doc: GltfDocument, skin_index: int,
                       worlds: dict[int, np.ndarray] | None = None) -> np.ndarray:
    """(J, 4, 4) skinning matrices ``world(joint_j) @ inverseBind_j`` at the nodes' rest TRS.

    A skinned vertex is placed at ``sum_j w_j M_j v`` (glTF spec). ``worlds``: node -> world
    matrix (default: ``gltf_scene_nodes``; joints outside the scene use their own chain).
    """
    ibm = inverse_binds(doc, skin_index)
    joints = list(doc.json["skins"][skin_index]["joints"])
    world = _world_of(doc, dict(gltf_scene_nodes(doc)) if worlds is None else worlds)
    return np.stack([world(j) for j in joints]) @ ibm[: len(joints)]


def gltf_bind_pose(doc: GltfDocument, scene: int | None = None
                   ) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray], dict[int, np.ndarray]]:
    """World matrices of the bind pose, with the placement of each skinned mesh node.

    Skins are placed and joint bind frames derived by ``gltf_file.skin_bind_frames`` (the rule
    ``sfpt_warp.rig.gltf`` uses too); other nodes follow their parent with their file TRS. When
    the file's node TRS is the bind pose, this equals the file's rest pose.

    Returns:
        rest_worlds: {node: (4, 4)} world matrices of the file's node TRS (scene nodes);
        bind_worlds: {node: (4, 4)} world matrices of the bind pose;
        placement: {skinned mesh node: (4, 4) A}.
    """
    nodes = doc.json.get("nodes", [])
    flat = gltf_scene_nodes(doc, scene)
    rest = dict(flat)
    parent = {c: i for i, n in enumerate(nodes) for c in n.get("children", [])}
    placement, joint_bind, _ = skin_bind_frames(doc, [ni for ni, _ in flat], parent, _world_of(doc, rest))
    bind: dict[int, np.ndarray] = {}
    for ni, _ in flat:  # parents come before children in depth-first order
        if ni in joint_bind:
            bind[ni] = joint_bind[ni]
        else:
            local = node_local(nodes[ni])
            bind[ni] = bind[parent[ni]] @ local if ni in parent and parent[ni] in bind else local
    return rest, bind, placement


def load_gltf_primitives(doc: GltfDocument, scene: int | None = None,
                         skinned: str = "bind") -> list[GltfPrimitive]:
    """Every triangle primitive of every mesh node of the scene: nodes by ascending index
    (those reachable from the scene), then primitives in order (``sfpt_warp.rig.gltf``'s order).

    Placement by ``skinned`` (the glTF spec ignores a skinned node's own transform):
        "bind" (default): the bind pose (``gltf_bind_pose``): skinned meshes placed by their
            skin's root-joint ``world @ IBM``, other meshes by their bind-pose world matrix.
            The modelled T-pose; the same vertices as ``sfpt_warp.rig.gltf``'s ``rest``.
        "rest": the file's node TRS: skinned meshes by linear blend skinning, other meshes by
            their world matrix (what a viewer shows with no animation). Equals "bind" when
            the file's node TRS is its bind pose.
        "node": every mesh by its node's world matrix (trimesh's behaviour; wrong for
            skinned meshes in several files).
        "raw": skinned meshes untransformed, other meshes by their world matrix.
    Points / lines primitives are skipped. Mirroring placements flip the winding back.
    """
    if skinned not in SKINNED_MODES:
        raise InputError(f"skinned={skinned!r}: use one of {', '.join(SKINNED_MODES)}", doc.path)
    meshes = doc.json.get("meshes", [])
    nodes = doc.json.get("nodes", [])
    rest, bind, placement = gltf_bind_pose(doc, scene)
    out = []
    for ni in sorted(rest):
        node = nodes[ni]
        if "mesh" not in node:
            continue
        mi = node["mesh"]
        has_skin = node.get("skin") is not None
        try:
            prims = meshes[mi]["primitives"]
        except (IndexError, KeyError, TypeError):
            raise InputError(f"node {ni} points to a missing mesh {mi}", doc.path) from None
        for pi, prim in enumerate(prims):
            if "POSITION" not in prim.get("attributes", {}):
                continue
            pa = prim["attributes"]["POSITION"]
            p = doc.accessor(pa)
            if p.shape[1] != 3:
                raise InputError(f"mesh {mi} primitive {pi}: POSITION is not VEC3", doc.path)
            f = primitive_faces(doc, prim, len(p))
            if f is None:
                continue
            _check_faces_in_range(f, len(p), doc.path)
            place = rest[ni]
            if skinned == "bind":
                place = placement[ni] if has_skin else bind[ni]
            elif has_skin and skinned == "raw":
                place = np.eye(4)
            elif has_skin and skinned == "rest":
                mats = gltf_skin_matrices(doc, node["skin"], rest)
                jt, wt = skin_attributes(doc, prim, len(p))
                wt = np.nan_to_num(wt, nan=0.0)  # a NaN weight counts as 0
                if jt.size and (jt.max() >= len(mats) or jt.min() < 0):
                    raise InputError(f"mesh {mi} primitive {pi}: joint index {jt.max()} out of "
                                     f"range for {len(mats)} skin joints", doc.path)
                p = _skin_rest(p, mats, jt, wt, placement[ni])
                place = None
            if place is not None:
                p = p @ place[:3, :3].T + place[:3, 3]
                if np.linalg.det(place[:3, :3]) < 0:  # mirrored: keep outward winding
                    f = f[:, [0, 2, 1]]
            name = f"{node.get('name', f'node{ni}')}/{pi}"
            out.append(GltfPrimitive(ni, mi, pi, name, rest[ni], has_skin, p, f, pa, place))
    return out


def _skin_rest(p: np.ndarray, mats: np.ndarray, jt: np.ndarray, wt: np.ndarray,
               fallback: np.ndarray) -> np.ndarray:
    """(n, 3) LBS ``sum_j w_j M_j p`` with weights renormalised; weightless rows use ``fallback``."""
    s = wt.sum(axis=1, keepdims=True)
    w = np.divide(wt, s, out=np.zeros_like(wt), where=s > 1e-12)
    m = np.einsum("nk,nkij->nij", w, mats[jt])  # (n, 4, 4)
    m[s[:, 0] <= 1e-12] = fallback
    return np.einsum("nij,nj->ni", m[:, :3, :3], p) + m[:, :3, 3]


def _read_gltf_mesh(path: Path, skinned: str) -> tuple[np.ndarray, np.ndarray, list[MeshPiece]]:
    prims = load_gltf_primitives(read_gltf(path), skinned=skinned)
    vs, fs, pieces = [], [], []
    nv = nf = 0
    for p in prims:
        vs.append(p.positions)
        fs.append(p.faces + nv)
        pieces.append(MeshPiece(p.name, nv, len(p.positions), nf, len(p.faces), p.node, p.mesh,
                                p.primitive, p.skinned, p.placement))
        nv += len(p.positions)
        nf += len(p.faces)
    v = np.concatenate(vs) if vs else np.zeros((0, 3))
    f = np.concatenate(fs) if fs else np.zeros((0, 3), dtype=np.int64)
    return v, f.astype(np.int64), pieces


# ----------------------------------------------------------------------------- public
def load_mesh(path: str | os.PathLike, up: str = "+y", front: str = "+z",
              skinned: str = "bind") -> Mesh:
    """Read a triangle mesh (OBJ, OFF, PLY, STL, glTF, GLB), keeping the file's vertex order.

    Args:
        path: the file; the format comes from the extension.
        up, front: the file's axis convention (default glTF's +Y up, +Z front; anny / Blender
            Z-up characters: up="+z", front="-y"). Positions are rotated into +Y up, +Z front.
        skinned: glTF only: how skinned meshes are placed ("bind", "rest", "node", "raw";
            see ``load_gltf_primitives``).
    Returns:
        Mesh with (N, 3) float64 vertices in the file's order and units, (F, 3) int64 faces,
        polygons fan-triangulated. No vertex is merged or dropped (module docstring).
    Raises:
        InputError: missing, unreadable, unsupported or garbage files, and meshes with no
        vertices. (Mesh quality — NaN, degenerate faces, ... — is ``check_mesh``'s job.)
    """
    path = Path(path)
    rot = axis_rotation(up, front)
    ext = path.suffix.lower()
    if ext not in MESH_EXTENSIONS:
        raise InputError(f"unsupported mesh format {ext or '(no extension)'!r}; use one of "
                         f"{', '.join(MESH_EXTENSIONS)}", path)
    if not path.is_file():
        raise InputError("file not found" if not path.exists() else "not a regular file", path)
    pieces = None
    if ext == ".obj":
        v, f, pieces = _read_obj(path)
    elif ext == ".off":
        v, f = _read_off(path)
    elif ext in (".ply", ".stl"):
        v, f = _read_trimesh(path)
    else:
        v, f, pieces = _read_gltf_mesh(path, skinned)
    if len(v) == 0:
        raise InputError("the file contains no vertices (no triangle geometry was found); "
                         "export the character's mesh into it", path)
    if pieces is None:
        pieces = [MeshPiece(path.stem, 0, len(v), 0, len(f))]
    with np.errstate(invalid="ignore"):  # NaN / Inf coordinates go through; check_mesh names them
        v = v @ rot.T
    return Mesh(v, f, str(path), up, front, pieces)


def save_mesh(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray,
              up: str = "+y", front: str = "+z") -> None:
    """Write exactly these vertices, in this order, and these faces (by extension).

    Args:
        path: .obj, .off, .ply (binary, float64: exact), .stl (binary, float32, writes the
            3F corners: reading it back gives ``vertices[faces].reshape(-1, 3)``) or .glb
            (float32 POSITION, uint32 indices, one node, one primitive).
        vertices: (N, 3) positions in the project frame (+Y up, +Z front).
        faces: (F, 3) int triangles.
        up, front: the axis convention to write in (rotates out of the project frame).
    The file is written atomically (temp file, then ``os.replace``). OBJ / OFF use 17
    significant digits, so float64 values round-trip exactly.
    """
    path = Path(path)
    v = from_project_frame(np.asarray(vertices, dtype=np.float64).reshape(-1, 3), up, front)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    _check_faces_in_range(f, len(v), path)
    writers = {".obj": _write_obj, ".off": _write_off, ".ply": _write_ply, ".stl": _write_stl,
               ".glb": _write_glb}
    ext = path.suffix.lower()
    if ext not in writers:
        raise InputError(f"cannot write {ext or '(no extension)'!r}; use one of "
                         f"{', '.join(writers)}", path)
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        writers[ext](fh, v, f)


def _write_obj(fh, v, f):
    fh.write(b"# sfpt-warp\n")
    fh.write("".join(f"v {a!r} {b!r} {c!r}\n" for a, b, c in v.tolist()).encode())
    fh.write("".join(f"f {a} {b} {c}\n" for a, b, c in (f + 1).tolist()).encode())


def _write_off(fh, v, f):
    fh.write(f"OFF\n{len(v)} {len(f)} 0\n".encode())
    fh.write("".join(f"{a!r} {b!r} {c!r}\n" for a, b, c in v.tolist()).encode())
    fh.write("".join(f"3 {a} {b} {c}\n" for a, b, c in f.tolist()).encode())


def _write_ply(fh, v, f):
    fh.write(("ply\nformat binary_little_endian 1.0\ncomment sfpt-warp\n"
              f"element vertex {len(v)}\nproperty double x\nproperty double y\nproperty double z\n"
              f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n")
             .encode())
    fh.write(v.astype("<f8").tobytes())
    rec = np.zeros(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    rec["n"] = 3
    rec["i"] = f
    fh.write(rec.tobytes())


def _write_stl(fh, v, f):
    tri = v[f]  # (F, 3, 3)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    ln = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.divide(n, ln, out=np.zeros_like(n), where=ln > 0)
    rec = np.zeros(len(f), dtype=[("n", "<f4", (3,)), ("v", "<f4", (3, 3)), ("a", "<u2")])
    rec["n"] = n
    rec["v"] = tri
    fh.write(b"sfpt-warp binary STL".ljust(80, b" "))
    fh.write(struct.pack("<I", len(f)))
    fh.write(rec.tobytes())


def _write_glb(fh, v, f):
    pos = v.astype("<f4")
    idx = f.astype("<u4").reshape(-1)
    pos_b, idx_b = pos.tobytes(), idx.tobytes()
    pad = -len(pos_b) % 4
    blob = pos_b + b"\0" * pad + idx_b
    lo = pos.min(axis=0).tolist() if len(pos) else [0, 0, 0]
    hi = pos.max(axis=0).tolist() if len(pos) else [0, 0, 0]
    doc = {
        "asset": {"version": "2.0", "generator": "sfpt-warp"},
        "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1, "mode": 4}]}],
        "buffers": [{"byteLength": len(blob)}],
        "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": len(pos_b), "target": 34962},
                        {"buffer": 0, "byteOffset": len(pos_b) + pad, "byteLength": len(idx_b),
                         "target": 34963}],
        "accessors": [{"bufferView": 0, "componentType": 5126, "count": len(pos), "type": "VEC3",
                       "min": lo, "max": hi},
                      {"bufferView": 1, "componentType": 5125, "count": len(idx), "type": "SCALAR"}],
    }
    js = json.dumps(doc, separators=(",", ":")).encode()
    js += b" " * (-len(js) % 4)
    blob += b"\0" * (-len(blob) % 4)
    total = 12 + 8 + len(js) + 8 + len(blob)
    fh.write(struct.pack("<4sII", b"glTF", 2, total))
    fh.write(struct.pack("<II", len(js), 0x4E4F534A) + js)
    fh.write(struct.pack("<II", len(blob), 0x004E4942) + blob)
