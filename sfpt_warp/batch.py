"""Collate characters and pair samples into padded tensors (docs/conventions.md: padding with counts).

A batch of B meshes with different vertex counts is padded to the largest N (and the largest edge /
face counts); rows beyond a mesh's count are zero and flagged by ``mask``. Nothing is concatenated
with offsets, except the one flattened view EdgeConv needs: the directed neighbour lists
``nbr_dst`` / ``nbr_src`` hold *global* row indices ``b * N + i`` into ``verts.reshape(B * N, 3)``,
built once per batch and shared by every mesh with the same topology (rest and posed).

All coordinates are in network space (+Y up, +Z front, height 1), as ``sfpt_warp.data`` produces them.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from sfpt_warp.data.sample import Character, PairSample
from sfpt_warp.errors import InputError
from sfpt_warp.mesh.fps import farthest_point_indices_batch
from sfpt_warp.mesh.topology import unique_edges, vertex_normals

__all__ = [
    "Groups",
    "MeshBatch",
    "PairBatch",
    "collate_meshes",
    "collate_frames",
    "stack_meshes",
    "collate_characters",
    "collate_pairs",
    "group_by_row",
    "vertex_normals_torch",
]


@dataclass
class MeshBatch:
    """B triangle meshes, padded to N vertices / E edges / F faces.

    Attributes:
        verts: (B, N, 3) float32 positions; padded rows are zero.
        normals: (B, N, 3) float32 unit area-weighted vertex normals; padded rows are zero.
        faces: (B, F, 3) int64 local vertex indices; padded rows are (0, 0, 0) (degenerate, inert).
        edges: (B, E, 2) int64 unique undirected edges (i < j), local indices; padded rows are (0, 0).
        n_verts: (B,) int32 valid vertices per mesh.
        n_faces: (B,) int32 valid faces per mesh.
        n_edges: (B,) int32 valid edges per mesh.
        mask: (B, N) bool, True on valid vertices.
        nbr_dst, nbr_src: (M,) int64 directed EdgeConv graph in global indices b * N + i: both
            directions of every valid edge plus one self-loop per valid vertex; the message for
            row m goes from vertex ``nbr_src[m]`` to vertex ``nbr_dst[m]``.
        valid_rows: (V,) int64 global indices b * N + i of the valid vertices, ascending (the rows
            per-vertex BatchNorm normalises; precomputed so the network never asks the device).
    """

    verts: torch.Tensor
    normals: torch.Tensor
    faces: torch.Tensor
    edges: torch.Tensor
    n_verts: torch.Tensor
    n_faces: torch.Tensor
    n_edges: torch.Tensor
    mask: torch.Tensor
    nbr_dst: torch.Tensor
    nbr_src: torch.Tensor
    valid_rows: torch.Tensor

    @property
    def batch_size(self) -> int:
        return self.verts.shape[0]

    @property
    def max_verts(self) -> int:
        return self.verts.shape[1]

    @property
    def device(self) -> torch.device:
        return self.verts.device

    @functools.cached_property
    def groups(self) -> "Groups":
        """The EdgeConv messages grouped by receiving vertex (:func:`group_by_row` of ``nbr_dst``
        over the B · N rows): made on first use, on the batch's device, and kept with the batch."""
        return group_by_row(self.nbr_dst, self.batch_size * self.max_verts)

    @functools.cached_property
    def pair_index(self) -> torch.Tensor:
        """(M, 2) int64 ``[2 · nbr_dst, 2 · nbr_src + 1]``: each message's two rows in EdgeConv's
        inference table (its receiver's and its sender's term, interleaved per vertex; see
        ``EdgeConv.forward``). Made on first use, on the batch's device, and kept with the batch."""
        return torch.stack([2 * self.nbr_dst, 2 * self.nbr_src + 1], dim=1)

    def features(self) -> torch.Tensor:
        """(B, N, 6) network input: position then unit normal; padded rows zero."""
        return torch.cat([self.verts, self.normals], dim=-1)

    def to(self, device) -> "MeshBatch":
        """The same batch on ``device`` (every tensor moved)."""
        return MeshBatch(**{k: getattr(self, k).to(device) for k in self.__dataclass_fields__})

    def with_verts(self, verts: torch.Tensor) -> "MeshBatch":
        """The same topology with new positions (e.g. a posed frame or a prediction).

        Normals are recomputed in torch (differentiable); padded rows of ``verts`` are zeroed.
        Args:
            verts: (B, N, 3) positions in the same vertex order.
        """
        if verts.shape != self.verts.shape:
            raise InputError(f"with_verts: expected shape {tuple(self.verts.shape)}, got {tuple(verts.shape)}")
        verts = verts * self.mask.unsqueeze(-1).to(verts.dtype)
        normals = vertex_normals_torch(verts, self.faces)
        return replace(self, verts=verts, normals=normals)


@dataclass
class PairBatch:
    """B pair samples collated: source rest + posed (shared topology), target rest (+ posed GT).

    Attributes:
        src_rest, src_posed: MeshBatch of the source at rest and in the pose to transfer (same
            topology and graph tensors; normals of each from its own positions).
        tgt_rest: MeshBatch of the target at rest.
        tgt_posed: (B, Nt, 3) target ground truth in the source's pose; zero rows for unpaired samples.
        paired: (B,) bool, True where ``tgt_posed`` is ground truth.
        src_labels, tgt_labels: (B, Ns) / (B, Nt) int64 ground-truth part labels, -1 = none
            (padding, unrigged characters, unlabelled vertices).
        src_conf, tgt_conf: (B, Ns) / (B, Nt) float32 confidence of each label in [0, 1]: the
            ground-truth max skin weight when the character carries ``label_confidence``, else 1
            where a label exists (hard labels from argmax) and 0 where none.
        names: per sample, (source name, target name).
        src_fps, tgt_fps: (B, S) int64 farthest-point samples of each rest mesh (``-1`` past a
            mesh's vertex count) for the centre-spread loss, or None (the loss samples itself).
    """

    src_rest: MeshBatch
    src_posed: MeshBatch
    tgt_rest: MeshBatch
    tgt_posed: torch.Tensor
    paired: torch.Tensor
    src_labels: torch.Tensor
    tgt_labels: torch.Tensor
    src_conf: torch.Tensor
    tgt_conf: torch.Tensor
    names: list
    src_fps: torch.Tensor | None = None
    tgt_fps: torch.Tensor | None = None

    @property
    def batch_size(self) -> int:
        return self.tgt_posed.shape[0]

    def to(self, device) -> "PairBatch":
        """The same batch on ``device``."""
        out = {}
        for k in self.__dataclass_fields__:
            v = getattr(self, k)
            out[k] = v if v is None or isinstance(v, list) else v.to(device)
        return PairBatch(**out)


# ----------------------------------------------------------------------------------------------
# Torch geometry helpers


def vertex_normals_torch(verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Area-weighted unit vertex normals, batched and differentiable.

    Args:
        verts: (B, N, 3) positions.
        faces: (B, F, 3) int64 local indices; degenerate padded faces (0, 0, 0) contribute nothing.
    Returns:
        (B, N, 3) unit normals (same dtype as verts); vertices without a non-degenerate face get 0.
    """
    B, N, _ = verts.shape
    flat = verts.reshape(B * N, 3)
    gf = (faces + (torch.arange(B, device=faces.device) * N).view(B, 1, 1)).reshape(-1, 3)
    v0, v1, v2 = flat[gf[:, 0]], flat[gf[:, 1]], flat[gf[:, 2]]
    fn = torch.linalg.cross(v1 - v0, v2 - v0)  # (B*F, 3), length = 2 * area
    n = torch.zeros_like(flat)
    for c in range(3):
        n = n.index_add(0, gf[:, c], fn)
    return F.normalize(n, dim=-1, eps=1e-20).reshape(B, N, 3)


# ----------------------------------------------------------------------------------------------
# Collation


def piece_labels(mesh: MeshBatch) -> list[np.ndarray]:
    """Per mesh: (n,) int labels of its connected pieces (components of the face graph,
    ``sfpt_warp.mesh.validate.connected_component_labels``) over its n valid vertices. Host work:
    the faces are read from the device."""
    from sfpt_warp.mesh.validate import connected_component_labels

    faces, n_faces, n_verts = (x.detach().cpu().numpy() for x in (mesh.faces, mesh.n_faces, mesh.n_verts))
    out = []
    for b in range(len(faces)):
        n = int(n_verts[b]) if len(n_verts) == len(faces) else int(n_verts[0])
        out.append(connected_component_labels(n, faces[b, : int(n_faces[b])])[1])
    return out


def largest_piece_fraction(mesh: MeshBatch, labels: list[np.ndarray] | None = None) -> np.ndarray:
    """(B,) float64: the share of each mesh's vertices in its largest connected piece (1.0 for a
    single piece), from :func:`piece_labels` (computed when not given)."""
    labels = piece_labels(mesh) if labels is None else labels
    return np.array([np.bincount(lab, minlength=1).max() / max(len(lab), 1) for lab in labels], dtype=np.float64)


def _check_finite(verts: np.ndarray, what: str) -> None:
    """InputError naming ``what`` when a coordinate is NaN or infinite."""
    if not np.all(np.isfinite(verts)):
        raise InputError(f"{what}: vertices contain NaN or infinite coordinates; fix or re-export the mesh")


def _check_mesh(verts: np.ndarray, faces: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
    verts = np.asarray(verts)
    faces = np.asarray(faces)
    if verts.ndim != 2 or verts.shape[1] != 3 or len(verts) == 0:
        raise InputError(f"{what}: vertices must have shape (N, 3) with N > 0, got {verts.shape}")
    _check_finite(verts, what)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise InputError(f"{what}: faces must have shape (F, 3), got {faces.shape}")
    if faces.size and (faces.min() < 0 or faces.max() >= len(verts)):
        raise InputError(f"{what}: face index out of range [0, {len(verts)})")
    return verts.astype(np.float32), faces.astype(np.int64)


def _pad(arrays: Sequence[np.ndarray], length: int, dtype) -> np.ndarray:
    """Stack arrays of shape (n_b, ...) into (B, length, ...) padded with zeros."""
    tail = arrays[0].shape[1:]
    out = np.zeros((len(arrays), length) + tail, dtype=dtype)
    for b, a in enumerate(arrays):
        out[b, : len(a)] = a
    return out


@dataclass(frozen=True)
class Groups:
    """Messages grouped by receiving row (CSR), for ``OPS.segment_max``: ``order`` (M,) int32
    message indices sorted by row (stable: a row's messages in their original order), ``offsets``
    (rows + 1,) int32 (row r's messages are ``order[offsets[r]:offsets[r + 1]]``)."""

    order: torch.Tensor
    offsets: torch.Tensor


def group_by_row(dst: torch.Tensor, rows: int) -> Groups:
    """:class:`Groups` of messages whose receiving rows are ``dst`` (M,) int32/int64 in [0, rows):
    a stable sort and a binary search on ``dst``'s device, no host read (on the CPU a row
    outside [0, rows) raises InputError)."""
    if dst.device.type == "cpu" and dst.numel() and (int(dst.min()) < 0 or int(dst.max()) >= rows):
        raise InputError(f"group_by_row: receiving rows outside [0, {rows})")
    rows_sorted, order = torch.sort(dst, stable=True)
    bounds = torch.arange(rows + 1, device=dst.device, dtype=dst.dtype)
    return Groups(order.to(torch.int32), torch.searchsorted(rows_sorted, bounds, out_int32=True))


def _graph(edges: Sequence[np.ndarray], n_verts: Sequence[int], N: int) -> tuple[np.ndarray, np.ndarray]:
    """Directed EdgeConv lists (both directions + self-loops) in global indices b * N + i."""
    dst, src = [], []
    for b, (e, n) in enumerate(zip(edges, n_verts)):
        loops = np.arange(n, dtype=np.int64)
        off = b * N
        dst.append(np.concatenate([e[:, 0], e[:, 1], loops]) + off)
        src.append(np.concatenate([e[:, 1], e[:, 0], loops]) + off)
    return np.concatenate(dst), np.concatenate(src)


def collate_meshes(meshes: Sequence[tuple[np.ndarray, np.ndarray]], device="cpu",
                   names: Sequence[str] | None = None) -> MeshBatch:
    """Pad a list of (verts (N_b, 3), faces (F_b, 3)) meshes into one MeshBatch.

    Edges come from ``unique_edges`` and normals from ``vertex_normals`` (numpy), per mesh.
    Args:
        meshes: list of (vertices, faces); vertices in network space.
        device: torch device of the result.
        names: optional mesh names used in error messages.
    Raises:
        InputError: empty list, bad shapes, NaN coordinates or out-of-range face indices.
    """
    if len(meshes) == 0:
        raise InputError("collate_meshes: empty list of meshes")
    vs, fs, es, ns = [], [], [], []
    for b, (v, f) in enumerate(meshes):
        what = names[b] if names is not None else f"mesh {b}"
        v, f = _check_mesh(v, f, what)
        vs.append(v)
        fs.append(f)
        es.append(unique_edges(f, len(v)))
        ns.append(vertex_normals(v, f))
    return _assemble(vs, fs, es, ns, device)


def collate_frames(rest: MeshBatch, frames: Sequence[np.ndarray], faces: np.ndarray,
                   name: str = "posed frame") -> MeshBatch:
    """B posed frames of one mesh as a MeshBatch that reuses that mesh's topology.

    Equal, tensor for tensor, to ``collate_meshes([(f, faces) for f in frames])``, but the edges
    and the EdgeConv graph are not derived again: they are ``rest``'s, repeated with the row offset
    ``b · N`` of each copy (on ``rest``'s device, no host work). Only the positions and their
    normals (``vertex_normals``, numpy, as in training) are new.
    Args:
        rest: the mesh at rest, a MeshBatch of one mesh (so unpadded), on the target device.
        frames: B arrays (N, 3) of positions in ``rest``'s vertex order.
        faces: (F, 3) the same mesh's faces (host copy of ``rest.faces[0]``), for the normals.
        name: what to call the frames in error messages.
    Raises:
        InputError: ``rest`` holds more than one mesh, no frames, a frame of another shape, NaN / Inf.
    """
    if rest.batch_size != 1:
        raise InputError(f"collate_frames: the rest batch must hold one mesh, got {rest.batch_size}")
    if len(frames) == 0:
        raise InputError(f"collate_frames: no {name}s")
    N = rest.max_verts
    pts = []
    for b, f in enumerate(frames):
        f = np.asarray(f)
        what = name if len(frames) == 1 else f"{name} {b}"
        if f.shape != (N, 3):
            raise InputError(f"{what}: expected ({N}, 3) vertices like the rest mesh, got {f.shape}")
        _check_finite(f, what)
        pts.append(f.astype(np.float32))
    faces = np.asarray(faces, dtype=np.int64)
    B, dev = len(pts), rest.device
    off = torch.arange(B, device=dev, dtype=torch.int64).unsqueeze(1) * N
    rep = lambda x: x.expand(B, *x.shape[1:]).contiguous()  # noqa: E731
    return MeshBatch(
        verts=torch.as_tensor(np.stack(pts), device=dev),
        normals=torch.as_tensor(np.stack([vertex_normals(p, faces) for p in pts]), device=dev),
        faces=rep(rest.faces), edges=rep(rest.edges), n_verts=rep(rest.n_verts),
        n_faces=rep(rest.n_faces), n_edges=rep(rest.n_edges), mask=rep(rest.mask),
        nbr_dst=(rest.nbr_dst.unsqueeze(0) + off).reshape(-1),
        nbr_src=(rest.nbr_src.unsqueeze(0) + off).reshape(-1),
        valid_rows=(rest.valid_rows.unsqueeze(0) + off).reshape(-1),
    )


def stack_meshes(batches: Sequence[MeshBatch]) -> MeshBatch:
    """One padded batch of several one-mesh batches, on their device without host work: equal,
    tensor for tensor, to ``collate_meshes`` of the meshes together (tested), from batches that
    are already collated (so a pair's rest halves can run as one network batch on the GPU).
    Args:
        batches: MeshBatches of one (unpadded) mesh each, on one device.
    """
    if len(batches) == 0 or any(b.batch_size != 1 for b in batches):
        raise InputError("stack_meshes: needs one or more batches of one mesh each")
    N = max(b.max_verts for b in batches)
    E = max(b.edges.shape[1] for b in batches)
    Fm = max(b.faces.shape[1] for b in batches)
    rows = lambda x, n: F.pad(x, (0, 0) * (x.dim() - 2) + (0, n - x.shape[1]))  # noqa: E731 - pad dim 1
    cat = lambda name: torch.cat([getattr(b, name) for b in batches])  # noqa: E731
    return MeshBatch(
        verts=torch.cat([rows(b.verts, N) for b in batches]),
        normals=torch.cat([rows(b.normals, N) for b in batches]),
        faces=torch.cat([rows(b.faces, Fm) for b in batches]),
        edges=torch.cat([rows(b.edges, E) for b in batches]),
        n_verts=cat("n_verts"), n_faces=cat("n_faces"), n_edges=cat("n_edges"),
        mask=torch.cat([rows(b.mask[..., None], N)[..., 0] for b in batches]),
        nbr_dst=torch.cat([b.nbr_dst + j * N for j, b in enumerate(batches)]),
        nbr_src=torch.cat([b.nbr_src + j * N for j, b in enumerate(batches)]),
        valid_rows=torch.cat([b.valid_rows + j * N for j, b in enumerate(batches)]),
    )


def _assemble(vs, fs, es, ns, device) -> MeshBatch:
    nv = [len(v) for v in vs]
    N, Fm, Em = max(nv), max(max(len(f) for f in fs), 1), max(max(len(e) for e in es), 1)
    dst, src = _graph(es, nv, N)
    t = lambda a, dt: torch.as_tensor(a, dtype=dt, device=device)  # noqa: E731
    mask = np.arange(N)[None, :] < np.asarray(nv)[:, None]
    return MeshBatch(
        verts=t(_pad(vs, N, np.float32), torch.float32),
        normals=t(_pad(ns, N, np.float32), torch.float32),
        faces=t(_pad([f.reshape(-1, 3) for f in fs], Fm, np.int64), torch.int64),
        edges=t(_pad([e.reshape(-1, 2) for e in es], Em, np.int64), torch.int64),
        n_verts=t(nv, torch.int32),
        n_faces=t([len(f) for f in fs], torch.int32),
        n_edges=t([len(e) for e in es], torch.int32),
        mask=t(mask, torch.bool),
        nbr_dst=t(dst, torch.int64),
        nbr_src=t(src, torch.int64),
        valid_rows=t(np.flatnonzero(mask), torch.int64),
    )


def _labels_and_conf(ch: Character, N: int) -> tuple[np.ndarray, np.ndarray]:
    """(N,) int64 labels (-1 = none) and (N,) float32 confidences of one character."""
    n = len(ch.rest)
    labels = np.full(N, -1, dtype=np.int64)
    conf = np.zeros(N, dtype=np.float32)
    if ch.labels is None:
        return labels, conf
    lab = np.asarray(ch.labels, dtype=np.int64).reshape(-1)
    if len(lab) != n:
        raise InputError(f"{ch.name}: {len(lab)} labels for {n} vertices")
    labels[:n] = lab
    c = getattr(ch, "label_confidence", None)
    if c is None:
        conf[:n] = (lab >= 0).astype(np.float32)
    else:
        c = np.asarray(c, dtype=np.float32).reshape(-1)
        if len(c) != n or not np.all(np.isfinite(c)):
            raise InputError(f"{ch.name}: label_confidence must be {n} finite numbers")
        conf[:n] = np.where(lab >= 0, c, 0.0)
    return labels, conf


def collate_characters(chars: Sequence[Character], device="cpu") -> tuple[MeshBatch, torch.Tensor, torch.Tensor]:
    """Characters at rest → (MeshBatch, labels (B, N) int64 padded with -1, confidences (B, N) float32)."""
    mb = collate_meshes([(c.rest, c.faces) for c in chars], device, names=[c.name for c in chars])
    lc = [_labels_and_conf(c, mb.max_verts) for c in chars]
    labels = torch.as_tensor(np.stack([l for l, _ in lc]), device=device)
    conf = torch.as_tensor(np.stack([c for _, c in lc]), device=device)
    return mb, labels, conf


def collate_pairs(samples: Sequence[PairSample], device="cpu", fps_samples: int = 0) -> PairBatch:
    """Collate pair samples into a PairBatch (padded, on ``device``).

    The posed source shares the source's faces, edges and EdgeConv graph; its normals are computed
    from the posed positions. Unpaired samples get zero ``tgt_posed`` rows and ``paired = False``.
    ``fps_samples`` > 0 also stores that many farthest-point samples of each rest mesh
    (``src_fps``, ``tgt_fps``; the training loop uses 4K for the centre-spread loss).
    Raises:
        InputError: empty list, a posed frame whose shape differs from its rest mesh, NaN, bad faces.
    """
    if len(samples) == 0:
        raise InputError("collate_pairs: empty list of samples")
    src_rest, src_labels, src_conf = collate_characters([s.src for s in samples], device)
    tgt_rest, tgt_labels, tgt_conf = collate_characters([s.tgt for s in samples], device)
    Ns, Nt = src_rest.max_verts, tgt_rest.max_verts
    posed, tposed = [], []
    for s in samples:
        p = np.asarray(s.src_posed)
        if p.shape != np.asarray(s.src.rest).shape:
            raise InputError(f"{s.src.name}: posed frame has shape {p.shape}, rest mesh {np.asarray(s.src.rest).shape}")
        if not np.all(np.isfinite(p)):
            raise InputError(f"{s.src.name}: posed frame contains NaN or infinite coordinates")
        posed.append(p.astype(np.float32))
        if s.tgt_posed is None:
            tposed.append(np.zeros((0, 3), np.float32))
        else:
            q = np.asarray(s.tgt_posed)
            if q.shape != np.asarray(s.tgt.rest).shape or not np.all(np.isfinite(q)):
                raise InputError(f"{s.tgt.name}: target ground truth must be finite with the rest mesh's shape "
                                 f"{np.asarray(s.tgt.rest).shape}, got {q.shape}")
            tposed.append(q.astype(np.float32))
    posed_t = torch.as_tensor(_pad(posed, Ns, np.float32), device=device)
    src_normals = torch.as_tensor(
        _pad([vertex_normals(p, np.asarray(s.src.faces)) for p, s in zip(posed, samples)], Ns, np.float32),
        device=device)
    return PairBatch(
        src_rest=src_rest,
        src_posed=replace(src_rest, verts=posed_t, normals=src_normals),
        tgt_rest=tgt_rest,
        tgt_posed=torch.as_tensor(_pad(tposed, Nt, np.float32), device=device),
        paired=torch.as_tensor([s.paired for s in samples], device=device),
        src_labels=src_labels,
        tgt_labels=tgt_labels,
        src_conf=src_conf,
        tgt_conf=tgt_conf,
        names=[(s.src.name, s.tgt.name) for s in samples],
        src_fps=_fps([s.src.rest for s in samples], fps_samples, device),
        tgt_fps=_fps([s.tgt.rest for s in samples], fps_samples, device),
    )


def _fps(rests: Sequence[np.ndarray], n_samples: int, device) -> torch.Tensor | None:
    """(B, S) int64 farthest-point samples of each rest mesh (-1 past its count), or None if S = 0."""
    if n_samples <= 0:
        return None
    return torch.as_tensor(farthest_point_indices_batch(rests, n_samples), device=device)
