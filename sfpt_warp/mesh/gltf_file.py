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

__all__ = ["GltfDocument", "read_gltf"]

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


def _buffer(index: int, buf: dict, binary: bytes | None, path: Path) -> bytes:
    uri = buf.get("uri")
    if uri is None:
        if binary is None:
            raise InputError(f"buffer {index} has no uri and there is no GLB binary chunk", path)
        return binary
    if uri.startswith("data:"):
        try:
            return base64.b64decode(uri.split(",", 1)[1])
        except (IndexError, ValueError) as e:
            raise InputError(f"buffer {index}: invalid data URI", path) from e
    try:
        return (path.parent / unquote(uri)).read_bytes()
    except OSError as e:
        raise InputError(f"buffer {index}: cannot read {uri!r} next to the .gltf ({e.strerror})", path) from e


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
    if not isinstance(gltf, dict) or not str(gltf.get("asset", {}).get("version", "")).startswith("2"):
        raise InputError("not a glTF 2.0 document (asset.version missing or not 2.x)", path)
    required = set(gltf.get("extensionsRequired", [])) & UNSUPPORTED_EXTENSIONS
    if required:
        raise InputError(f"compressed glTF ({', '.join(sorted(required))}) is not supported; "
                         "decompress it first (e.g. gltf-transform copy --decompress)", path)
    buffers = gltf.get("buffers", [])
    if not isinstance(buffers, list):
        raise InputError("'buffers' is not a list: not a glTF 2.0 document", path)
    return GltfDocument(str(path), gltf, [_buffer(i, b, binary, path) for i, b in enumerate(buffers)])
