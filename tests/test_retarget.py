"""Retargeting onto anny's cmu_mb rig: posed bone directions match the clips' (anny's own FK)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sfpt_warp.errors import InputError
from sfpt_warp.rig.bvh import parse_bvh, read_bvh
from sfpt_warp.rig.retarget import ANNY_CMU_BONES, mapped_source_directions, retarget, world_rotations

pytest.importorskip("anny")

CLIPS = ["cmu/01_01.bvh", "cmu/131_02.bvh",
         "bandai-namco/dataset-1/dataset-1_bow_active_001.bvh",
         "bandai-namco/dataset-2/dataset-2_raise-up-left-hand_normal_001.bvh"]


@pytest.fixture(scope="module")
def model():
    from sfpt_warp.data.anny_bodies import load_anny

    return load_anny(dtype=torch.float64)


@pytest.fixture(scope="module")
def rest(model):
    out = model(return_bone_ends=True)
    return out["rest_bone_heads"][0].numpy(), out["rest_bone_tails"][0].numpy()


def _pose(model, r, heads):
    F = r.rotations.shape[0]
    P = np.zeros((F, len(ANNY_CMU_BONES), 4, 4))
    P[..., :3, :3] = r.rotations
    P[..., 3, 3] = 1.0
    P[:, 0, :3, 3] = heads[0]
    with torch.no_grad():
        return model(pose_parameters=torch.from_numpy(P), pose_parameterization="local-ref", return_bone_ends=True)


def test_model_is_the_cmu_mb_rig(model):
    assert list(model.bone_labels) == ANNY_CMU_BONES
    assert model.template_vertices.shape[0] == 1229


@pytest.mark.shared
@pytest.mark.parametrize("rel", CLIPS)
def test_bone_directions_match_the_clip(shared_dir, model, rest, rel):
    clip = read_bvh(shared_dir / "data" / "motion" / rel)
    clip = clip.frames(0, None, max(1, clip.n_frames // 40))     # ~40 frames over the clip
    r = retarget(clip, *rest, model.bone_parents)
    R = r.rotations
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
    out = _pose(model, r, rest[0])
    d = (out["bone_tails"] - out["bone_heads"]).numpy()
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    src = mapped_source_directions(clip)
    assert len(src) >= 24
    for bone, v in src.items():
        cos = np.sum(d[:, ANNY_CMU_BONES.index(bone)] * v, -1)
        assert cos.min() > 0.99, (bone, cos.min())
    # bones without a source follow their parent rigidly (D = I)
    for c, name in enumerate(ANNY_CMU_BONES):
        if name not in src and c > 0:
            np.testing.assert_allclose(R[:, c], np.broadcast_to(np.eye(3), R[:, c].shape), atol=1e-12)
    # the world rotations composed from D are anny's own (bone poses vs rest poses)
    A = world_rotations(R, model.bone_parents)
    W = out["bone_poses"][..., :3, :3].numpy()
    R0 = out["rest_bone_poses"][0, :, :3, :3].numpy()
    np.testing.assert_allclose(W, A @ R0, atol=1e-9)


@pytest.mark.shared
def test_bandai_standing_frame_looks_right(shared_dir, model, rest):
    """Frame 0 of a bow: upright, facing anny's front (−Y), left limbs at +X, hands below shoulders."""
    clip = read_bvh(shared_dir / "data/motion/bandai-namco/dataset-1/dataset-1_bow_active_001.bvh").frames(0, 1)
    r = retarget(clip, *rest, model.bone_parents)
    h = _pose(model, r, rest[0])["bone_heads"][0].numpy()
    z = {n: h[ANNY_CMU_BONES.index(n), 2] for n in ("Head", "Spine1", "Hips", "LeftLeg", "LeftFoot")}
    assert z["Head"] > z["Spine1"] > z["Hips"] > z["LeftLeg"] > z["LeftFoot"]
    b = {n: h[ANNY_CMU_BONES.index(n)] for n in ANNY_CMU_BONES}
    assert b["LeftHand"][0] > 0.1 and b["RightHand"][0] < -0.1
    assert b["LeftUpLeg"][0] > 0 > b["RightUpLeg"][0]
    assert b["LeftHand"][2] < b["LeftArm"][2] and b["RightHand"][2] < b["RightArm"][2]
    assert b["LeftToeBase"][1] < b["LeftFoot"][1]        # toes in front of the ankle: facing −Y
    # the standing hips are at about the rest height (root height ~ 0 leg lengths)
    assert abs(r.root_height[0]) < 0.1


def test_unknown_skeleton_is_an_input_error(model, rest):
    tiny = "HIERARCHY\nROOT Pelvis\n{\nOFFSET 0 0 0\nCHANNELS 3 Xposition Yposition Zposition\n}\nMOTION\nFrames: 1\nFrame Time: 0.1\n0 0 0\n"
    with pytest.raises(InputError, match="unknown skeleton"):
        retarget(parse_bvh(tiny, source="tiny.bvh"), *rest, model.bone_parents)
