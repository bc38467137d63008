"""Small real characters and seeded networks for the transfer, CLI, motion and bad-input tests.

Characters: anny bodies (the project's one anny configuration, 1,229 vertices), carried to a
few hundred vertices by decimating the rest mesh and moving every posed frame with the exact
closest-point map of ``sfpt_warp.mesh`` (so a posed frame is a true pose of the small mesh), and
a tiny "blob" figure (a stretched icosphere whose upper half bends) for the bad-input cases.
The network has seeded random weights: results are meaningless poses but deterministic.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import torch

from sfpt_warp.checkpoint import save_tensors
from sfpt_warp.mesh import build_map_back, decimate
from sfpt_warp.model import SFPT


def seeded_model(seed: int = 0, sharpen: float | None = None, calibrate=None,
                 decoder_scale: float = 0.1) -> SFPT:
    """An SFPT with seeded random weights (eval mode).

    Args:
        sharpen: scales the skinning head so the predicted weights are peaked (a few parts per
            vertex, like a trained model's).
        calibrate: optional list of (vertices, faces) meshes: the BatchNorm running statistics
            are set from one train-mode pass over them (data-dependent init), so the weights vary
            over the surface instead of putting every vertex on the same part.
        decoder_scale: scales the decoder's last layer: part transforms stay near the identity
            (a random decoder otherwise throws parts many heights away).
    """
    from sfpt_warp.batch import collate_meshes
    from sfpt_warp.model import MaskedBatchNorm

    torch.manual_seed(seed)
    m = SFPT().eval()
    with torch.no_grad():
        m.decoder.net[-1].weight.mul_(decoder_scale)
        if sharpen:
            m.skinning.head.weight.mul_(sharpen)
            m.skinning.head.bias.mul_(sharpen)
        if calibrate:
            norms = [x for x in m.modules() if isinstance(x, MaskedBatchNorm)]
            for x in norms:
                x.momentum = 1.0
            mb = collate_meshes(list(calibrate))
            m.train()
            m.encoder(mb, m.skinning(mb)[2])
            m.eval()
            for x in norms:
                x.momentum = 0.1
    return m


def save_weights(model: SFPT, path) -> str:
    save_tensors(path, model.state_dict())
    return str(path)


def low_res(rest: np.ndarray, frames: list[np.ndarray], faces: np.ndarray, max_faces: int):
    """Decimate a rest mesh and move posed frames of it onto the small mesh (closest points)."""
    lv, lf = decimate(rest, faces, max_faces)
    m = build_map_back(lv, rest, faces)
    return lv, lf, [np.asarray(m.apply_positions(f), dtype=np.float64) for f in frames]


@functools.lru_cache(maxsize=None)
def anny_characters(max_faces: int = 600):
    """(source rest, source posed, target rest, faces), +Y up, +Z front, metres, small meshes.

    Source: anny body 3 in the A-pose, posed = the same body with T-pose arms, straight elbows
    and legs apart. Target: stylised body 5 (another shape), at rest. Both carried to
    ``max_faces`` faces with one shared topology per character.
    """
    import pytest

    pytest.importorskip("anny")
    from sfpt_warp.data import anny_bodies as ab
    from sfpt_warp.data.anny_pairs import pose_parameters

    model = ab.load_anny()

    def mesh(body):
        rest = ab.rest_models([body], model)
        rot = ab.rest_pose_rotations([body], rest["rest_bone_heads"], rest["rest_bone_tails"], model)
        v, _ = ab.skin(model, rest, pose_parameters([body], rot, None, rest, model))
        return ab.anny_to_network(v[0]).detach().cpu().numpy().astype(np.float64)

    faces = model.faces.detach().cpu().numpy().astype(np.int64)
    b = ab.sample_body(3, rest_variation=False)
    src_rest = mesh(b)
    src_posed = mesh(dataclasses.replace(b, arm_raise=1.0, elbow_straighten=1.0, leg_spread=0.3))
    tgt = mesh(ab.sample_body(5, stylize=1.0, rest_variation=False))
    sv, sf, (sp,) = low_res(src_rest, [src_posed], faces, max_faces)
    tv, tf, _ = low_res(tgt, [], faces, max_faces)
    return sv, sp, sf, tv, tf


def blob(subdivisions: int = 2, bend: float = 0.0):
    """A tiny upright figure: an icosphere stretched to 2 units tall (Y), 0.8 wide (X), 0.5 deep
    (Z); ``bend`` radians rotates its upper half about the Z axis (a 'pose' of the same mesh).
    Returns (vertices (N, 3) float64, faces (F, 3) int64)."""
    import trimesh

    s = trimesh.creation.icosphere(subdivisions)
    v = np.asarray(s.vertices, dtype=np.float64) * np.array([0.4, 1.0, 0.25])
    if bend:
        c, sn = np.cos(bend), np.sin(bend)
        R = np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]])
        up = v[:, 1] > 0.2
        v[up] = (v[up] - [0, 0.2, 0]) @ R.T + [0, 0.2, 0]
    return v, np.asarray(s.faces, dtype=np.int64)


def write_obj(path, vertices, faces, polygons=None) -> str:
    """A plain OBJ (1-based); ``polygons`` (list of index lists) replaces ``faces`` when given."""
    with open(path, "w") as fh:
        for a, b, c in np.asarray(vertices, dtype=np.float64).tolist():
            fh.write(f"v {a!r} {b!r} {c!r}\n")
        for poly in (polygons if polygons is not None else np.asarray(faces)):
            fh.write("f " + " ".join(str(int(i) + 1) for i in poly) + "\n")
    return str(path)
