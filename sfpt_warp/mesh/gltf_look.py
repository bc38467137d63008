"""What a glTF character looks like — its materials, textures and texture coordinates — on the
rows of its loaded ``Mesh``, so that an exported result (``sfpt_warp.export``) keeps them.

``load_mesh`` concatenates a glTF file's triangle primitives in order, one ``MeshPiece`` each, with
every vertex kept; :func:`gltf_look` reads, per piece, the primitive's material and its
``TEXCOORD_n`` / ``COLOR_0`` attributes on exactly those rows, and copies the file's materials,
textures, samplers and images (image bytes from the GLB, data URIs or files beside a .gltf) so
that material and texture indices stay valid as they are.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sfpt_warp.errors import InputError
from sfpt_warp.mesh.gltf_file import GltfDocument, read_gltf, uri_bytes

__all__ = ["GltfLook", "gltf_look", "image_mime"]

_MAX_UV_SETS = 4


@dataclass
class GltfLook:
    """Materials and texture coordinates of a glTF mesh, row-aligned with its loaded ``Mesh``.

    Attributes:
        primitives: one ``(face_start, face_count, material)`` per piece, in order: the block of
            ``Mesh.faces`` it owns and its material index (None: the glTF default material).
        uvs: {set n: (N, 2) float32 ``TEXCOORD_n`` per vertex}; rows of pieces without that set 0.
        colors: (N, 4) float32 ``COLOR_0`` (RGBA, linear) where any piece has one (others white),
            else None.
        normals: (N, 3) float32 the file's ``NORMAL`` in the mesh's frame (placed like the
            positions: the placement's inverse transpose, then the axes), NaN rows where a piece
            has none (or unit-less ones); None when no piece has normals.
        materials, textures, samplers: the file's JSON objects, copied (indices unchanged).
        images: one ``(bytes, mime type, name or None)`` per image of the file.
        extensions_used, extensions_required: the extensions those objects use.
    """

    primitives: list[tuple[int, int, int | None]]
    uvs: dict[int, np.ndarray] = field(default_factory=dict)
    colors: np.ndarray | None = None
    normals: np.ndarray | None = None
    materials: list[dict] = field(default_factory=list)
    textures: list[dict] = field(default_factory=list)
    samplers: list[dict] = field(default_factory=list)
    images: list[tuple[bytes, str, str | None]] = field(default_factory=list)
    extensions_used: list[str] = field(default_factory=list)
    extensions_required: list[str] = field(default_factory=list)


def image_mime(data: bytes, hint: str | None = None) -> str:
    """The MIME type of image bytes (PNG, JPEG, WebP, KTX2 by their magic numbers), else ``hint``."""
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "image/png"
    if data[:3] == b"\xff\xd8\xff":
        return "image/jpeg"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "image/webp"
    if data[:12] == b"\xabKTX 20\xbb\r\n\x1a\n":
        return "image/ktx2"
    if hint:
        return hint
    raise ValueError("unknown image format")


def _image_bytes(doc: GltfDocument, index: int, image: dict) -> tuple[bytes, str, str | None]:
    what = f"image {index}"
    if "bufferView" in image:
        try:
            view = doc.json["bufferViews"][image["bufferView"]]
            buf = doc.buffers[view.get("buffer", 0)]
            start, length = view.get("byteOffset", 0), view["byteLength"]
        except (KeyError, IndexError, TypeError):
            raise InputError(f"{what}: its bufferView {image['bufferView']!r} is missing or broken", doc.path) from None
        data = buf[start:start + length]
        if len(data) != length:
            raise InputError(f"{what}: its bufferView runs past the buffer", doc.path)
    else:
        data = uri_bytes(str(image.get("uri", "")), doc.path, what)
    try:
        return data, image_mime(data, image.get("mimeType")), image.get("name")
    except ValueError:
        raise InputError(f"{what}: not a PNG, JPEG, WebP or KTX2 image and no mimeType", doc.path) from None


def _extension_names(obj, out: set[str]) -> None:
    """Every key of every ``extensions`` object inside a JSON value."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            if k == "extensions" and isinstance(v, dict):
                out.update(v)
            _extension_names(v, out)
    elif isinstance(obj, list):
        for v in obj:
            _extension_names(v, out)


def gltf_look(mesh) -> GltfLook | None:
    """The look of a ``Mesh`` loaded from a .glb / .gltf file, or None when there is nothing to
    keep (another format, no material and no texture coordinates, or pieces that do not tile the
    mesh's rows as ``load_mesh`` makes them). A broken image or accessor raises ``InputError``."""
    path = getattr(mesh, "path", None)
    pieces = getattr(mesh, "pieces", None)
    if not path or Path(path).suffix.lower() not in (".glb", ".gltf") or not pieces:
        return None
    n, f = len(mesh.vertices), len(mesh.faces)
    v_end = f_end = 0
    for p in pieces:  # load_mesh's layout: consecutive blocks covering every row
        if p.mesh < 0 or p.vertex_start != v_end or p.face_start != f_end:
            return None
        v_end, f_end = v_end + p.vertex_count, f_end + p.face_count
    if (v_end, f_end) != (n, f):
        return None
    doc = read_gltf(path)
    js = doc.json
    try:
        prims = [js["meshes"][p.mesh]["primitives"][p.primitive] for p in pieces]
    except (KeyError, IndexError, TypeError):
        return None
    materials = js.get("materials", [])
    uvs: dict[int, np.ndarray] = {}
    colors = None
    out = []
    for p, prim in zip(pieces, prims):
        mat = prim.get("material")
        out.append((p.face_start, p.face_count, mat if isinstance(mat, int) and 0 <= mat < len(materials) else None))
        attrs = prim.get("attributes", {})
        rows = slice(p.vertex_start, p.vertex_start + p.vertex_count)
        for s in range(_MAX_UV_SETS):
            if f"TEXCOORD_{s}" in attrs:
                uv = doc.accessor(attrs[f"TEXCOORD_{s}"])
                if uv.shape == (p.vertex_count, 2):
                    if s not in uvs:
                        uvs[s] = np.zeros((n, 2), np.float32)
                    uvs[s][rows] = uv
        if "COLOR_0" in attrs:
            c = doc.accessor(attrs["COLOR_0"])
            if c.shape[0] == p.vertex_count and c.shape[1] in (3, 4):
                if colors is None:
                    colors = np.ones((n, 4), np.float32)
                colors[rows, :c.shape[1]] = c
    normals = _normals(doc, mesh, pieces, prims)
    if not uvs and colors is None and normals is None and all(m is None for _, _, m in out):
        return None
    for uv in uvs.values():
        if not np.isfinite(uv).all():
            raise InputError("texture coordinates contain NaN or Inf", path)
    images = [_image_bytes(doc, i, im) for i, im in enumerate(js.get("images", []))]
    copied = {k: [dict(x) for x in js.get(k, [])] for k in ("materials", "textures", "samplers")}
    used: set[str] = set()
    _extension_names(list(copied.values()) + [js.get("images", [])], used)
    required = [e for e in js.get("extensionsRequired", []) if e in used]
    return GltfLook(out, uvs, colors, normals, copied["materials"], copied["textures"], copied["samplers"],
                    images, sorted(used), required)


def _normals(doc: GltfDocument, mesh, pieces, prims) -> np.ndarray | None:
    """The file's NORMAL attributes on the mesh's rows (see ``GltfLook.normals``), placed by each
    piece's recorded placement (``MeshPiece.placement``; NaN rows where it has none)."""
    from sfpt_warp.mesh.io import axis_rotation

    rot = axis_rotation(mesh.up, mesh.front)
    out = np.full((len(mesh.vertices), 3), np.nan, np.float32)
    for p, pr in zip(pieces, prims):
        if "NORMAL" not in pr.get("attributes", {}) or p.placement is None:
            continue
        n = doc.accessor(pr["attributes"]["NORMAL"])
        lin = p.placement[:3, :3]
        if n.shape != (p.vertex_count, 3) or abs(np.linalg.det(lin)) < 1e-12:
            continue
        n = n @ np.linalg.inv(lin) @ rot.T  # (inverse transpose of the placement) then the axes
        length = np.linalg.norm(n, axis=1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            out[p.vertex_start:p.vertex_start + p.vertex_count] = np.where(length > 1e-8, n / length, np.nan)
    return None if np.isnan(out).all() else out
