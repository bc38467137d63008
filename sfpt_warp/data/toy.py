"""Procedural articulated "capsule" characters: a tiny, dependency-free data source for tests and smoke runs.

A toy character is a torso, a head, two two-segment arms and two two-segment legs, each a closed
triangulated cylinder (or sphere) with its own proportions; a pose rotates the limbs about their
joints (forward kinematics, rigid segments, hard skinning). Labels are the 10 segments. It is real
paired data (same joint rotations on two differently proportioned characters), just simple: the
network's and the trainer's tests run on it in seconds. Network space: +Y up, +Z front, height 1.
"""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from .sample import Character, PairSample

SEGMENTS = ["torso", "head", "l_upper_arm", "l_lower_arm", "r_upper_arm", "r_lower_arm",
            "l_thigh", "l_shin", "r_thigh", "r_shin"]
PARENT = [-1, 0, 0, 2, 0, 4, 0, 6, 0, 8]


def _normalise(rest: np.ndarray, *others: np.ndarray):
    lo, hi = rest.min(0), rest.max(0)
    c, s = (lo + hi) / 2, hi[1] - lo[1]
    return [(x - c) / s for x in (rest, *others)]


def _segment_mesh(a: np.ndarray, b: np.ndarray, radius: float, sections: int = 10,
                  subdivide: bool = True) -> trimesh.Trimesh:
    m = trimesh.creation.cylinder(radius=radius, segment=np.stack([a, b]), sections=sections)
    return m.subdivide() if subdivide else m  # subdivided: vertices along the limb too


def make_character(seed: int, name: str | None = None, detail: int = 1):
    """A toy character at rest (T-pose-like) from ``seed``; ``detail`` 0 (~130 vertices) or 1 (~900).

    Returns (Character, joints (10, 3) joint positions (segment starts), segment vertex ranges).
    """
    rng = np.random.default_rng(seed)
    torso_h, torso_r = rng.uniform(0.5, 0.8), rng.uniform(0.12, 0.25)
    head_r = rng.uniform(0.1, 0.25)
    arm, leg = rng.uniform(0.3, 0.5), rng.uniform(0.35, 0.6)
    limb_r = rng.uniform(0.04, 0.08)
    hip_y, sh_y = 0.0, torso_h
    segs = [  # (start, end, radius) in metres-like units, +Y up, +X left
        ((0, hip_y, 0), (0, sh_y, 0), torso_r),
        ((0, sh_y, 0), (0, sh_y + 2 * head_r, 0), head_r),
        ((torso_r, sh_y * 0.95, 0), (torso_r + arm, sh_y * 0.95, 0), limb_r),
        ((torso_r + arm, sh_y * 0.95, 0), (torso_r + 2 * arm, sh_y * 0.95, 0), limb_r * 0.8),
        ((-torso_r, sh_y * 0.95, 0), (-torso_r - arm, sh_y * 0.95, 0), limb_r),
        ((-torso_r - arm, sh_y * 0.95, 0), (-torso_r - 2 * arm, sh_y * 0.95, 0), limb_r * 0.8),
        ((torso_r * 0.5, hip_y, 0), (torso_r * 0.5, hip_y - leg, 0), limb_r * 1.2),
        ((torso_r * 0.5, hip_y - leg, 0), (torso_r * 0.5, hip_y - 2 * leg, 0), limb_r),
        ((-torso_r * 0.5, hip_y, 0), (-torso_r * 0.5, hip_y - leg, 0), limb_r * 1.2),
        ((-torso_r * 0.5, hip_y - leg, 0), (-torso_r * 0.5, hip_y - 2 * leg, 0), limb_r),
    ]
    verts, faces, labels, joints, ranges = [], [], [], [], []
    off = 0
    for k, (a, b, r) in enumerate(segs):
        a, b = np.asarray(a, float), np.asarray(b, float)
        if k == 1:
            m = trimesh.creation.icosphere(subdivisions=1 + detail, radius=r)
            m.apply_translation((a + b) / 2)
        else:
            m = _segment_mesh(a, b, r, sections=10 if detail else 6, subdivide=bool(detail))
        verts.append(m.vertices)
        faces.append(m.faces + off)
        labels.append(np.full(len(m.vertices), k))
        joints.append(a)
        ranges.append((off, off + len(m.vertices)))
        off += len(m.vertices)
    v = np.concatenate(verts)
    ch = Character(
        name=name or f"toy/{seed}", rest=v.astype(np.float32), faces=np.concatenate(faces).astype(np.int64),
        labels=np.concatenate(labels).astype(np.int64), label_names=list(SEGMENTS),
    )
    return ch, np.stack(joints), ranges


def random_pose(rng: np.random.Generator, scale: float = 0.8) -> np.ndarray:
    """(10, 3) rotation vectors (radians) of the segments relative to their parents."""
    rv = rng.normal(scale=scale, size=(len(SEGMENTS), 3)) * np.array([1.0, 0.5, 1.0])
    rv[0] *= 0.3  # the torso bends less
    return rv


def pose_character(rest: np.ndarray, joints: np.ndarray, ranges, rotvecs: np.ndarray) -> np.ndarray:
    """Forward kinematics with rigid segments: (N, 3) posed vertices."""
    R_local = Rotation.from_rotvec(rotvecs).as_matrix()
    R_world = np.zeros_like(R_local)
    j_world = np.zeros_like(joints)
    for k, p in enumerate(PARENT):
        if p < 0:
            R_world[k], j_world[k] = R_local[k], joints[k]
        else:
            R_world[k] = R_world[p] @ R_local[k]
            j_world[k] = j_world[p] + R_world[p] @ (joints[k] - joints[p])
    out = np.empty_like(rest, dtype=np.float64)
    for k, (a, b) in enumerate(ranges):
        out[a:b] = (rest[a:b] - joints[k]) @ R_world[k].T + j_world[k]
    return out


class ToySource:
    """Paired (or unpaired) samples of toy characters in random poses; ``sample(n, rng)``."""

    def __init__(self, seeds: range | list[int] = range(0, 64), paired: bool = True, pose_scale: float = 0.8,
                 detail: int = 1):
        self.seeds = list(seeds)
        self.detail = detail
        self.paired = paired
        self.pose_scale = pose_scale
        self._cache: dict[int, tuple] = {}

    def _char(self, seed: int):
        if seed not in self._cache:
            self._cache[seed] = make_character(seed, detail=self.detail)
        return self._cache[seed]

    def sample(self, n: int, rng: np.random.Generator) -> list[PairSample]:
        out = []
        for _ in range(n):
            s, t = rng.choice(self.seeds, size=2, replace=False)
            (cs, js, rs), (ct, jt, rt) = self._char(int(s)), self._char(int(t))
            pose = random_pose(rng, self.pose_scale)
            sp = pose_character(cs.rest, js, rs, pose)
            tp = pose_character(ct.rest, jt, rt, pose)
            s_rest, sp = _normalise(cs.rest.astype(np.float64), sp)
            t_rest, tp = _normalise(ct.rest.astype(np.float64), tp)
            src = Character(cs.name, s_rest.astype(np.float32), cs.faces, cs.labels, cs.label_names)
            tgt = Character(ct.name, t_rest.astype(np.float32), ct.faces, ct.labels, ct.label_names)
            out.append(PairSample(src, sp.astype(np.float32), tgt,
                                  tp.astype(np.float32) if self.paired else None, meta={"source": "toy"}))
        return out
