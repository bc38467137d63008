"""What an OBJ character looks like — the colours of its MTL materials — on the faces of its loaded
``Mesh``, so that a rigged GLB of it (``sfpt_warp.export``) keeps them (``gltf_look`` does the
same for glTF files).

``load_mesh`` reads an OBJ's ``f`` polygons in file order, fan-triangulated in place; :func:`obj_look`
reads the file again for its ``mtllib`` and ``usemtl`` lines, gives every triangle the material in
force where its polygon was written, and makes one glTF material per MTL material used: its ``Kd``
colour as the base colour factor (taken as it is, as Blender's OBJ import and glTF export do), its
``d`` (or ``1 - Tr``) as alpha (``alphaMode`` BLEND below 1), metallic 0, roughness 1. Texture maps
are not carried: an OBJ's texture coordinates belong to face corners, and a GLB that keeps the
file's vertices exactly (one row per ``v`` line) can hold one per vertex only.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sfpt_warp.mesh.gltf_look import GltfLook

__all__ = ["obj_look"]


def _read_mtl(path: Path) -> dict[str, dict]:
    """{material name: {"Kd": (3,), "d": alpha, "map": texture file or None}} of an MTL file."""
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
                    cur["map"] = args[-1]
            except ValueError:
                continue  # an unreadable number: that value stays at its default
    return out


def _triangle_materials(path: Path) -> tuple[list[str], list[str | None]]:
    """(the ``mtllib`` files named, the ``usemtl`` name in force for each triangle of
    ``load_mesh``'s fan triangulation, in order; None before the first ``usemtl``)."""
    libs: list[str] = []
    per_face: list[str | None] = []
    current = None
    with open(path, encoding="utf-8", errors="replace") as fh:
        for line in fh:
            parts = line.split()
            if not parts:
                continue
            if parts[0] == "f":
                per_face.extend([current] * max(len(parts) - 3, 0))  # a k-gon: k - 2 triangles
            elif parts[0] == "usemtl":
                current = " ".join(parts[1:]) or None
            elif parts[0] == "mtllib":
                libs.extend(parts[1:])
    return libs, per_face


def _material(name: str, spec: dict | None) -> dict:
    rgb = (spec or {}).get("Kd") or [1.0, 1.0, 1.0]
    alpha = float(np.clip((spec or {}).get("d", 1.0), 0.0, 1.0))
    mat = {"name": name, "pbrMetallicRoughness": {
        "baseColorFactor": [float(np.clip(c, 0.0, 1.0)) for c in rgb] + [alpha],
        "metallicFactor": 0.0, "roughnessFactor": 1.0}}
    if alpha < 1.0:
        mat["alphaMode"] = "BLEND"
    return mat


def obj_look(mesh) -> tuple[GltfLook | None, list[str]]:
    """The look of a ``Mesh`` loaded from an .obj file with MTL materials, and notes on what could
    not be kept (a missing MTL file, a material it does not define, texture maps). (None, notes)
    when there is nothing to keep: another format, no ``usemtl``, or triangles that do not match
    the mesh's (the file changed since it was loaded)."""
    path = getattr(mesh, "path", None)
    if not path or Path(path).suffix.lower() != ".obj":
        return None, []
    path = Path(path)
    libs, per_face = _triangle_materials(path)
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
    if maps:
        notes.append(f"{path}: the texture maps of {len(maps)} material{'s' * (len(maps) > 1)} are not "
                     "carried into the GLB (OBJ texture coordinates belong to face corners; the GLB keeps "
                     "the file's vertices); their colours (Kd) are. Export the target as glTF to keep textures")
    index = {m: i for i, m in enumerate(names)}
    primitives = []
    start = 0
    for i in range(1, len(per_face) + 1):  # runs of consecutive triangles with one material
        if i == len(per_face) or per_face[i] != per_face[start]:
            m = per_face[start]
            primitives.append((start, i - start, None if m is None else index[m]))
            start = i
    return GltfLook(primitives, materials=[_material(m, specs.get(m)) for m in names]), notes
