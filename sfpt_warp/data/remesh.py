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

Re-meshing costs ~60 ms a character (the exact closest-point search dominates), which made the
data workers the bottleneck of GPU training. Bodies that share one topology (every anny body) can
instead use **templates** (``RemeshConfig.templates`` > 0): a fixed bank of re-meshings computed
once on a reference body, each a list of (original triangle, barycentrics) per new vertex, applied
to any body of that topology by interpolation (microseconds). The new vertices then lie exactly on
each body's own rest and posed surfaces (no offsets).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..mesh.decimate import build_map_back, decimate
from .sample import Character, PairSample

__all__ = ["RemeshConfig", "RemeshTemplate", "build_templates", "apply_template", "remesh_character",
           "remesh_sample"]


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
    templates: int = 0  # > 0: this many precomputed re-meshings for bodies of one shared topology


def _subdivide(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One midpoint subdivision (each triangle → 4); shared edges get one midpoint."""
    import trimesh

    v, f = trimesh.remesh.subdivide(np.asarray(verts, np.float64), np.asarray(faces, np.int64))
    return np.asarray(v, np.float64), np.asarray(f, np.int64)


def _draw_decimation(rest: np.ndarray, faces: np.ndarray, rng: np.random.Generator,
                     cfg: RemeshConfig) -> tuple[np.ndarray, np.ndarray] | None:
    """One random re-meshing of (rest (N, 3) float64, faces (F, 3)): optional subdivision, then
    decimation to a drawn face count. Returns (vertices, faces), or None if decimation failed."""
    v, f = (_subdivide(rest, faces) if rng.uniform() < cfg.subdivide else (rest, faces))
    lo, hi = cfg.faces_fraction
    target = int(min(cfg.max_faces, max(4, rng.uniform(lo, hi) * len(f))))
    lv, lf = decimate(v, f, max_faces=target)
    return None if len(lf) > target or len(lv) < 4 else (lv, lf)


def _on_new_mesh(ch: Character, rest: np.ndarray, faces: np.ndarray, mb) -> Character:
    """``ch`` with new rest vertices / faces; labels and confidences from the corner of each new
    vertex's triangle (in ``mb``, a MapBack onto the original mesh) with the largest barycentric."""
    nearest = mb.corners[np.arange(len(mb.bary)), mb.bary.argmax(1)]  # (N',) original vertex
    labels = None if ch.labels is None else np.asarray(ch.labels)[nearest]
    out = replace(ch, name=f"{ch.name}+remesh", rest=np.asarray(rest, np.float32), faces=faces, labels=labels)
    conf = getattr(ch, "label_confidence", None)
    if conf is not None:
        out.label_confidence = np.asarray(conf)[nearest]
    return out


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
    drawn = _draw_decimation(rest, faces, rng, cfg)
    if drawn is None:
        return ch, [np.asarray(p, np.float32) for p in posed]
    lv, lf = drawn
    # new vertices expressed on the original surface; numpy: the same data on every machine (the
    # Warp method may break exact ties differently) and no GPU context in CPU data workers
    mb = build_map_back(lv, rest, faces, method="numpy")
    new_posed = [np.asarray(mb.apply_positions(np.asarray(p, np.float64)), np.float32) for p in posed]
    return _on_new_mesh(ch, lv, lf, mb), new_posed


@dataclass(frozen=True)
class RemeshTemplate:
    """One re-meshing of a fixed topology (N vertices, F faces) as interpolation weights.

    Attributes:
        faces: (F', 3) int64 the new triangles.
        map: MapBack of the new vertices onto the topology (``corners``, ``bary`` per new vertex;
            its offsets are not used: positions are interpolated on each body's own surface).
        n_verts: N, the topology's vertex count; source_faces: (F, 3) the topology's faces.
    """

    faces: np.ndarray
    map: object
    n_verts: int
    source_faces: np.ndarray

    def fits(self, ch: Character) -> bool:
        """Whether ``ch`` has the topology this template was made for."""
        f = np.asarray(ch.faces)
        return len(ch.rest) == self.n_verts and (f is self.source_faces or np.array_equal(f, self.source_faces))


def build_templates(rest: np.ndarray, faces: np.ndarray, n: int, seed: int,
                    cfg: RemeshConfig = RemeshConfig()) -> list[RemeshTemplate]:
    """``n`` re-meshings of the mesh (rest (N, 3), faces (F, 3)), drawn as ``remesh_character``
    draws them, from the random stream ``[seed, i]`` each (deterministic)."""
    rest = np.asarray(rest, np.float64)
    faces = np.asarray(faces, np.int64)
    out = []
    for i in range(n):
        drawn = _draw_decimation(rest, faces, np.random.default_rng([seed, i]), cfg)
        if drawn is not None:
            mb = build_map_back(drawn[0], rest, faces, method="numpy")
            out.append(RemeshTemplate(drawn[1], mb, len(rest), faces))
    return out


def apply_template(tpl: RemeshTemplate, ch: Character, posed: list[np.ndarray]) -> tuple[Character, list[np.ndarray]]:
    """``ch`` (of the template's topology) and its posed frames on the template's new vertices:
    every position is the barycentric interpolation on that mesh's own surface."""
    def interp(x):
        return tpl.map.apply(np.asarray(x, np.float64)).astype(np.float32)

    return _on_new_mesh(ch, interp(ch.rest), tpl.faces, tpl.map), [interp(p) for p in posed]


def _remesh_one(ch: Character, posed: list[np.ndarray], rng: np.random.Generator, cfg: RemeshConfig,
                templates: list[RemeshTemplate] | None):
    if templates and templates[0].fits(ch):
        return apply_template(templates[int(rng.integers(len(templates)))], ch, posed)
    return remesh_character(ch, posed, rng, cfg)


def remesh_sample(s: PairSample, rng: np.random.Generator, cfg: RemeshConfig = RemeshConfig(),
                  templates: list[RemeshTemplate] | None = None) -> PairSample:
    """Re-mesh the source (with its posed frame) and the target (with its ground truth, if any),
    each with probability ``cfg.probability``; characters that fit ``templates`` use one of them
    (drawn by ``rng``), others are re-meshed here. Deterministic given ``rng``'s state."""
    src, src_posed = s.src, s.src_posed
    tgt, tgt_posed = s.tgt, s.tgt_posed
    if rng.uniform() < cfg.probability:
        src, (src_posed,) = _remesh_one(src, [src_posed], rng, cfg, templates)
    if rng.uniform() < cfg.probability:
        frames = [] if tgt_posed is None else [tgt_posed]
        tgt, frames = _remesh_one(tgt, frames, rng, cfg, templates)
        tgt_posed = frames[0] if frames else None
    if src is s.src and tgt is s.tgt:
        return s
    return PairSample(src, src_posed, tgt, tgt_posed, meta={**s.meta, "remeshed": True})
