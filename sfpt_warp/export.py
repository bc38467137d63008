"""Write a pose-transfer result as a skinned, animated glTF 2.0 binary (GLB), and read it back.

The exported rig reproduces the part-based linear blend skinning of the method,

    v'_i = Σ_k w_ik (R_k (v_i − C_k) + C_k + t_k),

with one joint per (non-empty) part, placed at the part centre ``C_k``:

* bind pose: joint k's world matrix is a pure translation to ``C_k``; its inverse bind matrix
  is ``IBM_k = T(−C_k)``;
* frame f: joint k's world matrix is ``G_k = [R_k | C_k + t_k]``, so that
  ``G_k · IBM_k = [R_k | C_k + t_k − R_k C_k]`` is exactly the part transform above;
* hierarchy: a maximum-weight spanning tree of the part-adjacency graph, rooted at the part whose
  centre is nearest the body's centre of mass; a joint's local transform is
  ``inverse(G_parent) · G_k`` (rigid: translation + rotation, no scale);
* skin: the 4 largest weights per vertex (optionally 8), renormalised (JOINTS_0 unsigned short,
  WEIGHTS_0 float) — the only approximation of the export.

Everything is written with numpy + json + struct. Axes are glTF's and the project's (+Y up,
+Z front); glTF's unit is the metre: pass ``scale`` (metres per input unit) when the inputs are
in the network's height-1 space. See docs/export.md.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from sfpt_warp.atomic import write_atomic
from sfpt_warp.errors import InputError
from sfpt_warp.mesh.gltf_file import GltfDocument, read_gltf
from sfpt_warp.mesh.topology import unique_edges, vertex_normals
from sfpt_warp.quaternions import align_quaternion_signs, slerp
from sfpt_warp.skin_influences import fit_frames, fit_skin, refit_weights, skin_errors, top_k_weights

__all__ = [
    "RigSummary",
    "GlbRig",
    "export_rigged_glb",
    "part_hierarchy",
    "top_k_weights",
    "load_rigged_glb",
    "glb_joint_world_matrices",
    "skin_glb",
]

_GLB_MAGIC = 0x46546C67  # "glTF"
_CHUNK_JSON = 0x4E4F534A
_CHUNK_BIN = 0x004E4942
_FLOAT, _USHORT, _UINT = 5126, 5123, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_DTYPES = {_FLOAT: np.float32, _USHORT: np.uint16, _UINT: np.uint32, 5121: np.uint8}


@dataclass
class RigSummary:
    """What :func:`export_rigged_glb` wrote.

    Attributes:
        joint_parts: (J,) int64, the part index k of each joint (glTF skin joint order).
        parents: (J,) int64, parent joint index of each joint, -1 for the root.
        root: index of the root joint.
        n_frames: number of animation keyframes T.
        max_dropped_weight: largest per-vertex weight mass removed by the top-4 (or 8) truncation.
        max_skin_error: the largest distance, over the vertices and frames, between the written
            skin and the meshes it stands for (``targets``, default the LBS with the full weights),
            in the asset's units (after ``scale``): over every frame with ``refit="motion"``, else
            over the ``FIT_FRAMES`` evenly spaced ones of a longer animation; the refit makes it
            small (``sfpt_warp.skin_influences``).
        motion_fitted: the joints' animation was fitted with the weights (``refit="motion"``,
            when that landed closer than the weights alone); False: it is the part transforms given.
    """

    joint_parts: np.ndarray
    parents: np.ndarray
    root: int
    n_frames: int
    max_dropped_weight: float
    max_skin_error: float = 0.0
    motion_fitted: bool = False


@dataclass
class GlbRig:
    """A skinned, animated GLB parsed back (as written by :func:`export_rigged_glb`).

    Attributes:
        vertices: (N, 3) float32 bind-pose positions (file order).
        faces: (F, 3) int64.
        joints: (N, 4 S) int64 skin-joint indices (JOINTS_0 ... JOINTS_{S-1}, concatenated).
        weights: (N, 4 S) float32 (WEIGHTS_0 ...).
        inverse_bind: (J, 4, 4) float64 inverse bind matrices (row-major, column vectors).
        joint_nodes: (J,) node index of each skin joint.
        node_parent: (M,) parent node of each node, -1 for scene roots.
        node_translation: (M, 3) rest (node default) translations.
        node_rotation: (M, 4) rest rotations, xyzw.
        tracks: {(node, "translation"|"rotation"): (times (T,), values (T, 3|4))}.
        json: the glTF JSON document.
    """

    vertices: np.ndarray
    faces: np.ndarray
    joints: np.ndarray
    weights: np.ndarray
    inverse_bind: np.ndarray
    joint_nodes: np.ndarray
    node_parent: np.ndarray
    node_translation: np.ndarray
    node_rotation: np.ndarray
    tracks: dict
    json: dict


# ----------------------------------------------------------------------------- input checks


def _np(x, dtype=np.float64) -> np.ndarray:
    """A numpy copy of an array-like or a torch tensor (any device)."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=dtype)


def _check_finite(name: str, a: np.ndarray, path) -> None:
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name} contains NaN or infinite values; fix the inputs", path)


def _as_rotations(rotations, t_frames: int, k: int, path) -> np.ndarray:
    """(T, K, 3, 3) proper rotation matrices from (T, K, 3, 3) matrices or (T, K, 4) xyzw quats."""
    r = _np(rotations)
    if (r.ndim == 2 and r.shape[-1] == 4) or (r.ndim == 3 and r.shape[-2:] == (3, 3)):
        r = r[None]  # a single frame without its T axis
    _check_finite("rotations", r, path)
    if r.ndim == 3 and r.shape[1:] == (k, 4):
        norm = np.linalg.norm(r, axis=-1)
        if np.any(norm < 1e-8):
            raise InputError("rotations contain zero quaternions (expected unit xyzw)", path)
        mats = Rotation.from_quat(r.reshape(-1, 4)).as_matrix()
    elif r.ndim == 4 and r.shape[1:] == (k, 3, 3):
        m = r.reshape(-1, 3, 3)
        ortho = np.abs(np.einsum("nji,njk->nik", m, m) - np.eye(3)).max() if len(m) else 0.0
        if ortho > 1e-3 or (len(m) and np.linalg.det(m).min() <= 0):
            raise InputError(
                f"rotations are not proper rotation matrices (max |RᵀR − I| = {ortho:.2e}, or det ≤ 0)", path
            )
        mats = Rotation.from_matrix(m).as_matrix()  # re-orthonormalised
    else:
        raise InputError(
            f"rotations must have shape (T, {k}, 3, 3) or (T, {k}, 4) xyzw, got {tuple(r.shape)}", path
        )
    mats = mats.reshape(-1, k, 3, 3)
    if len(mats) != t_frames:
        raise InputError(f"rotations have {len(mats)} frames but translations have {t_frames}", path)
    return mats


# ----------------------------------------------------------------------------- rig building


def _adjacency(weights: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(K, K) symmetric part-adjacency strength, zero diagonal.

    A = WᵀW (parts sharing vertices) + Σ_edges (w_a w_bᵀ + w_b w_aᵀ) (parts meeting across mesh
    edges), with W the (N, K) row-normalised weights.
    """
    # einsum (single-threaded C loop) rather than BLAS: tiny K × K products, predictable timing
    # on a busy machine; no subnormals (they slow every float op down)
    weights = np.where(weights > 1e-12, weights, 0.0)
    a = np.einsum("ni,nj->ij", weights, weights)
    e = unique_edges(faces, len(weights)) if len(faces) else np.zeros((0, 2), np.int64)
    if len(e):
        s = np.einsum("ni,nj->ij", weights[e[:, 0]], weights[e[:, 1]])
        a = a + s + s.T
    np.fill_diagonal(a, 0.0)
    return a


def _centre_of_mass(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(3,) area-weighted surface centroid (the vertex mean when there are no faces)."""
    if len(faces):
        tri = vertices[faces]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        if area.sum() > 0:
            return (tri.mean(axis=1) * area[:, None]).sum(axis=0) / area.sum()
    return vertices.mean(axis=0)


def part_hierarchy(adjacency: np.ndarray, centres: np.ndarray, root: int) -> np.ndarray:
    """Maximum-weight spanning tree of a part graph (Prim), as a parent array.

    Args:
        adjacency: (J, J) symmetric non-negative strengths.
        centres: (J, 3) joint positions; joints with no positive link to the tree are attached
            to the nearest joint already in it (by centre distance).
        root: index of the root joint.
    Returns:
        (J,) int64 parent index per joint, -1 at the root.
    """
    j = len(adjacency)
    parent = np.full(j, -1, dtype=np.int64)
    in_tree = np.zeros(j, dtype=bool)
    in_tree[root] = True
    dist = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    scale = max(float(adjacency.max(initial=0.0)), 1e-300)
    for _ in range(j - 1):
        inside, outside = np.flatnonzero(in_tree), np.flatnonzero(~in_tree)
        strength = adjacency[np.ix_(inside, outside)]
        if strength.max() > 1e-12 * scale:
            a, b = np.unravel_index(np.argmax(strength), strength.shape)
        else:
            a, b = np.unravel_index(np.argmin(dist[np.ix_(inside, outside)]), strength.shape)
        parent[outside[b]] = inside[a]
        in_tree[outside[b]] = True
    return parent


def _local_transforms(world_r: np.ndarray, world_t: np.ndarray, parents: np.ndarray):
    """Local joint transforms inverse(G_parent) · G_k.

    Args:
        world_r: (T, J, 3, 3) world rotations; world_t: (T, J, 3) world translations.
        parents: (J,) parent indices, -1 = root (its local transform is its world transform).
    Returns:
        local_r (T, J, 3, 3), local_t (T, J, 3).
    """
    p = np.where(parents < 0, 0, parents)
    rp, tp = world_r[:, p], world_t[:, p]
    local_r = np.einsum("tjik,tjkl->tjil", np.swapaxes(rp, -1, -2), world_r)
    local_t = np.einsum("tjki,tjk->tji", rp, world_t - tp)
    is_root = parents < 0
    local_r[:, is_root], local_t[:, is_root] = world_r[:, is_root], world_t[:, is_root]
    return local_r, local_t


def _continuous_quats(rot: np.ndarray) -> np.ndarray:
    """(T, J, 4) unit xyzw quaternions from (T, J, 3, 3), signs flipped so consecutive frames
    have a non-negative dot product (the short way for LINEAR / slerp interpolation)."""
    t, j = rot.shape[:2]
    q = align_quaternion_signs(Rotation.from_matrix(rot.reshape(-1, 3, 3)).as_quat().reshape(t, j, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


# ----------------------------------------------------------------------------- GLB writing


class _Bin:
    """Collects buffer views and accessors of one glTF binary buffer."""

    def __init__(self):
        self.chunks: list[bytes] = []
        self.offset = 0
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def add(self, data: np.ndarray, ctype: int, atype: str, target: int | None = None, bounds=False) -> int:
        """Append an (count, n) array as one accessor (in its own 4-byte-aligned view)."""
        arr = np.ascontiguousarray(data, dtype=_DTYPES[ctype])
        raw = arr.tobytes()
        view = {"buffer": 0, "byteOffset": self.offset, "byteLength": len(raw)}
        if target is not None:
            view["target"] = target
        self.views.append(view)
        pad = (-len(raw)) % 4
        self.chunks.append(raw + b"\x00" * pad)
        self.offset += len(raw) + pad
        count = arr.shape[0]
        acc = {"bufferView": len(self.views) - 1, "componentType": ctype, "count": int(count), "type": atype}
        if bounds:
            flat = arr.reshape(count, -1)
            acc["min"] = [float(x) for x in flat.min(axis=0)]
            acc["max"] = [float(x) for x in flat.max(axis=0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def add_bytes(self, raw: bytes) -> int:
        """Append raw bytes (an image) as one 4-byte-aligned buffer view; its index."""
        self.views.append({"buffer": 0, "byteOffset": self.offset, "byteLength": len(raw)})
        pad = (-len(raw)) % 4
        self.chunks.append(bytes(raw) + b"\x00" * pad)
        self.offset += len(raw) + pad
        return len(self.views) - 1

    def data(self) -> bytes:
        return b"".join(self.chunks)


def _glb_bytes(doc: dict, binary: bytes) -> bytes:
    """GLB container: 12-byte header, JSON chunk (space-padded), BIN chunk (zero-padded)."""
    js = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    js += b" " * ((-len(js)) % 4)
    binary += b"\x00" * ((-len(binary)) % 4)
    total = 12 + 8 + len(js) + 8 + len(binary)
    out = struct.pack("<III", _GLB_MAGIC, 2, total)
    out += struct.pack("<II", len(js), _CHUNK_JSON) + js
    out += struct.pack("<II", len(binary), _CHUNK_BIN) + binary
    return out


def export_rigged_glb(
    path,
    rest_vertices,
    faces,
    weights,
    centres,
    rotations,
    translations,
    *,
    fps: float = 30.0,
    names: list[str] | None = None,
    scale: float = 1.0,
    normals: bool = True,
    colors=None,
    material: bool = True,
    keep_empty: bool = False,
    min_weight: float = 0.0,
    influences: int = 4,
    node_pose: str = "rest",
    look=None,
    refit: bool | str = True,
    targets=None,
) -> RigSummary:
    """Write a target mesh with its part weights and per-frame part transforms as a skinned,
    animated GLB.

    Args:
        path: output ``.glb`` file (written atomically).
        rest_vertices: (N, 3) target rest positions, +Y up, +Z front. Written as they are, in
            order (no welding), so row i of the file is vertex i of the input.
        faces: (F, 3) vertex indices, counter-clockwise = outward.
        weights: (N, K) skinning weights (rows are normalised here; negative entries rejected).
        centres: (K, 3) part centres C_k (the bind position of joint k).
        rotations: (T, K, 3, 3) rotation matrices or (T, K, 4) unit quaternions xyzw
            (a single frame may drop the T axis).
        translations: (T, K, 3) part translations t_k (or (K, 3) for one frame).
        fps: keyframe rate; frame f is at time f / fps seconds.
        names: K joint names (default ``part_00`` ...).
        scale: metres per input unit (multiplies vertices, centres and translations).
        normals: write rest-pose vertex normals (area-weighted; with ``look``, the file's own
            where it has them).
        colors: optional (N, 3|4) vertex colours in [0, 1] (COLOR_0), e.g. part colours.
        material: write a simple matte PBR material.
        keep_empty: keep a joint for every part; by default parts that influence no vertex after
            the top-4 truncation are left out (``RigSummary.joint_parts`` maps joints to parts).
        min_weight: per-vertex weights below this are dropped before the top-4 selection.
        influences: joints per vertex, 4 (JOINTS_0/WEIGHTS_0: what every engine supports) or 8
            (adds JOINTS_1/WEIGHTS_1: closer to the full weights, not read by all engines).
        node_pose: the nodes' default transforms: ``"rest"`` (the bind pose: a viewer that does
            not play animations shows the rest mesh) or ``"first"`` (frame 0). Either way every
            frame, even a single one, is in the animation.
        look: optional ``sfpt_warp.mesh.gltf_look.GltfLook`` of the target's glTF file (its rows
            = these vertices): the asset then keeps the target's look — one primitive per piece
            of the file with its own material, the file's materials, textures, samplers and
            images (embedded), its ``TEXCOORD_n``, ``COLOR_0`` (``colors``, if given, wins) and
            ``NORMAL`` (rows it lacks: computed);
            ``material`` is then ignored. All primitives share the vertex attributes.
        refit: how the skin is made to land on the meshes it stands for (``targets``), in
            ``sfpt_warp.skin_influences``: ``"motion"`` (or True, the default): each vertex's
            influences chosen and fitted (least squares over the frames, at most ``FIT_FRAMES``
            evenly spaced ones and a long clip's worst; sum 1, ≥ 0) together with the joints'
            rigid motion in every frame
            (``fit_skin``: the animation's joint transforms then differ from the given part
            transforms, by 9–16° at the 99th percentile on a bundled body's large parts);
            ``"weights"``: the influences alone, the joints moving exactly as the given
            transforms (``refit_weights``); ``"off"`` (or False): renormalised truncation.
        targets: optional (T, N, 3) posed meshes the skin should reproduce (same units and axes
            as ``rest_vertices``), e.g. a transfer's result mapped back from the network's mesh;
            default: the LBS of ``rest_vertices`` with the full ``weights``.
    Returns:
        a :class:`RigSummary` (joint → part map, parents, root, frames, truncation).
    Raises:
        InputError: on inconsistent shapes, NaNs, bad indices, negative or all-zero weight rows.
    """
    path = Path(path)
    v = _np(rest_vertices)
    f = _np(faces, np.int64) if len(faces) else np.zeros((0, 3), np.int64)
    w = _np(weights)
    c = _np(centres)
    t = _np(translations)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise InputError(f"rest_vertices must have shape (N, 3) with N > 0, got {tuple(v.shape)}", path)
    n = len(v)
    if f.ndim != 2 or f.shape[1] != 3:
        raise InputError(f"faces must have shape (F, 3), got {tuple(f.shape)}", path)
    if len(f) and (f.min() < 0 or f.max() >= n):
        raise InputError(f"face indices must lie in [0, {n}), got [{f.min()}, {f.max()}]", path)
    if w.ndim != 2 or w.shape[0] != n:
        raise InputError(f"weights must have shape ({n}, K), got {tuple(w.shape)}", path)
    k = w.shape[1]
    if k > 65535:
        raise InputError(f"at most 65535 parts fit JOINTS_0 (unsigned short), got {k}", path)
    if c.shape != (k, 3):
        raise InputError(f"centres must have shape ({k}, 3), got {tuple(c.shape)}", path)
    if t.ndim == 2:
        t = t[None]
    if t.ndim != 3 or t.shape[1:] != (k, 3) or len(t) == 0:
        raise InputError(f"translations must have shape (T, {k}, 3), got {tuple(t.shape)}", path)
    for name, arr in (("rest_vertices", v), ("weights", w), ("centres", c), ("translations", t)):
        _check_finite(name, arr, path)
    if w.min() < -1e-6:
        raise InputError(f"weights must be non-negative (min {w.min():.3g})", path)
    w = np.clip(w, 0.0, None)
    row = w.sum(axis=1)
    if row.min() <= 1e-12:
        raise InputError(f"vertex {int(np.argmin(row))} has all-zero weights; every vertex needs a part", path)
    w = w / row[:, None]
    r = _as_rotations(rotations, len(t), k, path)
    if names is not None and len(names) != k:
        raise InputError(f"names must have {k} entries, got {len(names)}", path)
    if not fps > 0:
        raise InputError(f"fps must be positive, got {fps}", path)
    if not (np.isfinite(scale) and scale > 0):
        raise InputError(f"scale must be a positive number (metres per input unit), got {scale}", path)
    if node_pose not in ("rest", "first"):
        raise InputError(f"node_pose must be 'rest' or 'first', got {node_pose!r}", path)
    if isinstance(refit, bool):
        refit = "motion" if refit else "off"
    if refit not in ("motion", "weights", "off"):
        raise InputError(f"refit must be 'motion', 'weights' or 'off' (or True / False), got {refit!r}", path)
    if targets is not None:
        targets = _np(targets)
        if targets.ndim == 2:
            targets = targets[None]
        if targets.shape != (len(t), n, 3):
            raise InputError(f"targets must have shape ({len(t)}, {n}, 3), got {tuple(targets.shape)}", path)
        _check_finite("targets", targets, path)
        targets = targets * scale
    v, c, t = v * scale, c * scale, t * scale

    # skin: top-4 (or 8) part influences, then the parts that become joints
    if influences not in (4, 8):
        raise InputError(f"influences must be 4 or 8, got {influences}", path)
    idx, w_top, dropped = top_k_weights(w, influences, min_weight)
    motion_fitted = False
    if refit == "motion":
        fit = fit_skin(v, w, c, r, t, idx, w_top, targets=targets)
        idx, w_top, skin_err, r, t, motion_fitted = fit.parts, fit.weights, fit.errors, fit.rotations, \
            fit.translations, fit.motion_fitted
    else:
        ff = fit_frames(len(t))
        tg = None if targets is None else targets[ff]
        if refit == "weights":
            idx, w_top, skin_err = refit_weights(v, w, c, r[ff], t[ff], idx, w_top, targets=tg)
        else:
            (skin_err,) = skin_errors(v, w, c, r[ff], t[ff], (idx, w_top), targets=tg)
    if idx.shape[1] < influences:  # fewer parts than influences: pad with zero-weight slots
        pad = influences - idx.shape[1]
        idx = np.concatenate([idx, np.repeat(idx[:, :1], pad, axis=1)], axis=1)
        w_top = np.concatenate([w_top, np.zeros((n, pad))], axis=1)
    used = np.zeros(k, dtype=bool)
    used[idx[w_top > 0]] = True
    joint_parts = np.arange(k) if keep_empty else np.flatnonzero(used)
    part_to_joint = np.full(k, -1, dtype=np.int64)
    part_to_joint[joint_parts] = np.arange(len(joint_parts))
    j_top = np.where(w_top > 0, part_to_joint[idx], 0)

    # hierarchy: maximum spanning tree of part adjacency, rooted near the centre of mass
    adj = _adjacency(w, f)[np.ix_(joint_parts, joint_parts)]
    jc = c[joint_parts]
    root = int(np.argmin(np.linalg.norm(jc - _centre_of_mass(v, f), axis=1)))
    parents = part_hierarchy(adj, jc, root)

    # animation: world G_k = [R_k | C_k + t_k] → local inverse(G_parent) · G_k
    wr, wt = r[:, joint_parts], jc[None] + t[:, joint_parts]
    lr, lt = _local_transforms(wr, wt, parents)
    lq = _continuous_quats(lr)
    is_root = (parents < 0)[:, None]
    bind_t = jc - np.where(is_root, 0.0, jc[np.where(parents < 0, 0, parents)])  # rest locals

    b = _Bin()
    attrs = {"POSITION": b.add(v, _FLOAT, "VEC3", _ARRAY_BUFFER, bounds=True)}
    if normals:
        nrm = vertex_normals(v, f).astype(np.float64)
        nrm[np.linalg.norm(nrm, axis=1) < 0.5] = (0.0, 1.0, 0.0)  # isolated vertices: any unit
        if look is not None and look.normals is not None:  # the file's own where it has them
            known = np.isfinite(look.normals).all(axis=1)
            nrm[known] = look.normals[known]
        attrs["NORMAL"] = b.add(nrm, _FLOAT, "VEC3", _ARRAY_BUFFER)
    if look is not None:
        for s_, uv in sorted(look.uvs.items()):
            if uv.shape != (n, 2):
                raise InputError(f"look: TEXCOORD_{s_} must have shape ({n}, 2), got {tuple(uv.shape)}", path)
            attrs[f"TEXCOORD_{s_}"] = b.add(uv, _FLOAT, "VEC2", _ARRAY_BUFFER)
        if colors is None and look.colors is not None:
            colors = look.colors
    if colors is not None:
        col = _np(colors)
        if col.ndim != 2 or col.shape[0] != n or col.shape[1] not in (3, 4):
            raise InputError(f"colors must have shape ({n}, 3) or ({n}, 4), got {tuple(col.shape)}", path)
        _check_finite("colors", col, path)
        attrs["COLOR_0"] = b.add(np.clip(col, 0, 1), _FLOAT, f"VEC{col.shape[1]}", _ARRAY_BUFFER)
    w32 = _normalised_float32(w_top)
    for s in range(influences // 4):  # JOINTS_0/WEIGHTS_0 (and JOINTS_1/WEIGHTS_1 for 8)
        attrs[f"JOINTS_{s}"] = b.add(j_top[:, 4 * s:4 * s + 4], _USHORT, "VEC4", _ARRAY_BUFFER)
        attrs[f"WEIGHTS_{s}"] = b.add(w32[:, 4 * s:4 * s + 4], _FLOAT, "VEC4", _ARRAY_BUFFER)
    if look is not None:
        if sum(c_ for _, c_, _ in look.primitives) != len(f):
            raise InputError(f"look: its primitives own {sum(c_ for _, c_, _ in look.primitives)} faces, "
                             f"the mesh has {len(f)}", path)
        prims = []
        for start, count, mat in look.primitives:  # one primitive per piece of the file
            if count == 0:
                continue
            pr = {"attributes": attrs, "mode": 4,
                  "indices": b.add(f[start:start + count].reshape(-1), _UINT, "SCALAR", _ELEMENT_ARRAY_BUFFER)}
            if mat is not None:
                pr["material"] = int(mat)
            prims.append(pr)
        if not prims:
            prims = [{"attributes": attrs, "mode": 0}]  # points
    else:
        prim = {"attributes": attrs, "mode": 4}
        if len(f):
            prim["indices"] = b.add(f.reshape(-1), _UINT, "SCALAR", _ELEMENT_ARRAY_BUFFER)
        else:
            prim["mode"] = 0  # points
        if material:
            prim["material"] = 0
        prims = [prim]

    ibm = np.tile(np.eye(4), (len(joint_parts), 1, 1))
    ibm[:, :3, 3] = -jc
    ibm_acc = b.add(np.transpose(ibm, (0, 2, 1)).reshape(-1, 16), _FLOAT, "MAT4")  # column-major

    names = names if names is not None else [f"part_{i:02d}" for i in range(k)]
    first = node_pose == "first"
    nodes = [{"name": "mesh", "mesh": 0, "skin": 0}]
    for jj, part in enumerate(joint_parts):
        node = {
            "name": str(names[part]),
            "translation": [float(x) for x in (lt[0, jj] if first else bind_t[jj])],
            "rotation": [float(x) for x in (lq[0, jj] if first else (0.0, 0.0, 0.0, 1.0))],
            "extras": {"sfpt_part": int(part)},
        }
        children = [int(1 + cj) for cj in np.flatnonzero(parents == jj)]
        if children:
            node["children"] = children
        nodes.append(node)

    times = np.arange(len(t), dtype=np.float64) / fps
    time_acc = b.add(times, _FLOAT, "SCALAR", bounds=True)
    samplers, channels = [], []
    for jj in range(len(joint_parts)):
        for prop, values, atype in (("translation", lt[:, jj], "VEC3"), ("rotation", lq[:, jj], "VEC4")):
            out_acc = b.add(values, _FLOAT, atype)
            samplers.append({"input": time_acc, "output": out_acc, "interpolation": "LINEAR"})
            channels.append({"sampler": len(samplers) - 1, "target": {"node": 1 + jj, "path": prop}})

    images = [{"bufferView": b.add_bytes(data), "mimeType": mime, **({"name": name} if name else {})}
              for data, mime, name in (look.images if look is not None else [])]  # before the buffer's length
    doc = {
        "asset": {
            "version": "2.0",
            "generator": "sfpt-warp export",
            "extras": {"axes": "+Y up, +Z front, +X left of the character", "metres_per_input_unit": scale},
        },
        "scene": 0,
        "scenes": [{"nodes": [0, 1 + root]}],
        "nodes": nodes,
        "meshes": [{"name": "target", "primitives": prims}],
        "skins": [{"inverseBindMatrices": ibm_acc, "joints": [1 + jj for jj in range(len(joint_parts))],
                   "skeleton": 1 + root}],
        "animations": [{"name": "transfer", "samplers": samplers, "channels": channels}],
        "accessors": b.accessors,
        "bufferViews": b.views,
        "buffers": [{"byteLength": b.offset}],
    }
    if look is not None:
        for key in ("materials", "textures", "samplers"):
            if getattr(look, key):
                doc[key] = getattr(look, key)
        if images:
            doc["images"] = images
        if look.extensions_used:
            doc["extensionsUsed"] = list(look.extensions_used)
        if look.extensions_required:
            doc["extensionsRequired"] = list(look.extensions_required)
    elif material:
        doc["materials"] = [{"name": "matte", "pbrMetallicRoughness": {
            "baseColorFactor": [0.8, 0.8, 0.8, 1.0], "metallicFactor": 0.0, "roughnessFactor": 0.9}}]
    write_atomic(path, _glb_bytes(doc, b.data()))
    return RigSummary(joint_parts.astype(np.int64), parents, root, len(t), float(dropped.max()),
                      float(skin_err.max()), bool(motion_fitted))


def _normalised_float32(w: np.ndarray) -> np.ndarray:
    """(N, M) float32 rows summing to 1 as closely as float32 allows (the largest entry absorbs
    the rounding residue)."""
    w32 = w.astype(np.float32)
    w32[:, 0] = np.float32(1.0) - w32[:, 1:].sum(axis=1, dtype=np.float32)
    return w32


# ----------------------------------------------------------------------------- GLB reading


def load_rigged_glb(path) -> GlbRig:
    """Parse a single-mesh, single-skin GLB (as written by :func:`export_rigged_glb`): a path, or
    the file already read (``read_gltf``'s ``GltfDocument``).

    Returns:
        a :class:`GlbRig` with the mesh's geometry and skin (the faces of all its primitives, in
        order: they share one set of vertex attributes, as the exporter writes them), the node
        hierarchy with rest TRS, and the first animation's tracks.
    """
    gltf = path if isinstance(path, GltfDocument) else read_gltf(Path(path))
    path, doc = gltf.path, gltf.json
    try:
        prims = doc["meshes"][0]["primitives"]
        prim = prims[0]
        attrs = prim["attributes"]
        if any(p["attributes"]["POSITION"] != attrs["POSITION"] for p in prims):
            raise ValueError("primitives with their own vertices")
        verts = gltf.accessor(attrs["POSITION"]).astype(np.float32)
        blocks = [gltf.accessor(p["indices"]).reshape(-1, 3) for p in prims if "indices" in p]
        faces = np.concatenate(blocks) if blocks else np.zeros((0, 3), np.int64)
        sets = [s for s in range(8) if f"JOINTS_{s}" in attrs and f"WEIGHTS_{s}" in attrs]
        joints = np.concatenate([gltf.accessor(attrs[f"JOINTS_{s}"]) for s in sets], 1)
        weights = np.concatenate([gltf.accessor(attrs[f"WEIGHTS_{s}"]) for s in sets], 1).astype(np.float32)
        skin = doc["skins"][0]
        ibm = np.transpose(gltf.accessor(skin["inverseBindMatrices"]).reshape(-1, 4, 4), (0, 2, 1))  # column-major → row-major
        nodes = doc["nodes"]
        parent = np.full(len(nodes), -1, dtype=np.int64)
        for i, node in enumerate(nodes):
            for ch in node.get("children", []):
                parent[ch] = i
        trans = np.array([node.get("translation", [0.0, 0.0, 0.0]) for node in nodes], dtype=np.float64)
        rot = np.array([node.get("rotation", [0.0, 0.0, 0.0, 1.0]) for node in nodes], dtype=np.float64)
        tracks = {}
        for anim in doc.get("animations", [])[:1]:
            for ch in anim["channels"]:
                s = anim["samplers"][ch["sampler"]]
                key = (ch["target"]["node"], ch["target"]["path"])
                tracks[key] = (gltf.accessor(s["input"])[:, 0], gltf.accessor(s["output"]))
    except (KeyError, IndexError, TypeError, ValueError) as e:
        raise InputError(f"not a skinned single-mesh glTF this reader understands ({e!r})", path) from e
    return GlbRig(verts, faces, joints, weights, ibm, np.asarray(skin["joints"], np.int64), parent,
                  trans, rot, tracks, doc)


def _sample(times: np.ndarray, values: np.ndarray, t: float, is_rotation: bool) -> np.ndarray:
    """LINEAR sampler at time t (clamped): lerp for vectors, slerp for xyzw quaternions."""
    if t <= times[0] or len(times) == 1:
        return values[0]
    if t >= times[-1]:
        return values[-1]
    i = int(np.searchsorted(times, t, side="right") - 1)
    a = (t - times[i]) / (times[i + 1] - times[i])
    v0, v1 = values[i], values[i + 1]
    return slerp(v0, v1, a) if is_rotation else (1 - a) * v0 + a * v1


def glb_joint_world_matrices(rig: GlbRig, time: float | None) -> np.ndarray:
    """(J, 4, 4) world matrices of the skin joints, from the node hierarchy, at an animation time.

    Args:
        rig: a parsed GLB.
        time: seconds, or None for the nodes' default (non-animated) transforms.
    """
    m = len(rig.node_parent)
    local = np.tile(np.eye(4), (m, 1, 1))
    for i in range(m):
        tr, q = rig.node_translation[i], rig.node_rotation[i]
        if time is not None:
            if (i, "translation") in rig.tracks:
                tr = _sample(*rig.tracks[(i, "translation")], time, False)
            if (i, "rotation") in rig.tracks:
                q = _sample(*rig.tracks[(i, "rotation")], time, True)
        local[i, :3, :3] = Rotation.from_quat(q).as_matrix()
        local[i, :3, 3] = tr
    world = np.full((m, 4, 4), np.nan)

    def resolve(i: int) -> np.ndarray:
        if np.isnan(world[i, 0, 0]):
            p = rig.node_parent[i]
            world[i] = local[i] if p < 0 else resolve(p) @ local[i]
        return world[i]

    return np.stack([resolve(int(jn)) for jn in rig.joint_nodes])


def skin_glb(rig: GlbRig, times=None) -> np.ndarray:
    """Skinned vertex positions, glTF style: v' = Σ_j w_j (G_j · IBM_j) v with the file's top-4 (or 8).

    Args:
        rig: a parsed GLB.
        times: (T,) seconds; default the keyframe times of the animation (or the rest nodes).
    Returns:
        (T, N, 3) float64 positions.
    """
    if times is None:
        times = next(iter(rig.tracks.values()))[0] if rig.tracks else [None]
    v = np.concatenate([rig.vertices.astype(np.float64), np.ones((len(rig.vertices), 1))], axis=1)
    out = []
    for time in times:
        mats = glb_joint_world_matrices(rig, time) @ rig.inverse_bind  # (J, 4, 4)
        per = np.einsum("nkab,nb->nka", mats[rig.joints], v)[..., :3]  # (N, 4, 3)
        out.append(np.einsum("nk,nka->na", rig.weights.astype(np.float64), per))
    return np.stack(out)
