"""A BVH motion-capture clip as a pose-transfer source: anny's reference body posed with the clip.

A BVH file holds a skeleton and its motion but no mesh, and the network transfers poses between
meshes. So the clip is retargeted onto the anny body model by bone directions
(``sfpt_warp.rig.retarget``: CMU and Bandai Namco skeletons, the ones the network was trained
with, and Mixamo's rig, the names of most BVH exported from Mixamo) and anny's reference body
(its default phenotype, the body the training motion bank is retargeted onto) is skinned in every
frame. The source's rest is that body in anny's A-pose.

Frames keep the clip's root motion (the hips' travel in the body's leg lengths, from the clip's
first frame), turned so that frame 0 faces +Z; ``PoseTransfer``'s root travel
(``sfpt_warp.travel``) then takes it out for the network and puts it back on the target.
Output: +Y up, +Z front, metres (anny's units), the body standing on y = 0 at its rest place.

Needs the optional ``anny`` package (``pip install -e '.[data]'``); its first use builds a ~0.6 GB
cache (about a minute).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from sfpt_warp.errors import InputError

__all__ = ["BvhSource", "bvh_source", "DEFAULT_FPS"]

DEFAULT_FPS = 30.0  # clips are sampled in integer frame steps to at most this rate by default


@dataclass
class BvhSource:
    """A BVH clip on anny's reference body.

    Attributes:
        rest: (N, 3) float64 the body at rest (A-pose), +Y up, +Z front, metres; faces: (F, 3).
        frames: (T, N, 3) float64 the body posed in each sampled frame (same vertex order).
        fps: the frames' rate (the file's rate divided by the integer step taken).
        path: the BVH file; skeleton: its kind ("cmu", "cmu131" or "bandai").
    """

    rest: np.ndarray
    faces: np.ndarray
    frames: np.ndarray
    fps: float
    path: Path
    skeleton: str

    @property
    def rest_mesh(self):
        """The rest as a ``Mesh`` that declares its own axes (+Y up, +Z front), so that
        ``PoseTransfer``'s ``up`` / ``front`` (the other inputs' axes) never apply to it."""
        from sfpt_warp.mesh import Mesh

        return Mesh(self.rest, self.faces, path=str(self.path), up="+y", front="+z")

    def describe(self) -> str:
        return (f"{len(self.frames)} frame{'s' * (len(self.frames) != 1)} of {self.path} at {self.fps:g} fps "
                f"({self.skeleton} skeleton) on anny's reference body")


def _anny_model():
    try:
        from sfpt_warp.data.anny_bodies import load_anny

        return load_anny()
    except ImportError as e:
        raise InputError("a BVH source is posed on the anny body model, which is not installed "
                         f"({e}): pip install -e '.[data]' (offline after its first use)") from None


@torch.no_grad()
def bvh_source(path: str | os.PathLike, fps: float | None = None, model=None) -> BvhSource:
    """Pose anny's reference body with every sampled frame of a BVH clip.

    Args:
        path: a .bvh file with a CMU, Bandai Namco or Mixamo skeleton (+Y up).
        fps: the rate to sample it at, in integer frame steps of the file's rate (the nearest
            step; default: at most 30 fps, e.g. CMU's 120 → 30); the step actually used sets
            ``BvhSource.fps``.
        model: an anny model to reuse (default: ``load_anny()``).
    Raises:
        InputError: missing / unreadable / broken file, unknown skeleton, anny not installed.
    """
    from sfpt_warp.inputs import check_fps
    from sfpt_warp.rig.bvh import read_bvh
    from sfpt_warp.rig.retarget import retarget, skeleton_kind

    path = Path(path)
    check_fps(fps, "the frame rate", path)
    clip = read_bvh(path)
    if clip.n_frames == 0:
        raise InputError("the BVH file has no frames", path)
    kind = skeleton_kind(clip)
    model = _anny_model() if model is None else model
    step = max(1, int(round(clip.fps / (fps if fps is not None else min(DEFAULT_FPS, clip.fps)))))
    clip = clip.frames(0, None, step)
    from sfpt_warp.data import anny_bodies as ab
    from sfpt_warp.data.anny_pairs import pose_parameters
    from sfpt_warp.data.motion_bank import reference_body, reference_bones

    body = reference_body(model)  # the body the training motion is retargeted onto
    rest = ab.rest_models([body], model)
    heads, tails = reference_bones(model, rest)
    r = retarget(clip, heads, tails, model.bone_parents, list(model.bone_labels))
    dev, dt = model.device, model.dtype
    rot = torch.as_tensor(r.rotations, dtype=dt, device=dev)
    root = torch.as_tensor(np.concatenate([r.root_height[:, None], r.root_offset], 1), dtype=dt, device=dev)
    T = len(rot)
    rest_rot = ab.rest_pose_rotations([body], rest["rest_bone_heads"], rest["rest_bone_tails"], model)
    p_rest = pose_parameters([body], rest_rot, None, rest, model)
    many = {k: v.expand(T, *v.shape[1:]) if torch.is_tensor(v) else v for k, v in rest.items()}
    p_pose = pose_parameters([body] * T, rot, root, many, model, root_motion=True)
    # as the training pairs are made (AnnyPairSampler.meshes): rest and frames in one skinning call
    verts, _ = ab.skin(model, rest, torch.cat([p_rest, p_pose]), torch.zeros(T + 1, dtype=torch.long, device=dev))
    verts = ab.anny_to_network(verts.double()).cpu().numpy()
    rest_v, frames = verts[0], verts[1:]
    floor = rest_v[:, 1].min()
    rest_v[:, 1] -= floor
    frames[..., 1] -= floor
    if not np.isfinite(frames).all():
        raise InputError("retargeting this clip gave non-finite positions (a broken frame?)", path)
    faces = model.faces.detach().cpu().numpy().astype(np.int64)
    fps_out = float(f"{r.fps:.6g}")  # "Frame Time: 0.0333333" is 30 fps
    return BvhSource(rest_v, faces, frames, fps_out, path, kind)
