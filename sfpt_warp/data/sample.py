"""The unit that data produces and training / evaluation consume: characters and pair samples.

All coordinates are in *network space* (docs/conventions.md): +Y up, +Z front, each character
normalised by its own rest mesh (bounding-box centre at the origin, height 1); a posed frame
uses its rest mesh's centre and scale.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Character:
    """One character at rest.

    Attributes:
        name: identifier, e.g. "anny/train/0012" or "kaykit_adventurers/Knight".
        rest: (N, 3) float32 rest vertices, normalised.
        faces: (F, 3) int64 triangles.
        labels: (N,) int64 ground-truth part label per vertex (argmax of the rig's skin
            weights; -1 = none), or None for characters without a rig.
        label_names: names of the label ids (bone names), or None.
    """

    name: str
    rest: np.ndarray
    faces: np.ndarray
    labels: np.ndarray | None = None
    label_names: list[str] | None = None


@dataclass
class PairSample:
    """A source character (rest + posed) and a target character (rest, posed ground truth if paired).

    Attributes:
        src: the source character.
        src_posed: (Ns, 3) float32, the source in the pose to transfer (same vertex order as src.rest).
        tgt: the target character.
        tgt_posed: (Nt, 3) float32 ground truth of the target in the same pose, or None when
            the sample is unpaired (rest-only target: the cycle loss's case).
        meta: free-form provenance (clip, frame, body parameters, group, ...).
    """

    src: Character
    src_posed: np.ndarray
    tgt: Character
    tgt_posed: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    @property
    def paired(self) -> bool:
        return self.tgt_posed is not None
