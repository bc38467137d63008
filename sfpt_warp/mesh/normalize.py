"""Network-space normalisation: rest bounding-box centre at the origin, height (Y extent) 1.

A posed frame of a character reuses its rest mesh's ``Normalization`` (docs/conventions.md).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from sfpt_warp.errors import InputError


class Normalization(NamedTuple):
    """``x_network = (x - centre) / scale``; unpacks as ``centre, scale = normalization(v)``.

    Attributes:
        centre: (3,) float64 bounding-box centre of the rest mesh (file units, project frame).
        scale: float, the rest mesh's Y extent (its height) in file units.
    """

    centre: np.ndarray
    scale: float

    def apply(self, points):
        """(…, 3) file-unit points -> network space (numpy or torch, device kept)."""
        return (points - _like(self.centre, points)) / self.scale

    def invert(self, points):
        """(…, 3) network-space points -> file units (inverse of ``apply``)."""
        return points * self.scale + _like(self.centre, points)


def _like(c: np.ndarray, x):
    """The centre as an array / tensor matching ``x`` (dtype and device)."""
    if isinstance(x, np.ndarray) or not hasattr(x, "device"):
        return np.asarray(c, dtype=np.result_type(np.asarray(x).dtype, np.float32))
    import torch

    return torch.as_tensor(np.asarray(c), dtype=x.dtype, device=x.device)


def normalization(rest_vertices: np.ndarray, path: str | None = None) -> Normalization:
    """Centre and scale of a rest mesh: bounding-box centre and Y extent (height).

    Args:
        rest_vertices: (N, 3) float, +Y up (project frame), finite.
        path: the source file, for error messages.
    Returns:
        Normalization(centre (3,) float64, scale float > 0).
    Raises:
        InputError: no vertices, non-finite coordinates, or zero height (a mesh flat in Y:
        wrong up axis? declare it with ``up=``).
    """
    v = np.asarray(rest_vertices, dtype=np.float64).reshape(-1, 3)
    if len(v) == 0:
        raise InputError("cannot normalise an empty mesh", path)
    if not np.isfinite(v).all():
        raise InputError("cannot normalise: coordinates contain NaN or Inf", path)
    lo, hi = v.min(axis=0), v.max(axis=0)
    height = float(hi[1] - lo[1])
    if not height > 0:
        raise InputError("the mesh has zero height (Y extent): is it flat, or is its up axis "
                         "not +Y? declare the file's axes (up='+z', front='-y', ...)", path)
    return Normalization((lo + hi) / 2.0, height)


def apply_normalization(points, norm: Normalization):
    """(…, 3) file units -> network space with a rest mesh's ``Normalization``."""
    return norm.apply(points)


def invert_normalization(points, norm: Normalization):
    """(…, 3) network space -> file units with a rest mesh's ``Normalization``."""
    return norm.invert(points)
