"""Rigged glTF 2.0 characters: skins, joints, animation clips, linear blend skinning.

Reads ``.glb`` and ``.gltf`` (external or data-URI buffers) with numpy + json only: trimesh's
glTF loader gives the geometry but not the skins and animations needed here.

What a :class:`RiggedCharacter` holds:

- every triangle primitive of every mesh node of the default scene, merged in file order
  (nodes by ascending index, then their primitives in order); nothing is welded or dropped;
- skin weights from ``JOINTS_0/WEIGHTS_0`` (+ ``_1`` sets), stored sparse (N, M);
- rigid (unskinned) meshes parented to a joint: weight 1 on their nearest joint ancestor;
- the joint tree (names, parents), inverse bind matrices, animation clips;
- ``rest``: (N, 3) world vertices in the nodes' rest TRS (what a viewer shows with no clip);
- :meth:`RiggedCharacter.pose`: world vertices of a clip at a time, by LBS.

Axes: glTF is +Y up, +Z front, right-handed: the project's frame, nothing is converted.
Units are as authored (Quaternius armatures carry a x100 node scale); normalise downstream.
Quaternions are xyzw, as in glTF and in docs/conventions.md.

Skinning follows the glTF spec: a skinned mesh node's own transform is ignored and a vertex
``v`` (mesh space) goes to ``sum_k w_k G_{j_k} IBM_{j_k} v`` with ``G`` the joint's world matrix.
A rigid mesh under joint ``j`` is bound with the effective inverse bind ``G_j^rest^-1 G_node^rest``,
so it follows ``j`` rigidly (non-joint nodes animated between ``j`` and the mesh are ignored).
Meshes with neither a skin nor a joint ancestor keep their rest world position in every pose
(weight on no joint, label -1); :attr:`RiggedCharacter.report` says so.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sfpt_warp.errors import InputError
from sfpt_warp.mesh.gltf_file import (GltfDocument, inverse_binds, primitive_faces, read_gltf, skin_attributes,
                                      skin_bind_frames, trs_matrix)
from sfpt_warp.quaternions import matrix_to_quat, quat_mul, slerp

_TRIANGLES, _TRIANGLE_STRIP, _TRIANGLE_FAN = 4, 5, 6


# ----------------------------------------------------------------------------- animation


@dataclass
class Channel:
    """One animated property of one node.

    Attributes:
        node: glTF node index.
        path: "translation", "rotation" (xyzw), "scale" or "weights" (morph weights, unused).
        times: (T,) float64 keyframe times in seconds, increasing.
        values: (T, C) keyframe values; for CUBICSPLINE (T, 3, C): in-tangent, value, out-tangent.
        interpolation: "LINEAR", "STEP" or "CUBICSPLINE".
    """

    node: int
    path: str
    times: np.ndarray
    values: np.ndarray
    interpolation: str = "LINEAR"

    def sample(self, time: float) -> np.ndarray:
        """The property at ``time`` (seconds, clamped to the key range): (C,) float64.

        LINEAR uses slerp for rotations, STEP holds the previous key, CUBICSPLINE is the glTF
        Hermite spline (rotations renormalised)."""
        times, values = self.times, self.values
        cubic = self.interpolation == "CUBICSPLINE"
        key = (lambda i: values[i, 1]) if cubic else (lambda i: values[i])
        if len(times) == 1 or time <= times[0]:
            out = key(0)
        elif time >= times[-1]:
            out = key(len(times) - 1)
        else:
            i = int(np.searchsorted(times, time, side="right")) - 1
            dt = times[i + 1] - times[i]
            a = 0.0 if dt <= 0 else (time - times[i]) / dt
            if self.interpolation == "STEP":
                out = values[i]
            elif cubic:
                a2, a3 = a * a, a * a * a
                p0, m0 = values[i, 1], values[i, 2] * dt
                p1, m1 = values[i + 1, 1], values[i + 1, 0] * dt
                out = (2 * a3 - 3 * a2 + 1) * p0 + (a3 - 2 * a2 + a) * m0 + (-2 * a3 + 3 * a2) * p1 + (a3 - a2) * m1
            elif self.path == "rotation":
                out = slerp(values[i], values[i + 1], a)
            else:
                out = (1 - a) * values[i] + a * values[i + 1]
        out = np.asarray(out, dtype=np.float64)
        if self.path == "rotation":
            out = out / max(np.linalg.norm(out), 1e-12)
        return out


@dataclass
class Clip:
    """A named animation: channels over nodes. Times are the file's (seconds)."""

    name: str
    channels: list[Channel]

    @property
    def start(self) -> float:
        """Earliest keyframe time (s)."""
        return min((float(c.times[0]) for c in self.channels if len(c.times)), default=0.0)

    @property
    def end(self) -> float:
        """Latest keyframe time (s)."""
        return max((float(c.times[-1]) for c in self.channels if len(c.times)), default=0.0)

    @property
    def duration(self) -> float:
        return self.end - self.start


# ----------------------------------------------------------------------------- the character


@dataclass
class RiggedCharacter:
    """A skinned glTF character in its bind pose (see the module docstring for the conventions).

    Attributes:
        path: the file read.
        node_names, node_parents: (n_nodes,) names and parent node index (-1 = scene root).
        rest_trs: (translations (n_nodes, 3), rotations xyzw (n_nodes, 4), scales (n_nodes, 3)):
            the file's node TRS, which clips override channel by channel (identity for matrix
            nodes, whose ``node_local`` holds the matrix).
        node_local: (n_nodes, 4, 4) the file's local node matrices.
        bind_local: (n_nodes, 4, 4) local matrices of the bind pose (joints at their bind
            frames from the inverse bind matrices, other nodes as in the file).
        node_order: node indices parent-before-child (scene nodes only).
        joints: (J,) node index of each joint (union of all skins, first appearance order).
        joint_names: (J,) names; joint_parents: (J,) index of the nearest joint ancestor, -1 = none.
        bind_matrices: (J, 4, 4) world matrices of the joints in the bind pose.
        inverse_bind: (B, J, 4, 4) world-space inverse bind matrix per binding (one per skinned
            mesh node, plus one for rigid meshes): ``pose_i = sum_k w_ik G_j(t) inverse_bind[b_i, j] rest_i``.
        vertex_binding: (N,) binding of each vertex.
        mesh_vertices: (N, 3) float64 vertices as stored in the file (their mesh's own space).
        faces: (F, 3) int64 triangles into the merged vertices.
        joint_index: (N, M) int64 joint ids; joint_weight: (N, M) float64, rows sum to 1
            (all-zero rows = vertices bound to no joint).
        rest: (N, 3) float64 world vertices in the bind pose.
        clips: animation clips in file order.
        primitives: (name, first vertex, n vertices, "skinned" | "rigid" | "static") per primitive.
        report: human-readable notes on repairs (NaN weights, ...) and ignored features.
    """

    path: str
    node_names: list[str]
    node_parents: np.ndarray
    rest_trs: tuple[np.ndarray, np.ndarray, np.ndarray]
    node_local: np.ndarray
    bind_local: np.ndarray
    node_order: np.ndarray
    joints: np.ndarray
    joint_names: list[str]
    joint_parents: np.ndarray
    bind_matrices: np.ndarray
    inverse_bind: np.ndarray
    vertex_binding: np.ndarray
    mesh_vertices: np.ndarray
    faces: np.ndarray
    joint_index: np.ndarray
    joint_weight: np.ndarray
    rest: np.ndarray
    clips: list[Clip] = field(default_factory=list)
    primitives: list[tuple[str, int, int, str]] = field(default_factory=list)
    report: list[str] = field(default_factory=list)

    # -- sizes and lookups
    @property
    def n_verts(self) -> int:
        return len(self.rest)

    @property
    def n_joints(self) -> int:
        return len(self.joints)

    @property
    def clip_names(self) -> list[str]:
        return [c.name for c in self.clips]

    def clip(self, which: str | int | Clip) -> Clip:
        """A clip by name, index (0-based; also a string of digits that is no clip's name) or the
        Clip itself; InputError naming the file and listing its clips if absent."""
        if isinstance(which, Clip):
            return which
        names = self.clip_names
        if isinstance(which, str) and which not in names and which.strip().isdigit():
            which = int(which)
        if isinstance(which, (int, np.integer)) and 0 <= which < len(self.clips):
            return self.clips[int(which)]
        if which in names:
            return self.clips[names.index(which)]
        listing = "; ".join(f"{i}: {n!r}" for i, n in enumerate(names[:40])) + (" ..." if len(names) > 40 else "")
        if isinstance(which, (int, np.integer)):
            raise InputError(f"clip index {which} out of range: the file has {len(self.clips)} clip"
                             f"{'' if len(self.clips) == 1 else 's'} (index: name) {listing or 'none'}", self.path)
        raise InputError(f"no clip named {which!r}; the file's clips (index: name): {listing or 'none'}", self.path)

    @property
    def bound(self) -> np.ndarray:
        """(N,) bool: vertices that follow at least one joint (False for static meshes)."""
        return self.joint_weight.sum(axis=1) > 0

    # -- skinning data
    def weights(self) -> np.ndarray:
        """Dense skin weights: (N, J) float32, rows sum to 1 (0 for vertices on no joint)."""
        w = np.zeros((self.n_verts, self.n_joints), dtype=np.float64)
        rows = np.repeat(np.arange(self.n_verts), self.joint_index.shape[1])
        np.add.at(w, (rows, self.joint_index.ravel()), self.joint_weight.ravel())
        return w.astype(np.float32)

    def labels(self) -> np.ndarray:
        """Ground-truth part label per vertex: argmax joint of the skin weights (index into
        ``joint_names``), (N,) int64; -1 for vertices bound to no joint."""
        w = self.weights()
        lab = np.argmax(w, axis=1).astype(np.int64)
        lab[w.max(axis=1) <= 0] = -1
        return lab

    # -- posing
    def local_matrices(self, clip: str | int | Clip | None = None, time: float = 0.0) -> np.ndarray:
        """Local node matrices: (n_nodes, 4, 4). ``clip=None``: the bind pose. Otherwise the
        file's node TRS with the clip's channels sampled at ``time`` (s) in place of theirs
        (glTF semantics: a node a clip does not animate keeps its node TRS)."""
        if clip is None:
            return self.bind_local.copy()
        c = self.clip(clip)
        t, q, s = (a.copy() for a in self.rest_trs)
        animated = set()
        for ch in c.channels:
            if ch.path == "translation":
                t[ch.node] = ch.sample(time)
            elif ch.path == "rotation":
                q[ch.node] = ch.sample(time)
            elif ch.path == "scale":
                s[ch.node] = ch.sample(time)
            else:
                continue
            animated.add(ch.node)
        local = self.node_local.copy()
        if animated:
            idx = np.fromiter(animated, dtype=np.int64)
            local[idx] = trs_matrix(t[idx], q[idx], s[idx])
        return local

    def world_matrices(self, clip: str | int | Clip | None = None, time: float = 0.0) -> np.ndarray:
        """World matrices of every node: (n_nodes, 4, 4) float64 (``clip=None``: bind pose)."""
        local = self.local_matrices(clip, time)
        world = np.tile(np.eye(4), (len(local), 1, 1))
        for n in self.node_order:
            p = self.node_parents[n]
            world[n] = local[n] if p < 0 else world[p] @ local[n]
        return world

    def joint_world_matrices(self, clip: str | int | Clip | None = None, time: float = 0.0) -> np.ndarray:
        """World matrices ``G_j`` of the joints: (J, 4, 4) float64."""
        return self.world_matrices(clip, time)[self.joints]

    def skinning_matrices(self, clip: str | int | Clip | None = None, time: float = 0.0) -> np.ndarray:
        """``G_j(t) inverse_bind[b, j]`` per binding and joint: (B, J, 4, 4) float64, identity
        for all (b, j) in the bind pose."""
        return self.joint_world_matrices(clip, time)[None] @ self.inverse_bind

    def pose(self, clip: str | int | Clip | None = None, time: float = 0.0) -> np.ndarray:
        """World vertices of ``clip`` at ``time`` seconds by linear blend skinning: (N, 3) float64.

        ``clip=None`` gives the bind pose (== ``self.rest``). Vertices bound to no joint keep
        their rest position."""
        if clip is None:
            return self.rest.copy()
        return self.skin(self.skinning_matrices(clip, time))

    def skin(self, skinning: np.ndarray) -> np.ndarray:
        """LBS of the rest vertices: (B, J, 4, 4) skinning matrices -> (N, 3) float64."""
        a = skinning[self.vertex_binding[:, None], self.joint_index][:, :, :3, :]  # (N, M, 3, 4)
        m = np.einsum("nm,nmij->nij", self.joint_weight, a)  # (N, 3, 4)
        out = np.einsum("nij,nj->ni", m[:, :, :3], self.rest) + m[:, :, 3]
        unbound = ~self.bound
        out[unbound] = self.rest[unbound]
        return out

# ----------------------------------------------------------------------------- loading


def _node_tables(gltf: dict, path: Path):
    """Names, parents, rest TRS, rest local matrices and parent-first order of the scene's nodes."""
    nodes = gltf.get("nodes", [])
    n = len(nodes)
    parents = np.full(n, -1, dtype=np.int64)
    for i, node in enumerate(nodes):
        for c in node.get("children", []):
            if not 0 <= c < n or parents[c] >= 0 or c == i:
                raise InputError(f"node {i}: invalid child {c} (out of range or two parents)", path)
            parents[c] = i
    t = np.zeros((n, 3))
    q = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    s = np.ones((n, 3))
    local = np.tile(np.eye(4), (n, 1, 1))
    for i, node in enumerate(nodes):
        if "matrix" in node:
            local[i] = np.asarray(node["matrix"], dtype=np.float64).reshape(4, 4).T  # column-major
        else:
            t[i] = node.get("translation", [0.0, 0.0, 0.0])
            q[i] = node.get("rotation", [0.0, 0.0, 0.0, 1.0])
            s[i] = node.get("scale", [1.0, 1.0, 1.0])
            local[i] = trs_matrix(t[i], q[i], s[i])
    scenes = gltf.get("scenes", [])
    if scenes:
        roots = scenes[gltf.get("scene", 0)].get("nodes", [])
    else:
        roots = [i for i in range(n) if parents[i] < 0]
    order, stack = [], list(reversed(roots))
    seen = set()
    while stack:
        i = stack.pop()
        if i in seen:
            raise InputError(f"node {i} reached twice: the node graph is not a tree", path)
        seen.add(i)
        order.append(i)
        stack.extend(reversed(nodes[i].get("children", [])))
    names = [node.get("name", f"node_{i}") for i, node in enumerate(nodes)]
    return names, parents, (t, q, s), local, np.asarray(order, dtype=np.int64)


def _repair_weights(joint_index, joint_weight, verts, skinned, n_joints, report, path) -> np.ndarray:
    """Zero NaN/inf/negative weights and out-of-range joints, give weightless skinned vertices the
    weights of their nearest valid skinned vertex, renormalise rows to 1. Returns the weights."""
    w = joint_weight.copy()
    bad = ~np.isfinite(w) | (w < 0) | (joint_index < 0) | (joint_index >= n_joints)
    n_nan_rows = int((~np.isfinite(joint_weight)).any(axis=1)[skinned].sum())
    if bad.any():
        w[bad] = 0.0
        joint_index[bad] = 0
    total = w.sum(axis=1)
    empty = skinned & (total <= 1e-8)
    if n_nan_rows:
        report.append(f"{n_nan_rows} vertices had NaN/inf skin weights: invalid entries zeroed")
    if empty.any():
        good = np.flatnonzero(skinned & ~empty)
        if len(good) == 0:
            raise InputError("no skinned vertex has a valid weight; re-export the skin", path)
        from scipy.spatial import cKDTree

        _, nn = cKDTree(verts[good]).query(verts[empty])
        src = good[nn]
        joint_index[empty] = joint_index[src]
        w[empty] = w[src]
        total = w.sum(axis=1)
        report.append(f"{int(empty.sum())} skinned vertices had no valid weight: copied from the nearest vertex")
    off = skinned & (np.abs(total - 1.0) > 1e-3)
    if off.any():
        report.append(f"{int(off.sum())} vertices had weights not summing to 1: renormalised")
    w[skinned] /= total[skinned, None]
    return w


def _apply(m: np.ndarray, v: np.ndarray) -> np.ndarray:
    """A (4, 4) affine matrix applied to (N, 3) points."""
    return v @ m[:3, :3].T + m[:3, 3]


def _invert(m: np.ndarray, what: str, path: Path) -> np.ndarray:
    if abs(np.linalg.det(m[:3, :3])) < 1e-18:
        raise InputError(f"{what}: singular transform (zero scale?); fix the node transforms", path)
    return np.linalg.inv(m)


def _joint_tables(gltf: dict, parents: np.ndarray):
    """Joint node ids (union of skins, first appearance), node -> joint id, joint parents."""
    joints: list[int] = []
    for skin in gltf.get("skins", []):
        for j in skin["joints"]:
            if j not in joints:
                joints.append(j)
    jpos = {j: k for k, j in enumerate(joints)}
    joint_parents = np.full(len(joints), -1, dtype=np.int64)
    for k, j in enumerate(joints):
        p = parents[j]
        while p >= 0 and p not in jpos:
            p = parents[p]
        joint_parents[k] = jpos.get(p, -1)
    return joints, jpos, joint_parents


def _bind_pose(gltf, acc, path, parents, local, order, joints, jpos, report):
    """World inverse-bind tables of the skinned mesh nodes and the bind-pose world matrices.

    glTF ignores a skinned mesh node's transform: a vertex goes to ``sum_k w_k G_j IBM_j v``. The
    bind pose is placed in world by ``gltf_file.skin_bind_frames`` (the rule of
    ``sfpt_warp.mesh.io`` too): ``A = G_r IBM_r`` of the skin's main root joint r, rest vertices
    ``A v``, joint bind frames ``A IBM_j^-1``; here also each skin's world inverse binds
    ``IBM_j A^-1``. Joints in no skin follow their parent rigidly from the file's node TRS.

    Returns:
        skin_tables: {mesh node: ((J, 4, 4) world inverse binds, (4, 4) A)}; world_rest,
        world_bind: (n_nodes, 4, 4) world matrices of the file's node TRS and of the bind pose.
    """
    nodes = gltf.get("nodes", [])
    skins = gltf.get("skins", [])
    world_rest = np.tile(np.eye(4), (len(nodes), 1, 1))
    for i in order:
        world_rest[i] = local[i] if parents[i] < 0 else world_rest[parents[i]] @ local[i]
    parent = {c: int(p) for c, p in enumerate(parents) if p >= 0}
    placement, bind_of_joint, worst = skin_bind_frames(acc, order, parent, world_rest.__getitem__)
    if worst > 1e-4:
        report.append(f"skins disagree on bind frames (relative difference up to {worst:.3g}): "
                      "each mesh is skinned with its own skin; the first defines bind_matrices")
    skin_tables: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for node_i, a in placement.items():
        s_i = nodes[node_i]["skin"]
        a_inv = _invert(a, f"skin {s_i} root joint bind", path)
        table = np.tile(np.eye(4), (len(joints), 1, 1))
        for j, ibm in zip(skins[s_i]["joints"], inverse_binds(acc, s_i)):
            table[jpos[j]] = ibm @ a_inv
        skin_tables[node_i] = (table, a)
    world_bind = np.tile(np.eye(4), (len(nodes), 1, 1))
    for i in order:
        p = parents[i]
        world_bind[i] = bind_of_joint.get(i, local[i] if p < 0 else world_bind[p] @ local[i])
    return skin_tables, world_rest, world_bind


def load_rigged(path: str | Path) -> RiggedCharacter:
    """Read a rigged glTF 2.0 file (.glb or .gltf) into a :class:`RiggedCharacter`.

    Raises InputError (naming the file) for unreadable, truncated, compressed or mesh-less files.
    Files with several skins are merged: joints are the union of all skins' joints."""
    path = Path(path)
    acc = read_gltf(path)
    gltf = acc.json
    names, parents, trs, local, order = _node_tables(gltf, path)
    nodes = gltf.get("nodes", [])
    skins = gltf.get("skins", [])
    report: list[str] = []
    joints, jpos, joint_parents = _joint_tables(gltf, parents)
    n_j = len(joints)
    skin_tables, world_rest, world_bind = _bind_pose(gltf, acc, path, parents, local, order, joints, jpos, report)

    # bind-pose local matrices: joints at their bind frames, other nodes as in the file
    bind_local = local.copy()
    for i in order:
        if i in jpos:
            p = parents[i]
            bind_local[i] = world_bind[i] if p < 0 else _invert(world_bind[p], f"node {p}", path) @ world_bind[i]

    bindings = [np.tile(np.eye(4), (max(n_j, 1), 1, 1))]  # binding 0: rigid meshes (and static)
    for j_i, j in enumerate(joints):
        bindings[0][j_i] = _invert(world_bind[j], f"joint {names[j]}", path)
    binding_of_node = {}
    for node_i, (table, _) in skin_tables.items():
        binding_of_node[node_i] = len(bindings)
        bindings.append(table)

    in_scene = set(order.tolist())
    rest_l, file_l, faces_l, jidx_l, jw_l, bind_l, prims = [], [], [], [], [], [], []
    offset = n_static = 0
    for node_i, node in enumerate(nodes):
        if "mesh" not in node or node_i not in in_scene:
            continue
        mesh = gltf["meshes"][node["mesh"]]
        skinned = node.get("skin") is not None
        rigid_joint = -1
        if not skinned:
            p = node_i
            while p >= 0 and p not in jpos:
                p = parents[p]
            rigid_joint = jpos.get(p, -1)
        for p_i, prim in enumerate(mesh["primitives"]):
            where = f"mesh {node['mesh']} ({mesh.get('name', '')}) primitive {p_i}"
            mode = prim.get("mode", _TRIANGLES)
            if mode not in (_TRIANGLES, _TRIANGLE_STRIP, _TRIANGLE_FAN):
                report.append(f"{where}: mode {mode} (points/lines) skipped")
                continue
            if "POSITION" not in prim.get("attributes", {}):
                raise InputError(f"{where}: no POSITION attribute", path)
            v = acc.accessor(prim["attributes"]["POSITION"])
            n = len(v)
            if not np.isfinite(v).all():
                raise InputError(f"{where}: NaN/inf vertex positions; repair the mesh", path)
            f = primitive_faces(acc, prim, n, where) + offset
            if skinned:
                ji, jw = skin_attributes(acc, prim, n)
                if ji.shape[1] == 0:
                    ji, jw = np.zeros((n, 1), dtype=np.int64), np.zeros((n, 1))
                skin_joints = np.asarray([jpos[j] for j in skins[node["skin"]]["joints"]], dtype=np.int64)
                ok = (ji >= 0) & (ji < len(skin_joints))
                ji = np.where(ok, skin_joints[np.clip(ji, 0, len(skin_joints) - 1)], -1)
                kind, b = "skinned", binding_of_node[node_i]
                rest = _apply(skin_tables[node_i][1], v)
            elif rigid_joint >= 0:
                ji, jw = np.full((n, 1), rigid_joint, dtype=np.int64), np.ones((n, 1))
                kind, b = "rigid", 0
                rest = _apply(world_bind[node_i], v)  # = G_j^bind (G_j^file)^-1 G_node^file v
            else:
                ji, jw = np.zeros((n, 1), dtype=np.int64), np.zeros((n, 1))
                kind, b = "static", 0
                rest = _apply(world_bind[node_i], v)
                n_static += n
            rest_l.append(rest)
            file_l.append(v)
            faces_l.append(f)
            jidx_l.append(ji)
            jw_l.append(jw)
            bind_l.append(np.full(n, b, dtype=np.int64))
            prims.append((f"{node.get('name', node_i)}/{p_i}", offset, n, kind))
            offset += n
    if offset == 0:
        raise InputError("no triangle mesh in the default scene (an animation-only file?)", path)
    if n_j == 0:
        report.append("no skin and no joint: every vertex is static")
    m_max = max(a.shape[1] for a in jidx_l)
    joint_index = np.concatenate([np.pad(a, ((0, 0), (0, m_max - a.shape[1]))) for a in jidx_l])
    joint_weight = np.concatenate([np.pad(a, ((0, 0), (0, m_max - a.shape[1]))) for a in jw_l])
    rest = np.concatenate(rest_l)
    skinned = np.concatenate([np.full(n, k == "skinned") for _, _, n, k in prims])
    joint_weight = _repair_weights(joint_index, joint_weight, rest, skinned, max(n_j, 1), report, path)
    if n_static:
        report.append(f"{n_static} vertices in meshes with no skin and no joint ancestor: static, label -1")
    if any(ch["target"].get("path") == "weights" for a in gltf.get("animations", []) for ch in a["channels"]):
        report.append("morph-target animation ignored (base geometry only)")
    return RiggedCharacter(
        path=str(path),
        node_names=names,
        node_parents=parents,
        rest_trs=trs,
        node_local=local,
        bind_local=bind_local,
        node_order=order,
        joints=np.asarray(joints, dtype=np.int64),
        joint_names=[names[j] for j in joints],
        joint_parents=joint_parents,
        bind_matrices=world_bind[np.asarray(joints, dtype=np.int64)] if n_j else np.zeros((0, 4, 4)),
        inverse_bind=np.stack(bindings),
        vertex_binding=np.concatenate(bind_l),
        mesh_vertices=np.concatenate(file_l),
        faces=np.concatenate(faces_l).astype(np.int64),
        joint_index=joint_index,
        joint_weight=joint_weight,
        rest=rest,
        clips=_read_clips(gltf, acc, path),
        primitives=prims,
        report=report,
    )

def _read_clips(gltf: dict, acc: GltfDocument, path: Path) -> list[Clip]:
    """All animations as Clips (channels without a target node are skipped, as the spec allows)."""
    clips = []
    n_nodes = len(gltf.get("nodes", []))
    for a_i, anim in enumerate(gltf.get("animations", [])):
        samplers = anim.get("samplers", [])
        channels = []
        for ch in anim.get("channels", []):
            target = ch.get("target", {})
            if "node" not in target:
                continue
            if not 0 <= target["node"] < n_nodes or not 0 <= ch.get("sampler", -1) < len(samplers):
                raise InputError(f"animation {a_i}: channel with an invalid node or sampler", path)
            smp = samplers[ch["sampler"]]
            interp = smp.get("interpolation", "LINEAR")
            times = acc.accessor(smp["input"])[:, 0]
            values = acc.accessor(smp["output"])
            if interp == "CUBICSPLINE":
                values = values.reshape(len(times), 3, -1)
            elif target["path"] == "weights":
                values = values.reshape(len(times), -1)
            if len(times) == 0 or len(values) != len(times) or np.any(np.diff(times) < 0):
                raise InputError(f"animation {a_i} ({anim.get('name', '')}): keyframes missing, "
                                 "mismatched or not increasing", path)
            channels.append(Channel(target["node"], target["path"], times, values, interp))
        clips.append(Clip(anim.get("name", f"animation_{a_i}"), channels))
    return clips


# ----------------------------------------------------------------------------- retargeting


def decompose(m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(4, 4) affine ``T R S`` (no shear) -> translation (3,), xyzw rotation (4,), scale (3,)."""
    s = np.linalg.norm(m[:3, :3], axis=0)
    r = m[:3, :3] / np.where(s > 1e-12, s, 1.0)
    if np.linalg.det(r) < 0:  # a mirror: put it in the scale
        s[0], r[:, 0] = -s[0], -r[:, 0]
    return m[:3, 3].copy(), matrix_to_quat(r), s


def retarget_clip(clip: Clip, src: RiggedCharacter, dst: RiggedCharacter,
                  translation_scale: float | None = None) -> Clip:
    """Copy ``clip`` of ``src`` onto ``dst`` by joint name, relative to each one's bind pose.

    Per joint with the same name: rotation ``q_dst = q_dst_bind q_src_bind^-1 q_src(t)``,
    translation ``t_dst = t_dst_bind + k (t_src(t) - t_src_bind)`` with ``k`` = ``translation_scale``
    (default: the ratio of the two rest heights), scale ``s_dst = s_dst_bind s_src(t) / s_src_bind``.
    A joint the clip does not animate contributes its file TRS the same way; ``dst`` joints with
    no same-name ``src`` joint stay at their bind pose. For skeletons with identical bind-local
    frames ("exact" pairs) this is a plain copy. Keyframes are transformed, not resampled (left
    multiplication commutes with slerp, so LINEAR and STEP curves are exact).

    Returns:
        a Clip over ``dst``'s nodes with the same name.
    """
    clip = src.clip(clip)
    if translation_scale is None:
        hs, hd = np.ptp(src.rest[:, 1]), np.ptp(dst.rest[:, 1])
        translation_scale = float(hd / hs) if hs > 0 else 1.0
    src_joint = {src.node_names[j]: j for j in src.joints}
    by_node: dict[int, dict[str, Channel]] = {}
    for ch in clip.channels:
        if ch.path in ("translation", "rotation", "scale"):
            by_node.setdefault(ch.node, {})[ch.path] = ch
    t0 = np.array([clip.start])
    channels = []
    for dj in dst.joints:
        tb_d, qb_d, sb_d = decompose(dst.bind_local[dj])
        sj = src_joint.get(dst.node_names[dj])
        if sj is None:
            channels += [Channel(int(dj), "translation", t0, tb_d[None]), Channel(int(dj), "rotation", t0, qb_d[None]),
                         Channel(int(dj), "scale", t0, sb_d[None])]
            continue
        tb_s, qb_s, sb_s = decompose(src.bind_local[sj])
        own = by_node.get(sj, {})
        file_trs = {"translation": src.rest_trs[0][sj], "rotation": src.rest_trs[1][sj], "scale": src.rest_trs[2][sj]}
        for path in ("translation", "rotation", "scale"):
            ch = own.get(path) or Channel(int(sj), path, t0, file_trs[path][None].astype(np.float64))
            v = ch.values
            if path == "rotation":
                delta = quat_mul(qb_d, qb_s * np.array([-1.0, -1.0, -1.0, 1.0]))  # q_dst_bind q_src_bind^-1
                out = quat_mul(delta, v)
            elif path == "translation":
                out = translation_scale * (v - (tb_s if ch.interpolation != "CUBICSPLINE" else 0.0))
                if ch.interpolation == "CUBICSPLINE":  # tangents scale, values shift
                    out[:, 1] += tb_d - translation_scale * tb_s
                else:
                    out = out + tb_d
            else:
                ratio = sb_d / np.where(np.abs(sb_s) > 1e-12, sb_s, 1.0)
                out = v * ratio
            channels.append(Channel(int(dj), path, ch.times, out, ch.interpolation))
    return Clip(clip.name, channels)
