"""A tiny synthetic evaluation set: tube "characters" bent at a hinge (for tests and smoke runs).

Each character is an open cylinder along +Y, normalised (bounding-box centre at the origin,
height 1). Posing is two-part linear blend skinning about the hinge ``c = (0, y_h, 0)``:
``v' = (1 - w(y)) v + w(y) (R_z(theta) (v - c) + c)`` with ``w`` a smoothstep from 0 at
``y_h - blend`` to 1 at ``y_h + blend`` (a skinned elbow). Ground-truth labels: ``w >= 0.5``.
"""

from __future__ import annotations

import numpy as np

from sfpt_warp.data.sample import Character, PairSample


def tube_mesh(radius: float, n_rings: int = 21, n_seg: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """An open cylinder of height 1 centred at the origin (Y from -0.5 to 0.5).

    Returns:
        verts (n_rings * n_seg, 3) float64, ring-major; faces (2 * (n_rings-1) * n_seg, 3) int64,
        counter-clockwise seen from outside.
    """
    y = np.linspace(-0.5, 0.5, n_rings)
    a = np.linspace(0.0, 2 * np.pi, n_seg, endpoint=False)
    v = np.stack(np.broadcast_arrays(radius * np.cos(a)[None, :], y[:, None], radius * np.sin(a)[None, :]),
                 axis=-1).reshape(-1, 3)
    r, s = np.meshgrid(np.arange(n_rings - 1), np.arange(n_seg), indexing="ij")
    i0 = r * n_seg + s
    i1 = r * n_seg + (s + 1) % n_seg
    i2 = i0 + n_seg
    i3 = i1 + n_seg
    f = np.concatenate([np.stack([i0, i2, i1], -1).reshape(-1, 3), np.stack([i1, i2, i3], -1).reshape(-1, 3)])
    return v, f.astype(np.int64)


def hinge_weight(y: np.ndarray, hinge_y: float, blend: float) -> np.ndarray:
    """Skin weight of the upper part: smoothstep of ``(y - hinge_y + blend) / (2 blend)``; (N,)."""
    if blend <= 0:
        return (y >= hinge_y).astype(np.float64)
    u = np.clip((y - hinge_y + blend) / (2 * blend), 0.0, 1.0)
    return u * u * (3 - 2 * u)


def bend(verts: np.ndarray, hinge_y: float, angle: float, blend: float = 0.1) -> np.ndarray:
    """Two-part LBS bend by ``angle`` (radians) about +Z through (0, hinge_y, 0); (N, 3) -> (N, 3)."""
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    centre = np.array([0.0, hinge_y, 0.0])
    w = hinge_weight(verts[:, 1], hinge_y, blend)[:, None]
    return (1 - w) * verts + w * ((verts - centre) @ rot.T + centre)


def tube_character(name: str, radius: float, hinge_y: float, n_rings: int = 21, n_seg: int = 12) -> Character:
    """A tube character with labels 0 below / 1 at and above ``hinge_y``."""
    v, f = tube_mesh(radius, n_rings, n_seg)
    labels = (v[:, 1] >= hinge_y - 1e-9).astype(np.int64)
    return Character(name=name, rest=v.astype(np.float32), faces=f, labels=labels,
                     label_names=["lower", "upper"])


def tube_pairs(n_frames: int = 5, max_angle: float = np.pi / 2) -> list[PairSample]:
    """Pairs thin tube -> thick tube (and back) over a short bending sequence.

    Hinges sit on a ring (y = 0 with 21 rings) so ground truth is exact. Each sample's meta holds
    ``sequence`` (the pair name), ``frame`` (0..n_frames-1) and ``angle`` (radians). The bend angle
    grows linearly, ``angle_t = max_angle * t / (n_frames - 1)``.
    """
    thin = tube_character("tube/thin", 0.05, 0.0)
    thick = tube_character("tube/thick", 0.12, 0.0)
    out = []
    for src, tgt in [(thin, thick), (thick, thin)]:
        seq = f"{src.name}->{tgt.name}"
        for t in range(n_frames):
            ang = max_angle * t / max(n_frames - 1, 1)
            out.append(PairSample(
                src=src, src_posed=bend(src.rest.astype(np.float64), 0.0, ang).astype(np.float32),
                tgt=tgt, tgt_posed=bend(tgt.rest.astype(np.float64), 0.0, ang).astype(np.float32),
                meta={"sequence": seq, "frame": t, "angle": ang, "id": f"{seq}#{t}"}))
    return out
