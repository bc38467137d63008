"""Topology augmentation: re-mesh a character (rest + posed frames) so training sees many topologies.

Every anny body shares one mesh (1,229 vertices, 2,454 triangles), while real characters reach the
network through quadric decimation to <= 5,000 faces (``sfpt_warp.mesh.prepare``): other vertex
counts, densities and connectivity. ``remesh_character`` gives a body such a topology: optionally
one midpoint subdivision (4x the faces), then quadric decimation to a random face count, and carries
every posed frame, the part labels and their confidences onto the new vertices:

- each new rest vertex is tied to its closest point on the *original* rest surface (triangle,
  barycentrics, offset in the triangle's frame: ``sfpt_warp.mesh.decimate.build_map_back``);
- a posed frame is that point on the posed original surface plus the offset in the moved
  triangle's frame (exact for rigid motions; the offsets are ~1e-3 of the height);
- a label / confidence is that of the triangle corner with the largest barycentric weight.

Positions stay in network space (+Y up, +Z front, height 1); the rest mesh is not re-normalised
(decimation moves the bounding box by far less than the data's own variation).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..mesh.decimate import build_map_back, decimate
from .sample import Character, PairSample

__all__ = ["RemeshConfig", "remesh_character", "remesh_sample"]


@dataclass(frozen=True)
class RemeshConfig:
    """How often and how strongly characters are re-meshed.

    Attributes:
        probability: chance that a character (source or target, independently) is re-meshed.
        subdivide: chance that a re-meshed character is subdivided once before decimation (so it
            can end *finer* than the original, like the dense characters decimated to 5k faces).
        faces_fraction: (lo, hi) target face count as a fraction of the faces decimation starts
            from, drawn uniformly.
        max_faces: never more faces than this (the network's budget).
    """

    probability: float = 0.5
    subdivide: float = 0.5
    faces_fraction: tuple[float, float] = (0.35, 0.95)
    max_faces: int = 5000


def _subdivide(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One midpoint subdivision (each triangle → 4); shared edges get one midpoint."""
    import trimesh

    v, f = trimesh.remesh.subdivide(np.asarray(verts, np.float64), np.asarray(faces, np.int64))
    return np.asarray(v, np.float64), np.asarray(f, np.int64)


def remesh_character(ch: Character, posed: list[np.ndarray], rng: np.random.Generator,
                     cfg: RemeshConfig = RemeshConfig()) -> tuple[Character, list[np.ndarray]]:
    """A re-meshed copy of ``ch`` and of its posed frames (always re-meshed; see ``remesh_sample``).

    Args:
        ch: character at rest (N vertices, F faces; ``labels`` and ``label_confidence`` optional).
        posed: frames (N, 3) in the same vertex order as ``ch.rest``.
        rng: draws the subdivision choice and the face count.
    Returns:
        (character with N' vertices, F' <= cfg.max_faces faces, name suffixed "+remesh"; frames
        (N', 3) float32). If decimation fails the original comes back unchanged.
    """
    rest = np.asarray(ch.rest, np.float64)
    faces = np.asarray(ch.faces, np.int64)
    v, f = (_subdivide(rest, faces) if rng.uniform() < cfg.subdivide else (rest, faces))
    lo, hi = cfg.faces_fraction
    target = int(min(cfg.max_faces, max(4, rng.uniform(lo, hi) * len(f))))
    lv, lf = decimate(v, f, max_faces=target)
    if len(lf) > target or len(lv) < 4:
        return ch, [np.asarray(p, np.float32) for p in posed]
    # new vertices expressed on the original surface; numpy: the same data on every machine (the
    # Warp method may break exact ties differently) and no GPU context in CPU data workers
    mb = build_map_back(lv, rest, faces, method="numpy")
    new_posed = [np.asarray(mb.apply_positions(np.asarray(p, np.float64)), np.float32) for p in posed]
    nearest = mb.corners[np.arange(len(lv)), mb.bary.argmax(1)]  # (N',) original vertex
    labels = None if ch.labels is None else np.asarray(ch.labels)[nearest]
    out = replace(ch, name=f"{ch.name}+remesh", rest=np.asarray(lv, np.float32), faces=lf, labels=labels)
    conf = getattr(ch, "label_confidence", None)
    if conf is not None:
        out.label_confidence = np.asarray(conf)[nearest]
    return out, new_posed


def remesh_sample(s: PairSample, rng: np.random.Generator, cfg: RemeshConfig = RemeshConfig()) -> PairSample:
    """Re-mesh the source (with its posed frame) and the target (with its ground truth, if any),
    each with probability ``cfg.probability``. Deterministic given ``rng``'s state."""
    src, src_posed = s.src, s.src_posed
    tgt, tgt_posed = s.tgt, s.tgt_posed
    if rng.uniform() < cfg.probability:
        src, (src_posed,) = remesh_character(src, [src_posed], rng, cfg)
    if rng.uniform() < cfg.probability:
        frames = [] if tgt_posed is None else [tgt_posed]
        tgt, frames = remesh_character(tgt, frames, rng, cfg)
        tgt_posed = frames[0] if frames else None
    if src is s.src and tgt is s.tgt:
        return s
    return PairSample(src, src_posed, tgt, tgt_posed, meta={**s.meta, "remeshed": True})
