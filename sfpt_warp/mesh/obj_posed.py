"""A posed OBJ written as a copy of the target's own OBJ file with new positions, so that it keeps
what a plain mesh writer drops: materials (``mtllib`` / ``usemtl``), texture coordinates, groups,
polygons, comments.

Each ``v`` line's x y z are replaced, in file order, by the posed vertex of the same row (``load_mesh``
reads every ``v`` line, so row i is the i-th ``v`` line); anything after them on the line (vertex
colours) stays. Normals do not: the rest pose's ``vn`` would shade the pose wrongly, so ``vn``
lines are dropped and face corners lose their normal index (``a/b/c`` → ``a/b``, ``a//c`` → ``a``),
and viewers compute normals. Written into another folder than the template's, its material
libraries are copied into one beside it (``<name>.mtl``) and the texture maps they name are
copied there too, so that the folder is whole: readers resolve map paths relative to the MTL
(Blender) or to the OBJ (trimesh, which also refuses paths outside its folder). Positions use 17
significant digits (float64 round-trips exactly), in the file's own axes and units.
"""

from __future__ import annotations

import filecmp
import functools
import os
import shutil
from pathlib import Path

import numpy as np

from sfpt_warp.atomic import atomic_path

__all__ = ["save_posed_obj"]


def _corner(tok: str) -> str:
    """A face corner without its normal index."""
    parts = tok.split("/")
    if len(parts) == 3:
        return parts[0] if not parts[1] else f"{parts[0]}/{parts[1]}"
    return tok


def _relative(target: Path, folder: Path) -> str:
    """``target`` as a path relative to ``folder`` (forward slashes), or absolute where there is
    none (another drive)."""
    try:
        return os.path.relpath(target, folder).replace(os.sep, "/")
    except ValueError:
        return str(Path(target).resolve())


_MAP_TAGS = ("bump", "disp", "decal", "refl", "norm")  # besides every map_*: lines naming a file last


def _copy_file(src: Path, dest: Path) -> None:
    """``src`` copied to ``dest`` (atomic) unless ``dest`` is already that file or a copy of it
    (same size and time: ``shutil.copy2`` keeps the time, so an animation's frames copy once)."""
    if dest.exists() and (dest.resolve() == src.resolve() or filecmp.cmp(src, dest, shallow=True)):
        return
    with atomic_path(dest) as tmp:
        shutil.copy2(src, tmp)


def _copy_mtl(libs: list[Path], dest: Path) -> None:
    """One MTL at ``dest`` holding the libraries ``libs`` (those that exist), with every file they
    name (texture maps) copied beside it and named by its file name there (a folder a reader can
    resolve and that can be moved as one: trimesh, for one, refuses paths outside the OBJ's
    folder); a named file that does not exist keeps its path, re-pointed relative to ``dest``."""
    out = [f"# sfpt-warp: materials of {', '.join(lib.name for lib in libs)}"]
    claimed: dict[str, Path] = {}  # file name in dest's folder -> its source
    for lib in libs:
        if not lib.is_file():
            continue
        for line in lib.read_text(encoding="utf-8", errors="replace").splitlines():
            parts = line.split()
            if len(parts) >= 2 and (parts[0].startswith("map_") or parts[0] in _MAP_TAGS):
                src = lib.parent / parts[-1]
                if src.is_file():
                    name, k = src.name, 1
                    while name in claimed and claimed[name] != src.resolve():  # two maps of one name
                        name, k = f"{src.stem}_{k}{src.suffix}", k + 1
                    claimed[name] = src.resolve()
                    _copy_file(src, dest.parent / name)
                    parts[-1] = name
                else:
                    parts[-1] = _relative(src, dest.parent)
                line = " ".join(parts)
            out.append(line)
    with atomic_path(dest) as tmp, open(tmp, "w", encoding="utf-8") as fh:
        fh.write("\n".join(out) + "\n")


@functools.lru_cache(maxsize=4)
def _template_lines(template: str, mtime_ns: int, size: int) -> tuple[tuple, int, tuple]:
    """An OBJ prepared once per version of the file (``mtime_ns``, ``size``: the cache key, so an
    animation's frames parse it once and an edited file is read again): its lines as ("v", what
    follows x y z), ("mtllib", the line) or ("text", the line), ``vn`` lines dropped and face
    corners without their normal index; the number of ``v`` lines; the libraries named."""
    items, n_v, libs = [], 0, []
    with open(template, encoding="utf-8", errors="replace") as fh:
        for line in fh.read().splitlines():
            parts = line.split()
            tag = parts[0] if parts else ""
            if tag == "v":
                items.append(("v", " ".join(parts[4:])))
                n_v += 1
            elif tag == "vn":
                continue
            elif tag == "f":
                items.append(("text", " ".join(["f"] + [_corner(t) for t in parts[1:]])))
            elif tag == "mtllib":
                items.append(("mtllib", line))
                libs.extend(parts[1:])
            else:
                items.append(("text", line))
    return tuple(items), n_v, tuple(libs)


def save_posed_obj(path, template, vertices, mtl_name: str | None = None) -> bool:
    """Write ``template`` (an .obj) to ``path`` with its ``v`` positions replaced by ``vertices``
    (N, 3), in the template's axes and units; atomic. In another folder than the template's, its
    material libraries are copied to ``mtl_name`` (default ``<path's stem>.mtl``) beside it.
    Returns False, writing nothing, where the template does not have exactly N ``v`` lines (it
    changed since it was read)."""
    path, template = Path(path), Path(template)
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    st = template.stat()
    items, n_v, libs = _template_lines(str(template.resolve()), st.st_mtime_ns, st.st_size)
    if n_v != len(v):
        return False
    out = ["# sfpt-warp: posed copy of " + template.name]
    elsewhere = path.parent.resolve() != template.parent.resolve()
    mtl = mtl_name or f"{path.stem}.mtl"
    if elsewhere and libs:
        _copy_mtl([template.parent / lib for lib in libs], path.parent / mtl)
    rows = iter(v.tolist())
    for kind, text in items:
        if kind == "v":
            a, b, c = next(rows)
            out.append(f"v {a!r} {b!r} {c!r} {text}" if text else f"v {a!r} {b!r} {c!r}")
        elif kind == "mtllib" and elsewhere:
            if mtl is not None:
                out.append(f"mtllib {mtl}")  # the first line names the copy of every library
                mtl = None
        else:
            out.append(text)
    with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8") as fh:
        fh.write("\n".join(out) + "\n")
    return True
