"""Whole-pair augmentations for training: the pair mirrored left-right, or turned about +Y.

Both act on every mesh of a :class:`PairSample` alike — source rest and posed, target rest and its
ground truth — so the pair stays a correct example of the same transfer. Network space is +Y up,
+Z front: the mirror is x → −x (faces reversed so they stay outward), the turn a rotation by θ
about +Y through the origin (the rest bounding-box centre). Labels are per-vertex and kept: the
skinning contrastive loss only asks which vertices of one character share a label.

Why (docs/results.md, session 16): the shipped network is not mirror-symmetric (averaging it with
its run on the mirrored pair lowers validation PMD by 2–5 %) and it is sensitive to the heading
(the pair turned by 5° costs +3.6 % PMD on anny val); every training character faces +Z at rest.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..errors import InputError
from ..mirror import mirror_points
from .sample import Character, PairSample

__all__ = ["PairAugment", "mirror_pair", "turn_pair"]


def _apply(s: PairSample, points, flip: bool) -> PairSample:
    def char(c: Character) -> Character:
        faces = c.faces[:, ::-1].copy() if flip else c.faces
        return replace(c, rest=points(c.rest), faces=faces)

    return replace(s, src=char(s.src), src_posed=points(s.src_posed), tgt=char(s.tgt),
                   tgt_posed=None if s.tgt_posed is None else points(s.tgt_posed))


def mirror_pair(s: PairSample) -> PairSample:
    """The pair mirrored left-right (x → −x, faces reversed), ground truth included."""
    return _apply(s, mirror_points, flip=True)


def turn_pair(s: PairSample, degrees: float) -> PairSample:
    """The pair turned by ``degrees`` about +Y (right-handed: +Z towards +X for positive angles)."""
    a = np.radians(float(degrees))
    R = np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])
    return _apply(s, lambda v: (v @ R.T.astype(v.dtype)).astype(v.dtype), flip=False)


@dataclass(frozen=True)
class PairAugment:
    """Random whole-pair augmentation: mirrored with probability ``mirror``, then turned by an
    angle drawn uniformly in [−``heading``, ``heading``] degrees. Each sample draws from its own
    generator, only for the augmentations that are on, so with both off the samples and the
    generators' streams are exactly those of no augmentation (resumed runs reproduce)."""

    mirror: float = 0.0
    heading: float = 0.0

    def __post_init__(self):
        if not (0.0 <= float(self.mirror) <= 1.0):
            raise InputError(f"mirror must be a probability in [0, 1], got {self.mirror}")
        if not (0.0 <= float(self.heading) <= 180.0):
            raise InputError(f"heading must be a maximum angle in [0, 180] degrees, got {self.heading}")

    @property
    def active(self) -> bool:
        return self.mirror > 0 or self.heading > 0

    def __call__(self, samples: list[PairSample], rngs: list[np.random.Generator]) -> list[PairSample]:
        if not self.active:
            return samples
        out = []
        for s, rng in zip(samples, rngs):
            if self.mirror > 0 and rng.uniform() < self.mirror:
                s = mirror_pair(s)
            if self.heading > 0:
                s = turn_pair(s, rng.uniform(-self.heading, self.heading))
            out.append(s)
        return out
