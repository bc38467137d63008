"""What a user touches from Python: ``PoseTransfer`` (``sfpt transfer`` is ``sfpt_warp.transfer_cli``).

Pipeline for one pose (docs/usage.md):

1. read the three meshes without reordering (``sfpt_warp.inputs``; paths, trimesh meshes,
   ``Mesh`` objects or (vertices, faces) arrays are accepted), validate them;
2. weld + decimate + normalise source rest and target (``prepare_for_network``); the posed
   source must have the source rest's vertices and uses the source rest's normalisation;
3. the network (eval mode, no_grad) predicts the target's skinning weights, part centres and
   part transforms (``sfpt_warp.model.SFPT``, run in halves: ``sfpt_warp.halves``), optionally
   refined (``sfpt_warp.refine``);
4. LBS poses the target's network mesh; the result is mapped back onto every vertex of the
   target file, in the file's order, axes and units (``NetworkMesh.to_file``).

Frames of a sequence share steps 1-2 and the rest-mesh half of step 3 (``sfpt_warp.motion``).

Spaces: "network space" = project axes (+Y up, +Z front), the rest mesh's bbox centre at the
origin, height 1. "File space" = the target file's declared axes (``up`` / ``front``) and units.
Part transforms act about part centres: ``v' = R_k (v - C_k) + C_k + t_k`` (docs/conventions.md).
"""

from __future__ import annotations

import hashlib
import time
import warnings
from collections import OrderedDict
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from sfpt_warp.errors import InputError
from sfpt_warp.halves import (MeshHalf, Prediction, RestHalves, lbs_frames, mesh_half, mesh_halves,
                              pair_halves, predict_transforms)
from sfpt_warp.inputs import TransferWarning, as_mesh, clip_frames, orientation_warnings, posed_points
from sfpt_warp.mesh import (DEFAULT_MAX_FACES, Mesh, NetworkMesh, axis_rotation, from_project_frame,
                            prepare_for_network, save_mesh, to_project_frame)

__all__ = [
    "DEFAULT_WEIGHTS",
    "Prepared",
    "TransferResult",
    "PoseTransfer",
    "load_model",
    # what a user hands in (sfpt_warp.inputs), here too for the API's users
    "TransferWarning",
    "as_mesh",
    "clip_frames",
    "orientation_warnings",
]

DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "sfpt_default.safetensors"
"""Where the integrator ships the trained weights (``PoseTransfer.from_pretrained()``)."""

MESH_OUTPUTS = (".obj", ".ply", ".off")
"""Extensions written by ``save_mesh`` with exactly the target's vertices and faces."""


@dataclass
class Prepared:
    """One character ready for the network.

    Attributes:
        mesh: the input as read (project frame, file order; ``mesh.up`` / ``mesh.front`` = the
            file's axes).
        net: its ``NetworkMesh`` (welded, normalised, decimated; maps to and from the file).
        warnings: fixable problems found (already emitted as ``TransferWarning``).
        key: digest of what was prepared (the mesh as read, its role, axes and the face budget);
            equal keys = the same preparation (:class:`PoseTransfer`'s caches use it).
        turn: its heading turn (``sfpt_warp.heading``), computed on first use with ``heading``.
    """

    mesh: Mesh
    net: NetworkMesh
    warnings: list[str] = field(default_factory=list)
    key: str = ""
    turn: Any = None

    @property
    def name(self) -> str:
        return self.mesh.path or "(array)"

    def to_network(self, project_points: np.ndarray) -> np.ndarray:
        """(N, 3) project-frame points of this mesh (a posed frame) -> (M, 3) float32 network space."""
        return self.net.to_network(from_project_frame(project_points, self.net.up, self.net.front))


def _digest(*parts) -> str:
    """Content digest of arrays (dtype, shape and bytes) and plain values."""
    h = hashlib.blake2b(digest_size=16)
    for x in parts:
        if isinstance(x, np.ndarray):
            a = np.ascontiguousarray(x)
            h.update(f"{a.dtype.str}{a.shape}".encode())
            h.update(a.data)
        else:
            h.update(repr(x).encode())
        h.update(b"|")
    return h.hexdigest()


# ----------------------------------------------------------------------------------------------
# Results


def _np(x, dtype=np.float64) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=dtype)


@dataclass
class TransferResult:
    """One transferred pose, on the target file's own vertices.

    Attributes:
        vertices: (N, 3) float64 posed target, file vertex order, the file's axes and units.
        faces: (F, 3) int64 the target's faces (all of them, degenerate ones included).
        rest_vertices: (N, 3) float64 the target as read (file axes and units).
        weights: (N, K) float32 skinning weights on the file's vertices (rows on the simplex).
        rotations: (K, 3, 3), quaternions: (K, 4) xyzw, translations: (K, 3), centres: (K, 3):
            part transforms and centres in **network space** (project axes, target rest
            normalised: bbox centre at 0, height 1).
        centres_file, rotations_file, translations_file: the same in **file space** (the file's
            axes and units): ``v' = R (v - C) + C + t`` for file-space points.
        up, front: the target file's axes; norm_centre (3,), norm_scale: its normalisation
            (project frame, file units: network = (project - centre) / scale).
        network_vertices (M, 3), network_faces (F', 3), network_weights (M, K),
            network_posed (M, 3): the network's mesh of the target (network space).
        source_posed (N_s, 3), source_faces: the posed source (project frame) for previews.
        warnings: fixable input problems found; timings: seconds per stage; refine_info.
        cycle_error: with ``check=True``, the cycle check's score (% of the source's height;
            ``sfpt_warp.cycle``): the result transferred back onto the source, compared with
            the posed source; above ``sfpt_warp.cycle.UNRELIABLE_ABOVE`` the transfer is likely
            unreliable. None without the check. ``cycle_source``: (N_s,) the round trip's
            distance per source vertex (same units), shown by :meth:`preview`.
        target_mesh: the target ``Mesh`` as read (its file and pieces): a ``.glb`` output keeps a
            glTF target's materials, textures and texture coordinates (``sfpt_warp.mesh.gltf_look``),
            an OBJ target's MTL materials (``sfpt_warp.mesh.obj_look``).
    """

    vertices: np.ndarray
    faces: np.ndarray
    rest_vertices: np.ndarray
    weights: np.ndarray
    rotations: np.ndarray
    quaternions: np.ndarray
    translations: np.ndarray
    centres: np.ndarray
    centres_file: np.ndarray
    rotations_file: np.ndarray
    translations_file: np.ndarray
    up: str
    front: str
    norm_centre: np.ndarray
    norm_scale: float
    network_vertices: np.ndarray
    network_faces: np.ndarray
    network_weights: np.ndarray
    network_posed: np.ndarray
    source_posed: np.ndarray | None = None
    source_faces: np.ndarray | None = None
    warnings: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    refine_info: Any = None
    cycle_error: float | None = None
    cycle_source: np.ndarray | None = None
    target_mesh: Any = field(default=None, repr=False)

    @property
    def n_verts(self) -> int:
        return int(len(self.vertices))

    def project_vertices(self) -> np.ndarray:
        """(N, 3) the posed target in the project frame (+Y up, +Z front, file units)."""
        return to_project_frame(self.vertices, self.up, self.front)

    def save(self, path, fps: float = 30.0, influences: int = 4, look: bool = True, refit="motion") -> Path:
        """Write the result; the format follows the extension.

        ``.obj`` / ``.ply`` / ``.off``: exactly the target's vertices (file order, axes, units)
        and faces; with ``look`` an OBJ target written to ``.obj`` is a copy of its file with the
        new positions (materials, texture coordinates, groups and polygons kept, normals
        dropped: ``sfpt_warp.mesh.obj_posed``). ``.glb``: a rigged asset (one joint per part at
        its centre, skin weights, a one-frame animation, nodes in the posed frame), +Y up as glTF
        requires, file units; with ``look`` a glTF target keeps its materials, textures and
        texture coordinates (one primitive per piece of its file) and an OBJ target its MTL
        materials (one primitive per material run), else one matte material. Its skin is fitted
        to land on this result's mesh (``refit``: ``"motion"``, ``"weights"`` or ``"off"``, as
        ``sfpt_warp.export.export_rigged_glb``).
        """
        path = Path(path)
        ext = path.suffix.lower()
        if ext in MESH_OUTPUTS:
            _save_mesh_output(path, self.vertices, self, look)
        elif ext == ".glb":
            _save_rigged(path, self, self.rotations[None], self.translations[None], fps,
                         influences, node_pose="first", look=look, refit=refit)
        else:
            raise InputError(f"cannot write {ext or '(no extension)'!r}: use .obj, .ply, .off or "
                             ".glb", path)
        return path

    def source_view(self, label: str):
        """The posed source as one ``render_views`` entry (vertices, faces, colours, title): grey,
        or after the cycle check coloured by its round-trip distance (light grey at 0, red at
        twice ``sfpt_warp.cycle.UNRELIABLE_ABOVE`` and above), the error in the title."""
        from sfpt_warp.cycle import UNRELIABLE_ABOVE

        if self.cycle_source is None:
            return (self.source_posed, self.source_faces, None, label)
        heat = np.clip(self.cycle_source / (2.0 * UNRELIABLE_ABOVE), 0.0, 1.0)[:, None]
        shade = (1.0 - heat) * np.array([0.85, 0.85, 0.85]) + heat * np.array([0.85, 0.1, 0.1])
        return (self.source_posed, self.source_faces, shade, f"{label}: round trip {self.cycle_error:.1f} %")

    def preview(self, path, size: int = 320) -> Path:
        """PNG: (posed source,) target at rest and transferred, front and side views, part colours;
        after the cycle check the source is coloured by its round-trip distance (light grey at 0,
        red at twice the warning level and above)."""
        from sfpt_warp.render import part_colors, render_views

        col = part_colors(self.weights)
        rest = to_project_frame(self.rest_vertices, self.up, self.front)
        meshes = [] if self.source_posed is None else [self.source_view("source")]
        meshes += [(rest, self.faces, col, "target rest"),
                   (self.project_vertices(), self.faces, col, "transferred")]
        render_views(meshes, path, views=("front", "side"), size=size, same_scale=False)
        return Path(path)


def _file_space(R, C, t, prep: Prepared):
    """Network-space part transforms (…, K, ...) -> file axes and units (rotations, centres, t).

    ``project = scale · network + centre`` and ``file = A^T project`` (A = axis_rotation).
    """
    A = axis_rotation(prep.net.up, prep.net.front)
    s, c = prep.net.norm.scale, prep.net.norm.centre
    C_f = (C * s + c) @ A
    t_f = (t * s) @ A
    R_f = np.einsum("ji,...jk,kl->...il", A, R, A)
    return R_f, C_f, t_f


def _save_rigged(path: Path, res, rotations, translations, fps, influences, node_pose="rest", look=True,
                 refit="motion"):
    """export_rigged_glb in the project frame (glTF: +Y up), file units, for 1 or T frames; with
    ``look``, the target file's look (:func:`_target_look`); the skin fitted to the result's meshes
    (``refit``: ``export_rigged_glb``'s)."""
    from sfpt_warp.export import export_rigged_glb

    rest = to_project_frame(res.rest_vertices, res.up, res.front)
    s, c = res.norm_scale, res.norm_centre
    posed = np.asarray(res.vertices, dtype=np.float64)  # (N, 3) or (T, N, 3): what the skin stands for
    posed = to_project_frame(posed.reshape(-1, 3), res.up, res.front).reshape(posed.shape)
    export_rigged_glb(path, rest, res.faces, res.weights, res.centres * s + c, rotations,
                      np.asarray(translations) * s, fps=fps, influences=influences, node_pose=node_pose,
                      look=_target_look(res.target_mesh) if look and res.target_mesh is not None else None,
                      targets=posed, refit=refit)


def _save_mesh_output(path: Path, vertices, res, look: bool = True, mtl_name: str | None = None) -> None:
    """A mesh output (.obj / .ply / .off) of ``vertices`` (N, 3, the target file's axes and units):
    with ``look``, an OBJ target written to .obj as a posed copy of its own file
    (``save_posed_obj``: materials, texture coordinates, groups, polygons kept; ``mtl_name`` its
    materials' copy in another folder); else, or where that file has changed since it was read
    (a TransferWarning then), ``save_mesh``'s plain file."""
    from sfpt_warp.mesh.obj_posed import save_posed_obj

    src = getattr(res.target_mesh, "path", None)
    if look and path.suffix.lower() == ".obj" and src and Path(src).suffix.lower() == ".obj" and Path(src).is_file():
        if save_posed_obj(path, src, vertices, mtl_name):
            return
        warnings.warn(f"{src}: the target file no longer has {len(vertices)} vertices (it changed since it was "
                      f"read): {path} is a plain OBJ without its materials", TransferWarning, stacklevel=3)
    save_mesh(path, to_project_frame(np.asarray(vertices, dtype=np.float64), res.up, res.front), res.faces,
              up=res.up, front=res.front)


def _target_look(mesh):
    """What the GLB keeps of the target file's look: a glTF's materials, textures and texture
    coordinates (``gltf_look``), or an OBJ's MTL materials (``obj_look``, whose notes on what it
    could not keep become TransferWarnings); None for other files."""
    from sfpt_warp.mesh.gltf_look import gltf_look
    from sfpt_warp.mesh.obj_look import obj_look

    look = gltf_look(mesh)
    if look is None:
        look, notes = obj_look(mesh)
        for note in notes:
            warnings.warn(note, TransferWarning, stacklevel=3)
    return look


# ----------------------------------------------------------------------------------------------
# The user-facing object


def _pick_device(device) -> torch.device:
    if device is None or str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise InputError(f"unknown device {device!r}: use cpu, cuda or cuda:N") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"device {device!r} requested but CUDA is not available here: use "
                         "--device cpu")
    if dev.type not in ("cpu", "cuda"):
        raise InputError(f"unsupported device {device!r}: use cpu or cuda")
    return dev


def load_model(weights, device="cpu"):
    """An ``SFPT`` network with weights from a ``.safetensors`` file (never a pickle).

    Accepts a bare ``state_dict`` or a training checkpoint (keys prefixed ``model.``).
    Raises:
        InputError: missing / unreadable file, or tensors that do not fit the network.
    """
    from sfpt_warp.checkpoint import load_fitting, load_tensors, network_tensors
    from sfpt_warp.model import SFPT, with_optional_state

    path = Path(weights)
    if path.suffix.lower() != ".safetensors":
        raise InputError("model weights must be a .safetensors file (pickled checkpoints are "
                         "never loaded)", path)
    tensors = with_optional_state(network_tensors(load_tensors(path, device="cpu")))
    head = tensors.get("skinning.head.weight")
    if head is None:
        raise InputError("not SFPT weights (no skinning.head.weight tensor)", path)
    model = SFPT(num_parts=int(head.shape[0]))
    load_fitting(model, tensors, path)
    return model.to(device).eval()


def _warn_cycle(errs: np.ndarray, tgt: Prepared) -> None:
    """Warn (``TransferWarning``) when the cycle check flags frames as likely unreliable."""
    from sfpt_warp.cycle import UNRELIABLE_ABOVE

    bad = np.flatnonzero(errs > UNRELIABLE_ABOVE)
    if len(bad):
        where = f"{tgt.mesh.path}: " if tgt.mesh.path else ""
        frames = "" if len(errs) == 1 else f" in {len(bad)} of {len(errs)} frames"
        warnings.warn(f"{where}the cycle check flags this transfer as likely unreliable{frames} "
                      f"(cycle error up to {errs[bad].max():.1f} % of the source's height, above "
                      f"{UNRELIABLE_ABOVE:g}); look at the result before using it", TransferWarning,
                      stacklevel=4)


COLLAPSE_WARN = 0.05
"""Warn when linear blend skinning collapses at least this share of the target's vertices in a
frame (``sfpt_warp.rotation_skinning.collapse_share``)."""


def _warn_collapse(pred: Prediction, tgt: Prepared) -> None:
    """Warn (``TransferWarning``) when LBS collapses a share of the target's vertices in some frame
    (parts turned far against their neighbours: a head spun round, a limb twisted) and say what
    poses them without collapsing."""
    from sfpt_warp.rotation_skinning import COLLAPSED_BELOW, collapse_share

    share = _np(collapse_share(pred.weights, pred.quats))
    bad = np.flatnonzero(share >= COLLAPSE_WARN)
    if len(bad):
        where = f"{tgt.mesh.path}: " if tgt.mesh.path else ""
        frames = ("" if len(share) == 1 else f" in frame {bad[0]} of {len(share)}" if len(bad) == 1 else
                  f" in {len(bad)} of {len(share)} frames (first: frame {bad[0]}, worst: frame {int(share.argmax())})")
        warnings.warn(f"{where}linear blend skinning collapses up to {share.max() * 100:.0f} % of the "
                      f"target's vertices{frames}: parts turned far against their neighbours (e.g. a head "
                      f"spun round) squash the vertices blended between them (shrunk below "
                      f"{COLLAPSED_BELOW:g} of their size); look at the result. --skinning rotation "
                      f"(skinning=\"rotation\") poses them with one rotation each, without collapsing "
                      f"(not the network's model: not always closer)", TransferWarning, stacklevel=4)


class PoseTransfer:
    """Pose transfer between two characters with a trained SFPT network.

    Args:
        model: an ``sfpt_warp.model.SFPT`` (put in eval mode and on ``device`` here).
        device: "cpu", "cuda", "cuda:N", or None = cuda if available else cpu.
        max_faces: the network's face budget; larger meshes are decimated (default 5000).
        batch_size: frames per network batch for sequences.
        cache: how many prepared meshes (and as many meshes' rest halves: skinning weights,
            rest encoding, part centres) to keep, keyed by content and role: a mesh seen before
            in the same role (source rest or target) skips its preparation and its rest half, so
            one source posed onto many targets runs the source's rest half once, and a repeated
            transfer onto the same target skips both (0 = no cache). The cached rest halves
            assume ``model`` does not change: call :meth:`clear_cache` after changing its weights
            or its message precision.
        mirror: also run the network on the pair mirrored left-right and average the two
            predictions part by part (``sfpt_warp.mirror``; the result is still one set of K
            parts). 1.5–1.7 % lower PMD on the anny test sets, 0.6–0.8 % higher on the rigged
            test characters, less edge distortion on all, ~1.8× the time of a transfer
            (docs/results.md, docs/benchmarks.md). Off by default.
        heading: turn a source or target that faces up to 30° away from +Z (about +Y) to face it
            before the network, and the answer back (``sfpt_warp.heading``): the heading is read
            off the mesh's left-right symmetry; meshes that face +Z within 3°, or that are not
            clearly symmetric, are left as they are. On by default.
        precision: the dtype of the network's per-message products (``SFPT.set_message_precision``):
            "auto" (default) = bfloat16 on a CPU with AMX (Intel Sapphire Rapids and later: a
            transfer 12–21 % faster, PMD within 0.002 of float32 on the test and validation splits;
            docs/benchmarks.md), float32 elsewhere; or "float32" / "bfloat16". Sets it on ``model``.
        travel: "keep" (or True, the default): a source that travels across the floor (root
            motion: a walk, a dodge) is given to the network in place and its horizontal travel
            put back on the target, scaled by the ratio of the two hip heights
            (``sfpt_warp.travel``); a source within 0.2 of its height of its rest place, or
            falling / lying down, is left as it is. The network alone distorts a source moved far
            from its rest place: on anny validation pairs with the clips' root motion, centred
            PMD (the pose, wherever it stands) 2.31 → 1.58 (1.54 in place), PMD 6.62 → 4.79
            (docs/usage.md, "Root travel"). "in-place": the same, but the travel is not put back
            (the target stays within ~0.2 of its height of its rest place: an in-place clip, as
            engines want for locomotion driven by code). "off" (or False): the source as it is.
        skinning: "linear" (default): the target posed by linear blend skinning about the part
            centres, the method's model, what the network was trained with; a transfer warns when
            it collapses a share of the vertices (parts turned far apart, e.g. a robot's head spun
            180°: the blend of the turned and the still parts squashes what lies between).
            "rotation": each vertex posed by one rotation, its parts' quaternions blended, about its
            blended part centre (``sfpt_warp.rotation_skinning``): no collapse, equal to LBS where
            a vertex's parts share a rotation, a little worse than LBS on the validation split
            otherwise (anny 1.6736 → 1.6807 PMD, fox 9.02 → 9.34, cyberpunk 5.52 → 5.42;
            docs/usage.md). The rigged GLB stays a linear skin, fitted to the meshes posed so.
    Example:
        >>> pt = PoseTransfer.from_pretrained()
        >>> res = pt.transfer("src_rest.obj", "src_pose.obj", "target.glb")
        >>> res.save("target_posed.obj"); res.save("target_rigged.glb")
    """

    def __init__(self, model, device=None, max_faces: int = DEFAULT_MAX_FACES,
                 batch_size: int = 8, cache: int = 8, mirror: bool = False, heading: bool = True,
                 precision: str = "auto", travel: bool | str = True, skinning: str = "linear"):
        from sfpt_warp.model import SFPT

        if not isinstance(model, SFPT):
            raise InputError(f"PoseTransfer needs an sfpt_warp.model.SFPT, got "
                             f"{type(model).__name__}; use PoseTransfer.from_pretrained()")
        if int(max_faces) < 4 or int(batch_size) < 1 or int(cache) < 0:
            raise InputError(f"max_faces must be >= 4, batch_size >= 1 and cache >= 0, got "
                             f"{max_faces}, {batch_size}, {cache}")
        self.device = _pick_device(device)
        self.model = model.to(self.device).eval()
        self.model.set_message_precision(precision, self.device)
        self.max_faces = int(max_faces)
        self.batch_size = int(batch_size)
        self.cache_size = int(cache)
        self.mirror = bool(mirror)
        self.heading = bool(heading)
        self.travel = travel
        self.skinning = skinning
        self._prepared: OrderedDict[str, Prepared] = OrderedDict()
        self._halves: OrderedDict[str, MeshHalf] = OrderedDict()
        self._batches: OrderedDict[str, Any] = OrderedDict()

    @property
    def precision(self) -> str:
        """The network's message precision now in use ("float32" or "bfloat16"; the model's own)."""
        return self.model.message_precision

    @property
    def travel(self) -> str:
        """The root travel mode: "keep", "in-place" or "off" (see the class; True / False set
        "keep" / "off")."""
        return self._travel

    @travel.setter
    def travel(self, value) -> None:
        modes = {True: "keep", False: "off", "keep": "keep", "in-place": "in-place", "off": "off"}
        if isinstance(value, (bool, str)) and value in modes:
            self._travel = modes[value]
        else:
            raise InputError(f"travel must be 'keep', 'in-place' or 'off' (or True / False), got {value!r}")

    @property
    def skinning(self) -> str:
        """How the target is posed by its part transforms: "linear" (LBS, the method's) or
        "rotation" (``sfpt_warp.rotation_skinning``); see the class."""
        return self._skinning

    @skinning.setter
    def skinning(self, value) -> None:
        from sfpt_warp.rotation_skinning import check_skinning

        self._skinning = check_skinning(value)

    def clear_cache(self) -> None:
        """Forget the prepared meshes, their collated batches and rest halves kept for repeated transfers."""
        self._prepared.clear()
        self._halves.clear()
        self._batches.clear()

    @staticmethod
    def _recall(store: OrderedDict, key):
        """The cached value of ``key`` (now the most recently used), or None."""
        if key is None or key not in store:
            return None
        store.move_to_end(key)
        return store[key]

    def _remember(self, store: OrderedDict, key, value) -> None:
        # with mirror, each mesh has two rest halves (its own and its mirror image's)
        size = self.cache_size * (2 if store is self._halves and self.mirror else 1)
        if size and key is not None:
            store[key] = value
            while len(store) > size:
                store.popitem(last=False)

    @classmethod
    def from_pretrained(cls, weights=None, device=None, **kwargs) -> "PoseTransfer":
        """The network with the bundled weights (default) or the ``.safetensors`` file ``weights``."""
        if weights is None:
            if not DEFAULT_WEIGHTS.is_file():
                raise InputError(
                    "the bundled weights sfpt_warp/weights/sfpt_default.safetensors are missing "
                    "(not shipped with this install yet): pass a weights file, "
                    "PoseTransfer.from_pretrained(weights='model.safetensors') / "
                    "sfpt transfer --weights model.safetensors")
            weights = DEFAULT_WEIGHTS
        dev = _pick_device(device)
        return cls(load_model(weights, dev), dev, **kwargs)

    # -- steps ------------------------------------------------------------------------------
    def prepare(self, obj, role: str = "target", up: str = "+y", front: str = "+z") -> Prepared:
        """Read (any ``as_mesh`` input), validate, weld + normalise + decimate one rest mesh.

        Warnings (scale, topology, orientation) are emitted as ``TransferWarning`` and kept.
        """
        mesh = as_mesh(obj, up, front, role)
        key = _digest(mesh.vertices, mesh.faces, role, mesh.path, up, front, self.max_faces)
        hit = self._recall(self._prepared, key)
        if hit is not None:
            for m in hit.warnings:  # a cached preparation warns as the first one did
                warnings.warn(m, TransferWarning, stacklevel=3)
            return hit
        # runs check_mesh; on CUDA the maps' closest-point searches run there too (the same maps)
        net = prepare_for_network(mesh, max_faces=self.max_faces, name=role,
                                  device=str(self.device) if self.device.type == "cuda" else None)
        msgs = list(net.warnings)
        msgs += orientation_warnings(mesh.vertices, role)
        if net.decimated:
            msgs.append(f"the {role} has {mesh.n_faces} faces, more than the network's "
                        f"{self.max_faces}: decimated to {len(net.faces)} for the network "
                        "(the result keeps every vertex of the file)")
        where = f"{mesh.path}: " if mesh.path else ""
        for m in msgs:
            warnings.warn(where + m, TransferWarning, stacklevel=3)
        prep = Prepared(mesh, net, [where + m for m in msgs], key)
        self._remember(self._prepared, key, prep)
        return prep

    def source_frames(self, src: Prepared, posed: Sequence, up: str = "+y", front: str = "+z"
                      ) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Posed frames of the source -> (project-frame (N_s, 3) frames, network (M_s, 3) frames).

        Each frame: a path / mesh / (vertices, faces) pair / (N_s, 3) vertex array with the source
        rest's vertices in the same order; uses the source rest's normalisation.
        """
        proj, net = [], []
        for i, p in enumerate(posed):
            role = "posed source" if len(posed) == 1 else f"posed source (frame {i})"
            pts, _ = posed_points(p, src.mesh, role, up, front)
            proj.append(pts)
            net.append(src.to_network(pts))
        return proj, net

    def _batch(self, prep: Prepared):
        """The network mesh of ``prep`` as a one-mesh ``MeshBatch`` on the device; from the cache
        when this preparation was collated before (edges, graph and normals are host work)."""
        from sfpt_warp.batch import collate_meshes

        key = prep.key or None  # keyed like the rest halves (which also live on self.device)
        batch = self._recall(self._batches, key)
        if batch is None:
            batch = collate_meshes([(prep.net.vertices, prep.net.faces)], self.device, names=[prep.name])
            self._remember(self._batches, key, batch)
        return batch

    @staticmethod
    def _half_key(prep: Prepared, mirrored: bool, turned: bool = False):
        """Cache key of a mesh's rest half (its mirror image's and its turned image's have their
        own); None = not cached (a Prepared made elsewhere has no key)."""
        if not prep.key:
            return None
        return prep.key + ("|turned" if turned and prep.turn.active else "") + ("|mirrored" if mirrored else "")

    def _turns(self, src: Prepared, tgt: Prepared):
        """The heading turns of the pair (``sfpt_warp.heading``, computed once per preparation), or
        None when ``heading`` is off or neither mesh is turned."""
        if not self.heading:
            return None
        from sfpt_warp.heading import heading_turn

        for prep, role in ((src, "source"), (tgt, "target")):
            if prep.turn is None:
                prep.turn = heading_turn(prep.net.vertices, self.device)
                if prep.turn.active:
                    where = f"{prep.mesh.path}: " if prep.mesh.path else ""
                    msg = (f"the {role} faces {abs(prep.turn.deg):.1f}° off the front axis, towards "
                           f"{'+X' if prep.turn.deg > 0 else '-X'} (read off its left-right symmetry); it is turned "
                           f"about +Y to face the front for the network, and the result turned back "
                           f"(--no-heading / heading=False: keep it as is)")
                    prep.warnings.append(msg)
                    warnings.warn(where + msg, TransferWarning, stacklevel=4)
        return (src.turn, tgt.turn) if src.turn.active or tgt.turn.active else None

    @staticmethod
    def _turned(turns, src_b, tgt_b, frames_net: Sequence[np.ndarray]):
        """The pair's batches and the source's network frames in the canonical frames of ``turns``."""
        from sfpt_warp.heading import turn_mesh_batch

        ts, tt = turns
        return turn_mesh_batch(src_b, [ts]), turn_mesh_batch(tgt_b, [tt]), [ts.apply(f) for f in frames_net]

    @staticmethod
    def _turn_prediction(pred: Prediction, turn, back: bool) -> Prediction:
        """``pred``'s target parts (and the source's transforms, which the refinement applies to
        the target) from the target's canonical frame to its own (``back``) or the other way."""
        from sfpt_warp.heading import turn_parts

        c, _, q, t = turn_parts([turn], pred.centres[None], None, pred.quats[None], pred.translations[None], back)
        _, R, _, ts = turn_parts([turn], None, pred.src_rot[None], None, pred.src_trans[None], back)
        return replace(pred, centres=c[0], quats=q[0], translations=t[0], src_rot=R[0], src_trans=ts[0])

    def _mesh_half(self, prep: Prepared, batch, mirrored: bool = False, turned: bool = False) -> MeshHalf:
        """One mesh's rest half, from the cache when this mesh was seen before in this role."""
        key = self._half_key(prep, mirrored, turned)
        half = self._recall(self._halves, key)
        if half is None:
            half = mesh_half(self.model, batch)
            self._remember(self._halves, key, half)
        return half

    def _rest_halves(self, src: Prepared, tgt: Prepared, src_b, tgt_b, mirrored: bool = False,
                     turned: bool = False) -> RestHalves:
        """The pair's rest halves, each mesh's half from the cache when that mesh was seen before;
        on CUDA two new meshes run as one network batch (:func:`mesh_halves`). ``mirrored``: the
        batches are the meshes' mirror images (:func:`sfpt_warp.mirror.mirror_mesh_batch`);
        ``turned``: they are in their heading turns' canonical frames (:meth:`_turned`)."""
        ks, kt = self._half_key(src, mirrored, turned), self._half_key(tgt, mirrored, turned)
        if self.device.type == "cuda" and ks and kt and ks != kt and \
                self._recall(self._halves, ks) is None and self._recall(self._halves, kt) is None:
            hs, ht = mesh_halves(self.model, [src_b, tgt_b])
            self._remember(self._halves, ks, hs)
            self._remember(self._halves, kt, ht)
            return pair_halves(hs, ht)
        return pair_halves(self._mesh_half(src, src_b, mirrored, turned), self._mesh_half(tgt, tgt_b, mirrored, turned))

    def predict(self, src: Prepared, frames_net: Sequence[np.ndarray], tgt: Prepared,
                refine: bool = False, refine_steps: int = 300, batches=None) -> Prediction:
        """Network (and optional refinement) for T network-space frames of the source.
        ``batches``: the two meshes' ``MeshBatch``es (source rest, target) if already collated."""
        src_b, tgt_b = batches or (self._batch(src), self._batch(tgt))
        frames = list(frames_net)
        turns = self._turns(src, tgt)
        if turns:  # the network runs on the meshes turned to face +Z (sfpt_warp.heading)
            src_b, tgt_b, frames = self._turned(turns, src_b, tgt_b, frames)
        turned = turns is not None
        halves = self._rest_halves(src, tgt, src_b, tgt_b, turned=turned)
        pred = predict_transforms(self.model, src_b, frames, src.net.faces, tgt_b, self.batch_size, halves=halves)
        if self.mirror:
            pred = self._mirror_averaged(pred, src, frames, tgt, src_b, tgt_b, turned)
        if turns:
            pred = self._turn_prediction(pred, turns[1], back=True)
        if refine:
            pred = self.refine(pred, tgt, refine_steps)
        return pred

    def _mirror_averaged(self, pred: Prediction, src: Prepared, frames_net: list, tgt: Prepared,
                         src_b, tgt_b, turned: bool = False) -> Prediction:
        """``pred`` averaged part by part with the prediction for the pair mirrored left-right
        (``sfpt_warp.mirror``); the source transforms (refinement's pseudo ground truth) stay the
        direct run's."""
        from sfpt_warp.mirror import average_mirrored_run, mirror_mesh_batch, mirror_points

        src_m, tgt_m = mirror_mesh_batch(src_b), mirror_mesh_batch(tgt_b)
        halves = self._rest_halves(src, tgt, src_m, tgt_m, mirrored=True, turned=turned)
        pm = predict_transforms(self.model, src_m, [mirror_points(f) for f in frames_net],
                                src.net.faces[:, ::-1].copy(), tgt_m, self.batch_size, halves=halves)
        one = lambda p: (p.weights[None], p.centres[None], p.quats[None], p.translations[None])  # noqa: E731
        W, C, q, t = average_mirrored_run(tgt_b.verts, one(pred), one(pm), n_verts=tgt_b.n_verts)
        return replace(pred, weights=W[0], centres=C[0], quats=q[0], translations=t[0])

    def check(self, src: Prepared, frames_net: Sequence[np.ndarray], tgt: Prepared,
              pred: Prediction, batches=None) -> np.ndarray:
        """Cycle check of ``pred`` (T frames): (T, M_s) round-trip distances on the source's
        network vertices, % of the source's height (``sfpt_warp.cycle.cycle_distances``; their
        mean per frame is the cycle error). The way back uses the two meshes' cached rest halves
        in swapped roles: no second skinning or rest encoding; it is the network alone (no
        mirror average, as the warning level was calibrated), whatever ``pred`` came from. ``batches``: as in :meth:`predict`."""
        from sfpt_warp.cycle import cycle_distances

        src_b, tgt_b = batches or (self._batch(src), self._batch(tgt))
        frames = list(frames_net)
        turns = self._turns(src, tgt)
        if turns:  # in the canonical frames, as the prediction was made (distances do not change)
            src_b, tgt_b, frames = self._turned(turns, src_b, tgt_b, frames)
            pred = self._turn_prediction(pred, turns[1], back=False)
        turned = turns is not None
        back = pair_halves(self._mesh_half(tgt, tgt_b, turned=turned), self._mesh_half(src, src_b, turned=turned))
        return cycle_distances(self.model, src_b, tgt_b, tgt.net.faces, back, pred, frames, self.batch_size)

    def refine(self, pred: Prediction, tgt: Prepared, steps: int = 300) -> Prediction:
        """Test-time refinement of the T frames' part transforms (``sfpt_warp.refine``)."""
        try:
            from sfpt_warp.refine import refine_transforms
        except ImportError as e:
            raise NotImplementedError(
                f"refine=True needs sfpt_warp.refine.refine_transforms, which is not available "
                f"in this install ({e}); run without refine / --refine") from None
        T = pred.quats.shape[0]
        dev, dt = pred.quats.device, pred.quats.dtype
        rest = torch.as_tensor(tgt.net.vertices, dtype=dt, device=dev).expand(T, -1, -1)
        edges = self._batch(tgt).edges[0].to(dev)  # (E, 2): a one-mesh batch has no edge padding
        q, t, info = refine_transforms(
            rest.contiguous(), pred.weights, pred.centres.expand(T, -1, -1).contiguous(),
            pred.quats, pred.translations, edges, source=(pred.src_rot.to(dt), pred.src_trans.to(dt)),
            steps=int(steps))
        return replace(pred, quats=q, translations=t, refine_info=info)

    def pose(self, tgt: Prepared, pred: Prediction, quats=None, translations=None
             ) -> tuple[np.ndarray, np.ndarray]:
        """The target's network mesh posed (LBS, or with :attr:`skinning` "rotation" the rotation
        blend of ``sfpt_warp.rotation_skinning``), mapped back to the file.

        Returns:
            (T, N, 3) float64 file-space vertices (file order, axes, units) and
            (T, M, 3) float64 network-space posed network mesh.
        """
        q = pred.quats if quats is None else torch.as_tensor(quats, dtype=pred.quats.dtype,
                                                              device=pred.quats.device)
        t = pred.translations if translations is None else torch.as_tensor(
            translations, dtype=pred.quats.dtype, device=pred.quats.device)
        verts = torch.as_tensor(tgt.net.vertices, dtype=q.dtype, device=q.device)
        if self.skinning == "rotation":
            from sfpt_warp.rotation_skinning import rotation_blend_frames

            posed = _np(rotation_blend_frames(verts, pred.weights, pred.centres, q, t))
        else:
            posed = _np(lbs_frames(verts, pred.weights, pred.centres, q, t))
        if not np.isfinite(posed).all():  # never hand out a NaN mesh
            raise InputError("the network produced non-finite positions for this target (check "
                             "the weights file and the meshes)", tgt.mesh.path)
        return tgt.net.to_file(posed), posed

    def result(self, src_proj: np.ndarray, src: Prepared, tgt: Prepared, pred: Prediction,
               frame: int = 0, quats=None, translations=None, warnings_=(), timings=None
               ) -> TransferResult:
        """Assemble the ``TransferResult`` of one frame of ``pred`` (optionally other transforms)."""
        q = _np(pred.quats[frame] if quats is None else quats)
        t = _np(pred.translations[frame] if translations is None else translations)
        t0 = time.perf_counter()
        file_v, net_v = self.pose(tgt, pred, q[None], t[None])
        from sfpt_warp.model import quaternion_to_matrix

        R = _np(quaternion_to_matrix(torch.as_tensor(q)))
        C = _np(pred.centres)
        R_f, C_f, t_f = _file_space(R, C, t, tgt)
        W_net = _np(pred.weights, np.float32)
        W = np.asarray(tgt.net.values_to_file(W_net), dtype=np.float32)
        tim = dict(timings or {})
        tim["map_back_s"] = tim.get("map_back_s", 0.0) + time.perf_counter() - t0
        return TransferResult(
            vertices=file_v[0], faces=tgt.mesh.faces.copy(),
            rest_vertices=tgt.mesh.to_file_frame(tgt.mesh.vertices), weights=W,
            rotations=R, quaternions=q, translations=t, centres=C, centres_file=C_f,
            rotations_file=R_f, translations_file=t_f, up=tgt.net.up, front=tgt.net.front,
            norm_centre=np.asarray(tgt.net.norm.centre, np.float64),
            norm_scale=float(tgt.net.norm.scale), network_vertices=tgt.net.vertices.copy(),
            network_faces=tgt.net.faces.copy(), network_weights=W_net, network_posed=net_v[0],
            source_posed=src_proj, source_faces=src.mesh.faces, warnings=list(warnings_),
            timings=tim, refine_info=pred.refine_info,
            cycle_error=None if pred.cycle_errors is None else float(pred.cycle_errors[frame]),
            cycle_source=None if pred.cycle_source is None else pred.cycle_source[frame],
            target_mesh=tgt.mesh)

    # -- the one call ----------------------------------------------------------------------
    def transfer(self, source_rest, source_posed, target, refine: bool = False,
                 up: str = "+y", front: str = "+z", refine_steps: int = 300,
                 check: bool = False) -> TransferResult:
        """Pose ``target`` like ``source_posed`` (a pose of ``source_rest``).

        Args:
            source_rest, target: mesh file paths, trimesh meshes, ``Mesh`` objects or
                (vertices, faces) pairs (at rest, +Y up, +Z front unless ``up`` / ``front``).
            source_posed: the source in the pose: the same kinds, or an (N_s, 3) vertex array;
                it must have the source rest's vertices in the same order.
            refine: run test-time refinement of the part transforms (``sfpt_warp.refine``).
            up, front: axes of path / trimesh / array inputs (``Mesh`` objects keep their own).
            check: also run the cycle check (``result.cycle_error``: one more encoder pass over
                the posed target, the source fit and the decoder; ~+25 % on a new target, less
                than double on a cached one) and warn when it flags the transfer.
        Returns:
            TransferResult on the target's own vertices (file order, axes, units).
        Raises:
            InputError: missing / broken files, empty meshes, NaN / Inf, mismatched source
            frames, bad arguments (message = file + problem + what to do).
        """
        src, tgt, proj, pred, timings = self.run(source_rest, [source_posed], target, refine, up, front,
                                                 refine_steps, check)
        return self.result(proj[0], src, tgt, pred, 0, warnings_=src.warnings + tgt.warnings,
                           timings=timings)

    def run(self, source_rest, frames: Sequence, target, refine: bool = False, up: str = "+y",
            front: str = "+z", refine_steps: int = 300, check: bool = False):
        """prepare → network → (refine) → (cycle check) for T source frames, timed; shared by
        :meth:`transfer` and ``sfpt_warp.motion.transfer_sequence``.

        Returns (source Prepared, target Prepared, source frames in the project frame,
        Prediction (with ``cycle_errors`` when ``check``), timings dict with prepare_s,
        network_s, refine_s and check_s).
        """
        t0 = time.perf_counter()
        src = self.prepare(source_rest, "source rest", up, front)
        tgt = self.prepare(target, "target", up, front)
        proj, net = self.source_frames(src, list(frames), up, front)
        shift = self._travel_shift(src, net)
        if shift is not None:  # the network sees the source in place (sfpt_warp.travel)
            net = [f - s.astype(f.dtype) for f, s in zip(net, shift)]
        t1 = time.perf_counter()
        batches = self._batch(src), self._batch(tgt)  # collated once for the network and the check
        pred = self.predict(src, net, tgt, batches=batches)
        t2 = time.perf_counter()
        timings = {"prepare_s": t1 - t0, "network_s": t2 - t1}
        if refine:
            pred = self.refine(pred, tgt, refine_steps)
            timings["refine_s"] = time.perf_counter() - t2
        if check:
            t3 = time.perf_counter()
            dist = self.check(src, net, tgt, pred, batches)
            errs = dist.mean(-1)
            pred = replace(pred, cycle_errors=errs,
                           cycle_source=np.asarray(src.net.values_to_file(dist[..., None]))[..., 0])
            timings["check_s"] = time.perf_counter() - t3
            _warn_cycle(errs, tgt)
        if shift is not None and self.travel == "keep":
            pred = self._travelled(pred, src, tgt, shift)
        if self.skinning == "linear":
            _warn_collapse(pred, tgt)
        return src, tgt, proj, pred, timings

    def _travel_shift(self, src: Prepared, net: Sequence[np.ndarray]) -> np.ndarray | None:
        """(T, 3) float64 horizontal travel to take off the source's network frames
        (``sfpt_warp.travel.travel_shift``), or None when ``travel`` is "off" or no frame travels."""
        if self.travel == "off":
            return None
        from sfpt_warp.travel import travel_shift

        rest = torch.as_tensor(src.net.vertices, dtype=torch.float64)[None]
        shift = travel_shift(rest, torch.as_tensor(np.stack(net), dtype=torch.float64)).numpy()
        return shift if shift.any() else None

    @staticmethod
    def _travelled(pred: Prediction, src: Prepared, tgt: Prepared, shift: np.ndarray) -> Prediction:
        """``pred`` with the source's travel ``shift`` (T, 3) put back on the target's part
        translations: turned from the source's heading to the target's, scaled by the hip heights
        (``sfpt_warp.travel.travel_scale``; the source's centres are in the frame the network saw)."""
        from sfpt_warp.travel import target_travel, travel_scale

        src_v = src.net.vertices if src.turn is None else src.turn.apply(src.net.vertices)
        as64 = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float64)[None]  # noqa: E731
        scale = travel_scale(as64(src_v), None, as64(_np(pred.src_centres)), as64(tgt.net.vertices),
                             None, as64(_np(pred.centres)))
        T = len(shift)
        qs, qt = (None if p.turn is None else as64(p.turn.Q).expand(T, -1, -1) for p in (src, tgt))
        moved = target_travel(torch.as_tensor(shift), scale.expand(T), qs, qt).to(
            dtype=pred.translations.dtype, device=pred.translations.device)
        return replace(pred, translations=pred.translations + moved[:, None, :])
