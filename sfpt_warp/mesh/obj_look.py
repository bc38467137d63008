"""What an OBJ character looks like — its MTL materials: colours, alpha, colour textures — on the
rows and faces of its loaded ``Mesh``, so that a rigged GLB of it (``sfpt_warp.export``) keeps
them (``gltf_look`` does the same for glTF files).

``load_mesh`` reads an OBJ's ``f`` polygons in file order, fan-triangulated in place; :func:`obj_look`
reads the file again for its ``mtllib``, ``usemtl`` and ``vt`` lines, gives every triangle the material in
force where its polygon was written, and makes one glTF material per MTL material used: its ``Kd``
colour as the base colour factor (taken as it is, as Blender's OBJ import and glTF export do), its
``d`` (or ``1 - Tr``) as alpha (``alphaMode`` BLEND below 1), metallic 0, roughness 1. A ``map_Kd``
texture is carried (the image embedded, base colour factor white, as Blender's import links the
map instead of ``Kd``) when every vertex has one texture coordinate: an OBJ's ``vt`` belong to face
corners, and a GLB that keeps the file's vertices exactly (one row per ``v`` line) holds one per
vertex, so a file whose vertices are split at UV seams (as glTF and most game exporters write
them) keeps its textures, one that shares vertices across seams (as Blender writes it) keeps
the colours only, with a note. ``vt``'s v is flipped (OBJ: origin at the bottom, glTF: at the top).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sfpt_warp.mesh.gltf_look import GltfLook, image_mime
from sfpt_warp.mesh.io import obj_index

__all__ = ["obj_look"]


def _read_mtl(path: Path) -> dict[str, dict]:
    """{material name: {"Kd": (3,) or None, "d": alpha, "map": the map_Kd file (beside the MTL) or
    None}} of an MTL file."""
    out: dict[str, dict] = {}
    cur = None
    with open(path, encoding="utf-8", errors="replace") as fh:
        for line in fh:
            parts = line.split()
            if not parts:
                continue
            tag, args = parts[0], parts[1:]
            try:
                if tag == "newmtl":
                    cur = out.setdefault(" ".join(args), {"Kd": None, "d": 1.0, "map": None})
                elif cur is None:
                    continue
                elif tag == "Kd" and len(args) >= 3:
                    cur["Kd"] = [float(x) for x in args[:3]]
                elif tag == "d" and args:
                    cur["d"] = float(args[-1])
                elif tag == "Tr" and args:
                    cur["d"] = 1.0 - float(args[-1])
                elif tag == "map_Kd" and args:
                    cur["map"] = path.parent / args[-1]  # options (-s, -o, ...) come before the file
            except ValueError:
                continue  # an unreadable number: that value stays at its default
    return out


def _read_obj_look(path: Path, n_verts: int):
    """(the ``mtllib`` files named, the ``usemtl`` name in force for each triangle of ``load_mesh``'s
    fan triangulation, in order (None before the first ``usemtl``), (N, 2) texture coordinates
    per vertex (0 where a vertex has none) or, where they cannot be had, why not: "seams" (a vertex
    with two different ones), "none" (no face corner has one))."""
    libs: list[str] = []
    per_face: list[str | None] = []
    current = None
    vt: list[tuple[float, float]] = []
    uv = np.full((n_verts, 2), np.nan)
    split = False
    n_v = 0
    with open(path, encoding="utf-8", errors="replace") as fh:
        for line in fh:
            parts = line.split()
            if not parts:
                continue
            tag = parts[0]
            if tag == "v":
                n_v += 1
            elif tag == "vt" and len(parts) >= 3:
                try:
                    vt.append((float(parts[1]), float(parts[2])))
                except ValueError:
                    vt.append((0.0, 0.0))  # unreadable: the loader ignores vt lines, so does not stop
            elif tag == "f":
                per_face.extend([current] * max(len(parts) - 3, 0))  # a k-gon: k - 2 triangles
                for tok in parts[1:]:
                    ids = tok.split("/")
                    if len(ids) < 2 or not ids[1] or split:
                        continue
                    try:
                        i, t = int(ids[0]), int(ids[1])
                    except ValueError:
                        continue
                    i, t = obj_index(i, n_v), obj_index(t, len(vt))
                    if not (0 <= i < n_verts and 0 <= t < len(vt)):
                        continue
                    if np.isnan(uv[i, 0]):
                        uv[i] = vt[t]
                    elif np.abs(uv[i] - vt[t]).max() > 1e-7:
                        split = True  # a UV seam on a shared vertex
            elif tag == "usemtl":
                current = " ".join(parts[1:]) or None
            elif tag == "mtllib":
                libs.extend(parts[1:])
    if split or np.isnan(uv).all():
        return libs, per_face, "seams" if split else "none"
    return libs, per_face, np.nan_to_num(uv, nan=0.0)


def _material(name: str, spec: dict | None, texture: int | None = None) -> dict:
    rgb = [1.0, 1.0, 1.0] if texture is not None else ((spec or {}).get("Kd") or [1.0, 1.0, 1.0])
    alpha = float(np.clip((spec or {}).get("d", 1.0), 0.0, 1.0))
    pbr = {"baseColorFactor": [float(np.clip(c, 0.0, 1.0)) for c in rgb] + [alpha],
           "metallicFactor": 0.0, "roughnessFactor": 1.0}
    if texture is not None:
        pbr["baseColorTexture"] = {"index": texture}
    mat = {"name": name, "pbrMetallicRoughness": pbr}
    if alpha < 1.0:
        mat["alphaMode"] = "BLEND"
    return mat


def _texture(spec: dict | None, images: list, cache: dict) -> int | None:
    """The texture index of a material's ``map_Kd`` (its image read and appended to ``images``
    once per file), or None where it has none or the file is missing or not an image."""
    f = (spec or {}).get("map")
    if f is None:
        return None
    if f not in cache:
        cache[f] = None
        try:
            data = Path(f).read_bytes()
            images.append((data, image_mime(data), Path(f).name))
            cache[f] = len(images) - 1
        except (OSError, ValueError):
            pass
    return cache[f]


def obj_look(mesh) -> tuple[GltfLook | None, list[str]]:
    """The look of a ``Mesh`` loaded from an .obj file with MTL materials, and notes on what could
    not be kept (a missing MTL file or image, a material it does not define, texture maps on a
    file with UV seams on shared vertices). (None, notes) when there is nothing to keep: another
    format, no ``usemtl``, or triangles that do not match the mesh's (the file changed since it
    was loaded)."""
    path = getattr(mesh, "path", None)
    if not path or Path(path).suffix.lower() != ".obj":
        return None, []
    path = Path(path)
    libs, per_face, uv = _read_obj_look(path, len(mesh.vertices))
    if len(per_face) != len(mesh.faces) or all(m is None for m in per_face):
        return None, []
    specs: dict[str, dict] = {}
    notes = []
    for lib in libs:
        lib_path = path.parent / lib
        if lib_path.is_file():
            specs.update(_read_mtl(lib_path))
        else:
            notes.append(f"{path}: its material library {lib} was not found beside it; "
                         "those materials are exported white")
    names = list(dict.fromkeys(m for m in per_face if m is not None))  # in order of first use
    missing = [m for m in names if m not in specs]
    if missing and not notes:
        notes.append(f"{path}: material{'s' * (len(missing) > 1)} {', '.join(missing[:5])} "
                     f"{'are' if len(missing) > 1 else 'is'} not defined in its material library; exported white")
    maps = [m for m in names if (specs.get(m) or {}).get("map")]
    images: list = []
    textures = {}
    if maps and isinstance(uv, str):
        why = ("its vertices are shared across UV seams (OBJ texture coordinates belong to face corners; "
               "the GLB keeps the file's vertices, one coordinate each)" if uv == "seams"
               else "its faces have no texture coordinates")
        notes.append(f"{path}: the texture maps of {len(maps)} material{'s' * (len(maps) > 1)} are not "
                     f"carried into the GLB: {why}; their colours (Kd) are. Export the target as glTF "
                     "to keep textures")
    elif maps:
        cache: dict = {}
        textures = {m: _texture(specs.get(m), images, cache) for m in maps}
        lost = [m for m, t in textures.items() if t is None]
        if lost:
            notes.append(f"{path}: the texture image of material{'s' * (len(lost) > 1)} {', '.join(lost[:5])} "
                         "is missing or not a PNG, JPEG, WebP or KTX2 file; its colour (Kd) is used")
    index = {m: i for i, m in enumerate(names)}
    primitives = []
    start = 0
    for i in range(1, len(per_face) + 1):  # runs of consecutive triangles with one material
        if i == len(per_face) or per_face[i] != per_face[start]:
            m = per_face[start]
            primitives.append((start, i - start, None if m is None else index[m]))
            start = i
    materials = [_material(m, specs.get(m), textures.get(m)) for m in names]
    if not images:  # no texture could be read
        return GltfLook(primitives, materials=materials), notes
    flipped = np.stack([uv[:, 0], 1.0 - uv[:, 1]], 1).astype(np.float32)  # OBJ v up, glTF v down
    return GltfLook(primitives, uvs={0: flipped}, materials=materials,
                    textures=[{"sampler": 0, "source": i} for i in range(len(images))],
                    samplers=[{"wrapS": 10497, "wrapT": 10497}], images=images), notes
