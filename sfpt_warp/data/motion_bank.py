"""A bank of retargeted motion: per clip, per-frame anny pose rotations, read without BVH parsing.

File format (``.safetensors``, written atomically): for clip i, ``clip/<i>/quat`` (F, J, 4) local-ref
rotations as unit quaternions **xyzw** (float16 by default, renormalised on load) and
``clip/<i>/root`` (F, 4) float32 = root height and horizontal offset (x, y, z) in leg lengths
(``sfpt_warp.rig.retarget``); metadata ``clips`` (JSON list of names), ``fps`` (JSON list),
``bone_names`` (JSON list). Clip names are paths relative to the motion folder without ``.bvh``,
e.g. ``bandai-namco/dataset-1/dataset-1_bow_active_001``; splits partition them.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from sfpt_warp.atomic import atomic_path
from sfpt_warp.errors import InputError


@dataclass
class MotionClip:
    """One retargeted clip: ``rotations`` (F, J, 3, 3) float32 local-ref, ``root`` (F, 4) float32
    (height, offset x, y, z in leg lengths), ``fps``."""

    name: str
    rotations: torch.Tensor
    root: torch.Tensor
    fps: float

    @property
    def n_frames(self) -> int:
        return int(self.rotations.shape[0])


def list_clips(motion_dir: str | os.PathLike) -> list[str]:
    """Sorted clip names (relative paths without ``.bvh``) of every BVH under ``motion_dir``."""
    root = Path(motion_dir)
    if not root.is_dir():
        raise InputError("motion folder not found; pass the shared data/motion folder", str(root))
    return sorted(str(p.relative_to(root).with_suffix("")) for p in root.rglob("*.bvh"))


def clip_content_style(name: str) -> tuple[str, str]:
    """(content, style) of a Bandai Namco clip name (``dataset-1_bow_active_001`` → bow, active);
    ("cmu", subject) for CMU clips."""
    stem = Path(name).name
    parts = stem.split("_")
    if stem.startswith("dataset-") and len(parts) >= 4:
        return parts[1], parts[2]
    return "cmu", parts[0]


class MotionBank:
    """Retargeted clips, by name. Build with ``from_bvh`` or ``load``; ``save`` writes the file."""

    def __init__(self, clips: list[MotionClip], bone_names: list[str]):
        self.clips = clips
        self.bone_names = bone_names
        self._by_name = {c.name: i for i, c in enumerate(clips)}

    def __len__(self) -> int:
        return len(self.clips)

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.clips]

    def clip(self, name: str) -> MotionClip:
        if name not in self._by_name:
            raise InputError(f"clip {name!r} is not in the motion bank ({len(self.clips)} clips)")
        return self.clips[self._by_name[name]]

    def subset(self, names) -> "MotionBank":
        """A bank of the named clips only (e.g. one split's)."""
        return MotionBank([self.clip(n) for n in names], self.bone_names)

    @property
    def n_frames(self) -> int:
        return sum(c.n_frames for c in self.clips)

    # -----------------------------------------------------------------------------------------
    @classmethod
    def from_bvh(cls, motion_dir: str | os.PathLike, names: list[str] | None = None, model=None,
                 fps: float = 30.0, progress: bool | None = None) -> "MotionBank":
        """Parse and retarget clips (default: all under ``motion_dir``), resampled to ≤ ``fps``
        (integer frame steps: CMU 120 → 30 fps) onto the reference body (anny's default phenotype).

        ``model``: the anny model (``load_anny()`` if None).
        """
        from sfpt_warp.data.anny_bodies import load_anny
        from sfpt_warp.rig.bvh import read_bvh
        from sfpt_warp.rig.retarget import retarget

        model = model if model is not None else load_anny()
        heads, tails = reference_bones(model)
        names = list_clips(motion_dir) if names is None else list(names)
        clips = []
        disable = None if progress is None else not progress
        for name in tqdm(names, desc="retarget", disable=disable):
            bvh = read_bvh(Path(motion_dir) / f"{name}.bvh")
            step = max(1, int(round(bvh.fps / fps)))
            r = retarget(bvh.frames(0, None, step), heads, tails, model.bone_parents, list(model.bone_labels))
            root = np.concatenate([r.root_height[:, None], r.root_offset], 1)
            clips.append(MotionClip(name, torch.from_numpy(r.rotations).float(),
                                    torch.from_numpy(root).float(), float(r.fps)))
        return cls(clips, list(model.bone_labels))

    def save(self, path: str | os.PathLike, dtype: torch.dtype = torch.float16) -> int:
        """Write the bank (rotations as xyzw quaternions in ``dtype``); returns the file size in bytes."""
        import roma
        from safetensors.torch import save_file

        tensors = {}
        for i, c in enumerate(self.clips):
            tensors[f"clip/{i}/quat"] = roma.rotmat_to_unitquat(c.rotations.double()).to(dtype).contiguous()
            tensors[f"clip/{i}/root"] = c.root.float().contiguous()
        meta = {"clips": json.dumps(self.names), "fps": json.dumps([c.fps for c in self.clips]),
                "bone_names": json.dumps(self.bone_names), "format": "sfpt-motion-bank-1"}
        with atomic_path(path) as tmp:  # makes the folder, too
            save_file(tensors, tmp, metadata=meta)
        return Path(path).stat().st_size

    @classmethod
    def load(cls, path: str | os.PathLike) -> "MotionBank":
        """Read a bank written by ``save``; InputError naming the file when it is not one."""
        import roma
        from safetensors import safe_open

        path = Path(path)
        if not path.is_file():
            raise InputError("motion bank file not found; build it with benchmarks/build_motion_bank.py", str(path))
        try:
            with safe_open(str(path), framework="pt") as f:
                meta = f.metadata() or {}
                if meta.get("format") != "sfpt-motion-bank-1":
                    raise InputError("not a motion bank (metadata 'format' missing)", str(path))
                names, fps = json.loads(meta["clips"]), json.loads(meta["fps"])
                clips = []
                for i, (name, rate) in enumerate(zip(names, fps)):
                    q = f.get_tensor(f"clip/{i}/quat").float()
                    q = q / q.norm(dim=-1, keepdim=True)
                    clips.append(MotionClip(name, roma.unitquat_to_rotmat(q), f.get_tensor(f"clip/{i}/root").float(), rate))
        except InputError:
            raise
        except Exception as e:  # safetensors raises its own error types
            raise InputError(f"cannot read motion bank ({e})", str(path)) from e
        return cls(clips, json.loads(meta["bone_names"]))


def reference_body(model):
    """anny's default body (``BodyParams``: phenotype 0.5, no local changes, no stylisation), the
    body clips are retargeted onto."""
    from sfpt_warp.data.anny_bodies import BodyParams

    return BodyParams(seed=0, phenotype=np.full(6, 0.5), local_changes=np.zeros(len(model.local_change_labels)))


def reference_bones(model, rest: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(J, 3) A-pose bone heads and tails (float64, anny world) of :func:`reference_body`;
    ``rest``: its ``anny_bodies.rest_models`` if already made."""
    from sfpt_warp.data.anny_bodies import rest_models

    if rest is None:
        with torch.no_grad():
            rest = rest_models([reference_body(model)], model)
    return (rest["rest_bone_heads"][0].double().cpu().numpy(), rest["rest_bone_tails"][0].double().cpu().numpy())
