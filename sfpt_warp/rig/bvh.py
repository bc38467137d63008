"""BVH motion capture: a reader (hierarchy, offsets, channel orders, frames) and forward kinematics.

Conventions of this module (the file's own, nothing converted):
- Coordinates and units are the file's (both shipped datasets are +Y up; CMU in its own
  inch-like unit, Bandai Namco in centimetres). Retargeting (``sfpt_warp.rig.retarget``) converts.
- Rotation channels compose in the order they are listed: ``CHANNELS 3 Zrotation Xrotation
  Yrotation`` gives ``R = Rz(z) @ Rx(x) @ Ry(y)``, acting on column vectors (``v' = R v``), angles
  in degrees in the file, radians nowhere outside this module.
- Position channels *replace* the joint's OFFSET as its translation from the parent (both datasets
  write the offset again in them; adding would double every bone). Joints without position channels
  use their OFFSET.
- ``End Site`` entries become extra joints named ``<parent>_End`` without channels, so their
  positions (bone tips, e.g. the top of the head) come out of forward kinematics like the others.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sfpt_warp.errors import InputError

_ROT_AXES = {"Xrotation": 0, "Yrotation": 1, "Zrotation": 2}
_POS_AXES = {"Xposition": 0, "Yposition": 1, "Zposition": 2}


@dataclass
class BvhClip:
    """A parsed BVH file.

    Attributes:
        names: J joint names, parents before children (End Sites included as ``<parent>_End``).
        parents: (J,) int64 parent index per joint, -1 for the root.
        offsets: (J, 3) float64 OFFSET of each joint from its parent, file units.
        channels: per joint, its channel names in file order (empty for End Sites).
        channel_start: (J,) int64 column of each joint's first channel in ``motion``.
        motion: (F, C) float64 channel values per frame (degrees, file units).
        frame_time: seconds per frame.
        path: the file it came from (None when parsed from text).
    """

    names: list[str]
    parents: np.ndarray
    offsets: np.ndarray
    channels: list[list[str]]
    channel_start: np.ndarray
    motion: np.ndarray
    frame_time: float
    path: str | None = None
    _index: dict = field(default_factory=dict, repr=False)

    @property
    def n_frames(self) -> int:
        return int(self.motion.shape[0])

    @property
    def n_joints(self) -> int:
        return len(self.names)

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    def index(self, name: str) -> int:
        """Index of joint ``name``; raises InputError naming the file if absent."""
        if not self._index:
            self._index.update({n: i for i, n in enumerate(self.names)})
        if name not in self._index:
            raise InputError(f"BVH has no joint named {name!r} (joints: {', '.join(self.names)})", self.path)
        return self._index[name]

    def frames(self, start: int = 0, stop: int | None = None, step: int = 1) -> "BvhClip":
        """A copy holding frames ``start:stop:step`` (frame time scaled by ``step``)."""
        return BvhClip(
            self.names, self.parents, self.offsets, self.channels, self.channel_start,
            self.motion[start:stop:step].copy(), self.frame_time * step, self.path,
        )


def read_bvh(path: str | Path) -> BvhClip:
    """Read a BVH file. Raises InputError (naming the file) on a missing or malformed file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise InputError(f"cannot read BVH file ({e.strerror}); check the path", str(path)) from e
    return parse_bvh(text, source=str(path))


def parse_bvh(text: str, source: str | None = None) -> BvhClip:
    """Parse BVH text (see the module docstring for conventions); ``source`` names it in errors."""
    head, sep, motion_text = text.partition("MOTION")
    if not sep:
        raise InputError("no MOTION section: not a BVH file?", source)
    names, parents, offsets, channels = _parse_hierarchy(head.split(), source)
    counts = np.array([len(c) for c in channels], dtype=np.int64)
    channel_start = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    n_channels = int(counts.sum())

    lines = motion_text.strip().splitlines()
    n_frames, frame_time = None, None
    body_start = 0
    for k, line in enumerate(lines[:4]):
        key, _, value = line.partition(":")
        if key.strip().lower() == "frames":
            n_frames = int(value)
        elif key.strip().lower() == "frame time":
            frame_time = float(value)
            body_start = k + 1
            break
    if n_frames is None or frame_time is None or frame_time <= 0:
        raise InputError("MOTION section lacks 'Frames:' or a positive 'Frame Time:'", source)
    try:
        values = np.array(" ".join(lines[body_start:]).split(), dtype=np.float64)
    except ValueError as e:
        raise InputError(f"non-numeric value in the frames ({e})", source) from e
    if n_channels == 0 or values.size < n_frames * n_channels:
        raise InputError(
            f"{values.size} values for {n_frames} frames × {n_channels} channels: file truncated?", source
        )
    motion = values[: n_frames * n_channels].reshape(n_frames, n_channels)
    if not np.isfinite(motion).all():
        raise InputError("NaN or infinite values in the frames", source)
    return BvhClip(
        names=names,
        parents=np.asarray(parents, dtype=np.int64),
        offsets=np.asarray(offsets, dtype=np.float64).reshape(-1, 3),
        channels=channels,
        channel_start=channel_start,
        motion=motion,
        frame_time=frame_time,
        path=source,
    )


def _parse_hierarchy(tokens: list[str], source: str | None):
    """Joints from the HIERARCHY tokens: names, parents, offsets, channel lists (depth-first)."""
    names, parents, offsets, channels = [], [], [], []
    stack: list[int] = []
    i = 0
    try:
        while i < len(tokens):
            t = tokens[i]
            if t in ("ROOT", "JOINT"):
                names.append(tokens[i + 1])
                parents.append(stack[-1] if stack else -1)
                offsets.append([0.0, 0.0, 0.0])
                channels.append([])
                i += 2
            elif t == "End":  # "End Site"
                parent = stack[-1] if stack else -1
                names.append(f"{names[parent]}_End")
                parents.append(parent)
                offsets.append([0.0, 0.0, 0.0])
                channels.append([])
                i += 2
            elif t == "{":
                stack.append(len(names) - 1)
                i += 1
            elif t == "}":
                stack.pop()
                i += 1
            elif t == "OFFSET":
                offsets[stack[-1]] = [float(v) for v in tokens[i + 1 : i + 4]]
                i += 4
            elif t == "CHANNELS":
                n = int(tokens[i + 1])
                chans = tokens[i + 2 : i + 2 + n]
                bad = [c for c in chans if c not in _ROT_AXES and c not in _POS_AXES]
                if bad:
                    raise InputError(f"unknown channel(s) {bad} for joint {names[stack[-1]]!r}", source)
                channels[stack[-1]] = chans
                i += 2 + n
            else:  # HIERARCHY keyword and anything unknown
                i += 1
    except (IndexError, ValueError) as e:
        raise InputError(f"malformed HIERARCHY near token {i} ({e})", source) from e
    if not names or stack:
        raise InputError("empty or unbalanced HIERARCHY (braces do not match)", source)
    return names, parents, offsets, channels


def axis_rotations(axis: int, angles_rad: np.ndarray) -> np.ndarray:
    """(F,) angles → (F, 3, 3) rotation matrices about axis 0 = X, 1 = Y, 2 = Z (right-handed)."""
    c, s = np.cos(angles_rad), np.sin(angles_rad)
    R = np.zeros(angles_rad.shape + (3, 3))
    a, b = [(1, 2), (2, 0), (0, 1)][axis]
    R[..., axis, axis] = 1.0
    R[..., a, a] = c
    R[..., b, b] = c
    R[..., a, b] = -s
    R[..., b, a] = s
    return R


def local_transforms(clip: BvhClip) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame local rotations (F, J, 3, 3) and translations (F, J, 3) from the parent, file units."""
    F, J = clip.n_frames, clip.n_joints
    rot = np.broadcast_to(np.eye(3), (F, J, 3, 3)).copy()
    trans = np.broadcast_to(clip.offsets, (F, J, 3)).copy()
    for j, chans in enumerate(clip.channels):
        c0 = clip.channel_start[j]
        for k, name in enumerate(chans):
            col = clip.motion[:, c0 + k]
            if name in _POS_AXES:
                trans[:, j, _POS_AXES[name]] = col
        rot_chans = [(k, name) for k, name in enumerate(chans) if name in _ROT_AXES]
        for k, name in rot_chans:  # R = R_first @ R_second @ R_third
            rot[:, j] = rot[:, j] @ axis_rotations(_ROT_AXES[name], np.deg2rad(clip.motion[:, c0 + k]))
    return rot, trans


def forward_kinematics(clip: BvhClip) -> tuple[np.ndarray, np.ndarray]:
    """Global joint positions (F, J, 3) (file units and axes) and rotations (F, J, 3, 3) per frame.

    ``G_j = G_parent(j) @ [R_j | t_j]``, vectorised over frames; joints are stored parents first.
    """
    rot, trans = local_transforms(clip)
    g_rot = np.empty_like(rot)
    g_pos = np.empty_like(trans)
    for j, p in enumerate(clip.parents):
        if p < 0:
            g_rot[:, j] = rot[:, j]
            g_pos[:, j] = trans[:, j]
        else:
            g_rot[:, j] = g_rot[:, p] @ rot[:, j]
            g_pos[:, j] = g_pos[:, p] + np.einsum("fab,fb->fa", g_rot[:, p], trans[:, j])
    return g_pos, g_rot


def rest_positions(clip: BvhClip) -> np.ndarray:
    """(J, 3) joint positions of the zero pose (all rotations identity, translations = OFFSETs)."""
    pos = np.zeros((clip.n_joints, 3))
    for j, p in enumerate(clip.parents):
        pos[j] = clip.offsets[j] + (pos[p] if p >= 0 else 0.0)
    return pos
