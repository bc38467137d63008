"""What a user may hand in as a mesh or a pose (paths, trimesh meshes, arrays, animated glTF),
turned into project-frame meshes (+Y up, +Z front, file order and units kept), and a check that a
rest mesh stands upright and faces +Z."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sfpt_warp.errors import InputError
from sfpt_warp.mesh import Mesh, axis_rotation, check_pair, load_mesh, to_project_frame

__all__ = ["MAX_FPS", "TransferWarning", "as_mesh", "check_fps", "clip_frames", "orientation_warnings", "posed_points"]


class TransferWarning(UserWarning):
    """A fixable problem with the inputs (the transfer goes on): scale, orientation, topology."""



def _triangulate(faces, what: str, path=None) -> np.ndarray:
    """(F, 3) int64 triangles from (F, k >= 3) polygons or a list of polygons (fan, in place)."""
    if isinstance(faces, np.ndarray) or hasattr(faces, "detach"):
        f = np.asarray(faces.detach().cpu() if hasattr(faces, "detach") else faces)
        if f.ndim == 2 and f.shape[1] == 3:
            return f
        if f.ndim == 2 and f.shape[1] > 3:
            idx = np.arange(1, f.shape[1] - 1)
            tris = np.stack([np.repeat(f[:, :1], len(idx), 1), f[:, idx], f[:, idx + 1]], -1)
            return tris.reshape(-1, 3)
        if f.size == 0:
            return f.reshape(0, 3)
        raise InputError(f"{what}: faces must be (F, 3) triangles or (F, k) polygons with k >= 3, "
                         f"got shape {f.shape}", path)
    tris = []
    for poly in faces:
        poly = list(poly)
        if len(poly) < 3:
            raise InputError(f"{what}: a face has {len(poly)} corners (need at least 3)", path)
        tris += [(poly[0], poly[i], poly[i + 1]) for i in range(1, len(poly) - 1)]
    return np.asarray(tris).reshape(-1, 3)


def _is_array(x) -> bool:
    return isinstance(x, np.ndarray) or isinstance(x, torch.Tensor)


def as_mesh(obj, up: str = "+y", front: str = "+z", role: str = "target") -> Mesh:
    """Any accepted mesh input -> ``sfpt_warp.mesh.Mesh`` (project frame, input order kept).

    Args:
        obj: a path (OBJ, OFF, PLY, STL, glTF, GLB), a ``trimesh.Trimesh``, a ``Mesh`` (used as
            it is: its own ``up`` / ``front``), or a (vertices (N, 3), faces (F, k)) pair
            (polygons are fan-triangulated).
        up, front: the axes of a path / trimesh / array input (default glTF's +Y up, +Z front).
        role: "target", "source rest", ... for messages.
    Raises:
        InputError: unreadable files, unsupported objects, malformed arrays.
    """
    if isinstance(obj, Mesh):
        return obj
    if isinstance(obj, (str, os.PathLike)):
        return load_mesh(obj, up=up, front=front)
    name = type(obj).__name__
    if name == "Scene" and hasattr(obj, "geometry"):
        raise InputError(f"the {role} is a trimesh.Scene: pass a single mesh (scene.to_mesh()) or "
                         "the file's path")
    if hasattr(obj, "vertices") and hasattr(obj, "faces"):  # trimesh.Trimesh and look-alikes
        v, f = np.asarray(obj.vertices), np.asarray(obj.faces)
    elif isinstance(obj, (tuple, list)) and len(obj) == 2:
        v, f = obj
        v = np.asarray(v.detach().cpu() if hasattr(v, "detach") else v)
    else:
        raise InputError(f"the {role}: expected a mesh file path, a trimesh.Trimesh, a "
                         f"sfpt_warp.mesh.Mesh or a (vertices, faces) pair, got {name}")
    what = f"the {role} mesh"
    try:
        v = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{what}: vertices are not numbers") from None
    if v.ndim != 2 or v.shape[1] != 3:
        raise InputError(f"{what}: vertices must be an (N, 3) array, got shape {v.shape}")
    f = _triangulate(f, what)
    if f.size and not np.issubdtype(f.dtype, np.integer):
        if not np.all(np.isfinite(f)) or not np.all(f == np.round(f)):
            raise InputError(f"{what}: face indices must be integers")
    rot = axis_rotation(up, front)
    return Mesh(v @ rot.T, f.astype(np.int64).reshape(-1, 3), None, up, front)


def posed_points(obj, rest: Mesh, role: str, up: str, front: str) -> tuple[np.ndarray, Any]:
    """A posed frame of ``rest`` -> ((N, 3) project-frame points, path or None).

    ``obj``: anything ``as_mesh`` takes, or an (N, 3) array of vertices in ``rest``'s axes.
    """
    if _is_array(obj):
        p = np.asarray(obj.detach().cpu() if hasattr(obj, "detach") else obj, dtype=np.float64)
        path = None
        if p.ndim == 2 and p.shape[1] == 3:
            p = to_project_frame(p, rest.up, rest.front)
    else:
        m = as_mesh(obj, up, front, role)
        p, path = m.vertices, m.path
    check_pair(rest.vertices, p, path=path, name=role.replace("posed ", ""))
    return np.asarray(p, dtype=np.float64), path


def orientation_warnings(vertices: np.ndarray, name: str = "target") -> list[str]:
    """Simple checks that a rest mesh stands upright (+Y up) and faces +Z.

    - Lying down / not Y-up: the Y extent (height) is the smallest of the three bounding-box
      extents and less than half the largest. (Flat creatures - spread wings, fish, spiders,
      snakes: 9 of the 51 shared character files - trigger it too: the message says so.)
    - Facing away (-Z): for humanoid-shaped meshes (depth Z < 0.6 x height), the feet (lowest
      4 % of the height) lie behind the shins (12-25 %) by more than 2 % of the height. Toes point
      forwards: on the 10 humanoid-shaped shared characters this feature is -0.019 .. +0.052,
      so only clearly reversed feet are reported (7 of the 10 when turned around).
    Args:
        vertices: (N, 3) project-frame positions (+Y up, +Z front expected), any units.
    Returns:
        Warning sentences (possibly none), each saying what to pass.
    """
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    if len(v) < 4 or not np.isfinite(v).all():
        return []
    lo, hi = v.min(0), v.max(0)
    ext = hi - lo
    h = float(ext[1])
    out = []
    if h <= 0:
        return out
    if ext[1] < min(ext[0], ext[2]) and ext[1] < 0.5 * ext.max():
        axis = "XZ"[int(np.argmax(ext[[0, 2]]))]
        out.append(f"the {name} may be lying down or not +Y up: its height (Y extent {h:.3g}) is "
                   f"its smallest extent, {ext.max() / h:.1f}x below its {axis} extent. If the "
                   f"file is Z-up (Blender, anny), pass --up +z --front -y (API: up='+z', "
                   f"front='-y'); if the {axis} axis is its up, pass --up +{axis.lower()} (or "
                   f"-{axis.lower()}); ignore this for a flat creature (wings, spider, snake)")
        return out
    if ext[2] < 0.6 * h:
        y = (v[:, 1] - lo[1]) / h
        feet, shin = v[y < 0.04], v[(y > 0.12) & (y < 0.25)]
        if len(feet) and len(shin):
            toe = (feet[:, 2].mean() - shin[:, 2].mean()) / h
            if toe < -0.02:
                out.append(f"the {name} may face away (-Z): its feet point to -Z ({toe:+.3f} x "
                           "height behind the shins). The network expects +Z front: if the "
                           "character faces -Z, pass --front -z (API: front='-z')")
    return out


MAX_FPS = 1000.0
"""Highest frame rate accepted for sampling or writing an animation."""


def check_fps(fps, what: str = "the frame rate", path=None) -> None:
    """InputError unless ``fps`` is None or a number in (0, MAX_FPS]; ``what`` names it ("--fps")."""
    if fps is not None and not (np.isfinite(fps) and 0 < fps <= MAX_FPS):
        raise InputError(f"{what} must be a number in (0, {MAX_FPS:g}] (frames per second), got {fps}", path)


def clip_frames(path, fps: float | None = None, clip=None) -> tuple[list[np.ndarray], float, str]:
    """Sample one clip of an animated glTF: (frames (N, 3) in the file's axes, fps, name).

    ``clip``: None = the file's first clip, an index (0-based) or a name (``RiggedCharacter.clip``).
    Frames at ``fps`` if given, else at the file's keyframe rate when its keys are evenly spaced
    (else 30 fps), from the clip's start to its end, vertices in the order ``load_mesh`` gives
    (bind pose). An unknown clip or a bad ``fps`` raises :class:`InputError` (the clips listed).
    """
    from sfpt_warp.rig.gltf import load_rigged

    path = Path(path)
    check_fps(fps, path=path)
    rig = load_rigged(path)
    if not rig.clips:
        raise InputError("the glTF file has no animation clip", path)
    clip = rig.clip(0 if clip is None else clip)
    if fps is None:
        fps = 30.0
        longest = max(clip.channels, key=lambda c: len(c.times))
        dt = np.diff(np.asarray(longest.times, dtype=np.float64))
        if len(dt) and dt.min() > 0 and (dt.max() - dt.min()) <= 1e-3 * dt.mean():
            fps = float(round(1.0 / dt.mean(), 3))
    n = max(int(np.floor(clip.duration * fps + 1e-6)) + 1, 1)
    times = clip.start + np.arange(n) / fps
    frames = [rig.pose(clip, float(t)) for t in times]
    return frames, float(fps), clip.name
