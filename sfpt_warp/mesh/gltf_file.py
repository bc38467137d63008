"""A glTF 2.0 file (.gltf or .glb) as its JSON document, its buffers and typed numpy accessors:
the one container reader under ``sfpt_warp.mesh.io``, ``sfpt_warp.rig.gltf`` and ``sfpt_warp.export``.

Every problem with the file (unreadable, truncated, not glTF 2.0, compressed geometry, an accessor
that runs past its buffer) is an ``InputError`` that names the file.
"""

from __future__ import annotations

import base64
import json
import struct
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import unquote

import numpy as np

from sfpt_warp.errors import InputError
from sfpt_warp.quaternions import quat_to_matrix

__all__ = ["GltfDocument", "inverse_binds", "main_root", "node_local", "primitive_faces", "read_gltf", "skin_attributes",
           "skin_bind_frames", "trs_matrix", "uri_bytes"]

COMPONENT = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
N_COMPONENTS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
_NORMALISE = {np.int8: 127.0, np.uint8: 255.0, np.int16: 32767.0, np.uint16: 65535.0}
UNSUPPORTED_EXTENSIONS = {"KHR_draco_mesh_compression", "EXT_meshopt_compression", "KHR_meshopt_compression",
                          "KHR_mesh_quantization"}
_JSON, _BIN = 0x4E4F534A, 0x004E4942


@dataclass
class GltfDocument:
    """A parsed glTF 2.0 file: its JSON and its buffers' bytes.

    Attributes:
        path: the file.
        json: the glTF JSON object (dict).
        buffers: the bytes of each buffer (GLB BIN chunk, data URIs, external .bin files).
    """

    path: str
    json: dict
    buffers: list[bytes]

    def accessor(self, index: int) -> np.ndarray:
        """Accessor ``index`` as a (count, n_components) array: float64 for float or normalised
        data, int64 for integer data. Handles byteStride, byteOffset, sparse substitution and
        accessors without a bufferView (zeros); matrices come flat (count, 4 | 9 | 16), column-major.
        A new array each call."""
        try:
            return self._read(index)
        except InputError:
            raise
        except (KeyError, IndexError, ValueError, TypeError) as e:
            raise InputError(f"accessor {index} is broken ({type(e).__name__}: {e}); the file is "
                             "corrupt or truncated", self.path) from None

    def _read(self, index: int) -> np.ndarray:
        accessors = self.json.get("accessors", [])
        if not isinstance(index, int) or not 0 <= index < len(accessors):
            raise InputError(f"accessor {index} does not exist", self.path)
        acc = accessors[index]
        dtype, n_comp, count = COMPONENT[acc["componentType"]], N_COMPONENTS[acc["type"]], int(acc["count"])
        what = f"accessor {index}"
        if "bufferView" in acc:
            arr = self._view(acc["bufferView"], acc.get("byteOffset", 0), count, dtype, n_comp, what)
        else:
            arr = np.zeros((count, n_comp), dtype=dtype)
        sparse = acc.get("sparse")
        if sparse:
            n = int(sparse["count"])
            si, sv = sparse["indices"], sparse["values"]
            idx = self._view(si["bufferView"], si.get("byteOffset", 0), n, COMPONENT[si["componentType"]], 1, what)
            vals = self._view(sv["bufferView"], sv.get("byteOffset", 0), n, dtype, n_comp, what)
            idx = idx[:, 0].astype(np.int64)
            if n and (idx.min() < 0 or idx.max() >= count):
                raise InputError(f"{what}: sparse index out of range", self.path)
            arr[idx] = vals
        if dtype is np.float32:
            return arr.astype(np.float64)
        if acc.get("normalized", False):
            return np.maximum(arr.astype(np.float64) / _NORMALISE[dtype], -1.0)
        return arr.astype(np.int64)

    def _view(self, view_index: int, byte_offset: int, count: int, dtype, n_comp: int, what: str) -> np.ndarray:
        views = self.json.get("bufferViews", [])
        if not isinstance(view_index, int) or not 0 <= view_index < len(views):
            raise InputError(f"{what}: bufferView {view_index} does not exist", self.path)
        view = views[view_index]
        buf = self.buffers[view["buffer"]]
        item = np.dtype(dtype).itemsize
        elem = item * n_comp
        stride = view.get("byteStride") or elem
        start = view.get("byteOffset", 0) + byte_offset
        need = stride * (count - 1) + elem if count else 0
        if start + need > len(buf) or byte_offset + need > view["byteLength"]:
            raise InputError(f"{what}: data runs past its buffer; the file is truncated or corrupt", self.path)
        if count == 0:
            return np.zeros((0, n_comp), dtype=dtype)
        arr = np.ndarray((count, n_comp), dtype=np.dtype(dtype).newbyteorder("<"), buffer=buf,
                         offset=start, strides=(stride, item))
        return np.array(arr, dtype=dtype)


def _chunks(data: bytes, path: Path) -> tuple[bytes, bytes | None]:
    """The JSON chunk and the first BIN chunk (None without one) of GLB bytes."""
    if len(data) < 20:
        raise InputError("truncated GLB header; re-export the file", path)
    version, length = struct.unpack_from("<II", data, 4)
    if version != 2:
        raise InputError(f"GLB version {version}, only glTF 2.0 is supported", path)
    doc, binary, offset = None, None, 12
    while offset + 8 <= min(length, len(data)):
        chunk_len, chunk_type = struct.unpack_from("<II", data, offset)
        chunk = data[offset + 8: offset + 8 + chunk_len]
        if len(chunk) != chunk_len:
            raise InputError("truncated GLB chunk; the file is incomplete", path)
        if chunk_type == _JSON:
            doc = chunk
        elif chunk_type == _BIN and binary is None:
            binary = chunk
        offset += 8 + chunk_len
    if doc is None:
        raise InputError("GLB without a JSON chunk; re-export the file", path)
    return doc, binary


def uri_bytes(uri: str, path, what: str) -> bytes:
    """The bytes a glTF ``uri`` names: a base64 data URI, or a file beside the glTF ``path``
    (percent-escapes decoded); ``what`` ("buffer 0", "image 2") names it in the InputError."""
    path = Path(path)
    if uri.startswith("data:"):
        try:
            return base64.b64decode(uri.split(",", 1)[1])
        except (IndexError, ValueError) as e:
            raise InputError(f"{what}: invalid data URI", path) from e
    try:
        return (path.parent / unquote(uri)).read_bytes()
    except OSError as e:
        raise InputError(f"{what}: cannot read {uri!r} next to the .gltf ({e.strerror})", path) from e


def _buffer(index: int, buf: dict, binary: bytes | None, path: Path) -> bytes:
    uri = buf.get("uri")
    if uri is None:
        if binary is None:
            raise InputError(f"buffer {index} has no uri and there is no GLB binary chunk", path)
        return binary
    return uri_bytes(uri, path, f"buffer {index}")


def read_gltf(path) -> GltfDocument:
    """Parse a .gltf (JSON + buffers) or .glb file; raises InputError for broken files."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise InputError(f"cannot read the file ({e.strerror}); check the path", path) from e
    doc, binary = _chunks(data, path) if data[:4] == b"glTF" else (data, None)
    try:
        gltf = json.loads(doc.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"not a glTF file: invalid JSON ({e}); expected .glb or .gltf", path) from e
    asset = gltf.get("asset") if isinstance(gltf, dict) else None
    if not isinstance(asset, dict) or not str(asset.get("version", "")).startswith("2"):
        raise InputError("not a glTF 2.0 document (asset.version missing or not 2.x)", path)
    required = set(gltf.get("extensionsRequired", [])) & UNSUPPORTED_EXTENSIONS
    if required:
        raise InputError(f"compressed glTF ({', '.join(sorted(required))}) is not supported; "
                         "decompress it first (e.g. gltf-transform copy --decompress)", path)
    buffers = gltf.get("buffers", [])
    if not isinstance(buffers, list) or not all(isinstance(b, dict) for b in buffers):
        raise InputError("'buffers' is not a list of objects: not a glTF 2.0 document", path)
    return GltfDocument(str(path), gltf, [_buffer(i, b, binary, path) for i, b in enumerate(buffers)])


# ----------------------------------------------------------------------------- shared by the readers


def trs_matrix(t: np.ndarray, q: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Local node matrices ``T R S``: t (..., 3) translations, q (..., 4) xyzw rotations
    (normalised; zero = identity), s (..., 3) scales -> (..., 4, 4) float64."""
    t, s = np.asarray(t, dtype=np.float64), np.asarray(s, dtype=np.float64)
    r = quat_to_matrix(q)
    m = np.zeros(r.shape[:-2] + (4, 4))
    m[..., :3, :3] = r * s[..., None, :]
    m[..., :3, 3] = t
    m[..., 3, 3] = 1.0
    return m


def node_local(node: dict) -> np.ndarray:
    """(4, 4) float64 local matrix of a glTF node: its ``matrix`` (column-major in the file) or
    T * R * S from its translation, rotation (xyzw) and scale."""
    if "matrix" in node:
        return np.asarray(node["matrix"], dtype=np.float64).reshape(4, 4).T
    return trs_matrix(node.get("translation", [0.0, 0.0, 0.0]), node.get("rotation", [0.0, 0.0, 0.0, 1.0]),
                      node.get("scale", [1.0, 1.0, 1.0]))


def primitive_faces(doc: GltfDocument, prim: dict, n: int, where: str = "primitive") -> np.ndarray | None:
    """(F, 3) int64 local triangles of a primitive with ``n`` vertices: TRIANGLES, or a
    TRIANGLE_STRIP / TRIANGLE_FAN unrolled as the spec orders them (odd strip triangles
    ``v_i, v_i+2, v_i+1``); None for points and lines. An index outside [0, n) is an InputError."""
    mode = prim.get("mode", 4)
    if mode not in (4, 5, 6):
        return None
    idx = doc.accessor(prim["indices"])[:, 0] if "indices" in prim else np.arange(n, dtype=np.int64)
    if len(idx) and (idx.min() < 0 or idx.max() >= n):
        raise InputError(f"{where}: vertex index out of range", doc.path)
    if mode == 4:
        return idx[: len(idx) // 3 * 3].reshape(-1, 3)
    k = np.arange(max(len(idx) - 2, 0))
    if mode == 5:
        even = k % 2 == 0
        a, b, c = idx[k], idx[k + 1], idx[k + 2]
        return np.stack([a, np.where(even, b, c), np.where(even, c, b)], axis=1)
    return np.stack([np.full_like(k, idx[0]), idx[k + 1], idx[k + 2]], axis=1)


def skin_attributes(doc: GltfDocument, prim: dict, n: int) -> tuple[np.ndarray, np.ndarray]:
    """A primitive's skin-local joint indices (n, 4k) int64 and raw weights (n, 4k) float64 (NaN
    kept: the caller repairs), over all JOINTS_i / WEIGHTS_i sets; (n, 0) arrays without any."""
    attrs = prim.get("attributes", {})
    js, ws, k = [], [], 0
    while f"JOINTS_{k}" in attrs and f"WEIGHTS_{k}" in attrs:
        js.append(doc.accessor(attrs[f"JOINTS_{k}"]))
        ws.append(doc.accessor(attrs[f"WEIGHTS_{k}"]))
        k += 1
    if not js:
        return np.zeros((n, 0), np.int64), np.zeros((n, 0))
    return np.concatenate(js, axis=1), np.concatenate(ws, axis=1)


def main_root(skin_joints: list[int], parent: dict[int, int]) -> int:
    """Position in ``skin_joints`` of the root joint with the most skin joints below it (root
    joints: skin joints with no skin joint above them; several where a rig has IK targets; ties go
    to the first listed). ``parent``: node -> parent node. Both readers place the bind pose by it."""
    in_skin = set(skin_joints)
    count: dict[int, int] = {}
    for j in skin_joints:
        p, top = j, j
        while p in parent:
            p = parent[p]
            if p in in_skin:
                top = p
        count[top] = count.get(top, 0) + 1
    best = max(count, key=lambda j: (count[j], -skin_joints.index(j)))
    return skin_joints.index(best)


def skin_bind_frames(doc: GltfDocument, order, parent: dict[int, int], world
                     ) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray], float]:
    """Where the bind pose sits in the world: each skinned mesh node's placement and its joints'
    bind frames. Both readers (``sfpt_warp.mesh.io``, ``sfpt_warp.rig.gltf``) use this one rule.

    glTF ignores a skinned mesh node's own transform, and a file's node TRS need not be its bind
    pose (many Quaternius rigs store another pose), so a skin's bind shape is placed rigidly by
    ``A = world(r) @ IBM_r`` of its main root joint r (:func:`main_root`): bind-shape vertices go to
    ``A v``, joint j's bind frame is ``A @ IBM_j^-1``. When the node TRS is the bind pose, the
    frames are the joints' world matrices.

    Args:
        order: the scene's nodes, parents first; skinned mesh nodes are taken in this order, and
            the first skin to name a joint defines its frame.
        parent: node -> parent node.
        world: node -> (4, 4) world matrix of the file's node TRS (a callable).
    Returns:
        placement: {skinned mesh node: (4, 4) A}; frames: {joint node: (4, 4) bind frame};
        disagreement: the largest difference between two skins' frames of one joint, relative to
        its rotation-scale block (0.0 when no joint is shared).
    Raises InputError (naming the file) for a missing skin or a singular transform.
    """
    nodes = doc.json.get("nodes", [])
    skins = doc.json.get("skins", [])
    placement: dict[int, np.ndarray] = {}
    frames: dict[int, np.ndarray] = {}
    worst = 0.0
    for ni in order:
        node = nodes[ni]
        if "mesh" not in node or node.get("skin") is None:
            continue
        s_i = node["skin"]
        if not isinstance(s_i, int) or not 0 <= s_i < len(skins):
            raise InputError(f"node {ni}: skin {s_i} does not exist", doc.path)
        joints = list(skins[s_i]["joints"])
        ibm = inverse_binds(doc, s_i)
        r = main_root(joints, parent)
        a = world(joints[r]) @ ibm[r]
        placement[ni] = a
        for k, j in enumerate(joints):
            if abs(np.linalg.det(ibm[k][:3, :3])) < 1e-18:
                raise InputError(f"skin {s_i}: inverse bind matrix {k} is singular (zero scale?)", doc.path)
            frame = a @ np.linalg.inv(ibm[k])
            if j in frames:
                ref = frames[j]
                worst = max(worst, float(np.abs(frame - ref).max() / max(np.abs(ref[:3, :3]).max(), 1e-12)))
            else:
                frames[j] = frame
    return placement, frames, worst


def inverse_binds(doc: GltfDocument, skin_index: int) -> np.ndarray:
    """(J, 4, 4) float64 inverse bind matrices of a skin (identity where the file has none)."""
    js = doc.json
    try:
        skin = js["skins"][skin_index]
        joints = list(skin["joints"])
    except (KeyError, IndexError, TypeError):
        raise InputError(f"skin {skin_index} is missing or has no joints", doc.path) from None
    if "inverseBindMatrices" not in skin:
        return np.tile(np.eye(4), (len(joints), 1, 1))
    ibm = doc.accessor(skin["inverseBindMatrices"]).reshape(-1, 4, 4).transpose(0, 2, 1)
    if len(ibm) < len(joints):
        raise InputError(f"skin {skin_index}: {len(ibm)} inverse bind matrices for "
                         f"{len(joints)} joints", doc.path)
    return ibm[: len(joints)]
