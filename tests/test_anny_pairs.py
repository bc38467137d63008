"""anny bodies, motion bank and pair sampler: determinism, stylisation, normalisation, pairing."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from sfpt_warp.errors import InputError

pytest.importorskip("anny")

from sfpt_warp.data import anny_bodies as ab  # noqa: E402
from sfpt_warp.data.anny_pairs import AnnyPairSampler, PoseRef, pose_parameters  # noqa: E402
from sfpt_warp.data.motion_bank import MotionBank, clip_content_style, list_clips  # noqa: E402

CLIPS = ["bandai-namco/dataset-1/dataset-1_bow_active_001", "cmu/131_02"]


@pytest.fixture(scope="module")
def model():
    return ab.load_anny()


@pytest.fixture(scope="module")
def bank(shared_dir, model):
    return MotionBank.from_bvh(shared_dir / "data" / "motion", CLIPS, model, progress=False)


# ---------------------------------------------------------------------------------------------
def test_body_sampler_is_deterministic_by_seed():
    a, b, c = ab.sample_body(7, stylize=0.5), ab.sample_body(7, stylize=0.5), ab.sample_body(8, stylize=0.5)
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        assert np.array_equal(x, y) if isinstance(x, np.ndarray) else x == y
    assert not np.array_equal(a.phenotype, c.phenotype)
    bodies = ab.sample_bodies(range(300), stylize=0.0)
    ph = np.stack([x.phenotype for x in bodies])
    assert ph[:, 1].min() < 0.0 and ph[:, 1].max() > 0.9          # newborn .. old
    assert (ph[:, [0, 2, 3, 4, 5]] >= 0).all() and (ph[:, [0, 2, 3, 4, 5]] <= 1).all()
    assert all(x.head_scale == 1.0 and not x.stylized for x in bodies)
    styl = ab.sample_bodies(range(100), stylize=1.0)
    assert np.mean([x.head_scale != 1 or x.arm_length != 1 or x.leg_length != 1 for x in styl]) > 0.9
    assert max(x.head_scale for x in styl) > 1.8
    raise_ = [x.arm_raise for x in bodies]
    assert min(raise_) < 0.0 and max(raise_) > 0.95               # below A-pose .. T-pose
    with pytest.raises(InputError):
        ab.sample_body(-1)


def _rest_mesh(model, body):
    rest = ab.rest_models([body], model)
    rot = ab.rest_pose_rotations([body], rest["rest_bone_heads"], rest["rest_bone_tails"], model)
    pose = pose_parameters([body], rot, None, rest, model)
    verts, bone_poses = ab.skin(model, rest, pose)
    return verts[0], bone_poses[0]


@torch.no_grad()
def test_stylization_visibly_changes_proportions(model):
    labels, names = ab.part_labels(model)
    base = dataclasses.replace(ab.sample_body(3, stylize=0.0, rest_variation=False))
    big_head = dataclasses.replace(base, head_scale=2.0)
    long_arms = dataclasses.replace(base, arm_length=1.5)
    v0, b0 = _rest_mesh(model, base)
    v1, _ = _rest_mesh(model, big_head)
    v2, b2 = _rest_mesh(model, long_arms)
    head = torch.from_numpy(labels == names.index("Head"))
    ext0 = v0[head].amax(0) - v0[head].amin(0)
    ext1 = v1[head].amax(0) - v1[head].amin(0)
    assert 1.7 < (ext1 / ext0).mean() < 2.1
    feet = torch.from_numpy(labels == names.index("LeftFoot"))
    torch.testing.assert_close(v1[feet], v0[feet])               # the rest of the body is unchanged
    # arm: shoulder joint → wrist distance ×1.5 (upper and fore arm each scaled along their length)
    arm, hand = names.index("LeftArm"), names.index("LeftHand")
    d0 = (b0[hand, :3, 3] - b0[arm, :3, 3]).norm()
    d2 = (b2[hand, :3, 3] - b2[arm, :3, 3]).norm()
    assert abs(d2 / d0 - 1.5) < 0.02


def test_labels_cover_the_rig(model):
    labels, names = ab.part_labels(model, merge_fingers=False)
    assert labels.shape == (1229,) and len(names) == 31
    assert len(np.unique(labels)) == 31
    merged, _ = ab.part_labels(model, merge_fingers=True)
    assert len(np.unique(merged)) == 25
    assert names.index("LThumb") not in merged


# ---------------------------------------------------------------------------------------------
@pytest.mark.shared
def test_sampler_shapes_and_normalisation(bank, device):
    model = ab.load_anny(device)
    sampler = AnnyPairSampler(bank, range(50), stylize=0.5, model=model, seed=1)
    pairs = sampler.sample(6)
    assert len(pairs) == 6
    for p in pairs:
        assert p.paired and p.src.name != p.tgt.name
        for ch, posed in ((p.src, p.src_posed), (p.tgt, p.tgt_posed)):
            assert ch.rest.shape == (1229, 3) and posed.shape == (1229, 3)
            assert ch.rest.dtype == np.float32 and posed.dtype == np.float32
            assert ch.faces.shape == (2454, 3) and ch.faces.max() == 1228
            assert ch.labels.shape == (1229,) and len(ch.label_names) == 31
            lo, hi = ch.rest.min(0), ch.rest.max(0)
            np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-5)
            assert abs((hi - lo)[1] - 1.0) < 1e-5                  # height 1
            assert np.isfinite(posed).all() and np.abs(posed).max() < 1.5
            assert not np.allclose(posed, ch.rest, atol=1e-3)
        # +Z front: the nose / toes side; +Y up: head above feet
        head = p.src.labels == p.src.label_names.index("Head")
        foot = p.src.labels == p.src.label_names.index("LeftFoot")
        assert p.src.rest[head, 1].mean() > 0.3 > -0.3 > p.src.rest[foot, 1].mean()
        assert p.src.rest[p.src.labels == p.src.label_names.index("LeftToeBase"), 2].mean() > 0
        assert p.meta["clip"] in CLIPS


@pytest.mark.shared
@torch.no_grad()
def test_pairing_same_pose_on_both_characters(bank, model):
    sampler = AnnyPairSampler(bank, range(20), stylize=0.0, model=model)
    src, tgt = [1, 2, 3], [4, 5, 6]
    poses = [PoseRef(CLIPS[0], 40), PoseRef(CLIPS[1], 100), PoseRef(CLIPS[1], 7)]
    bodies = sampler.bodies(src + tgt)
    _, _, extra = sampler.meshes(bodies, poses * 2)
    # same world rotation of every bone from the A-pose rest on source and target
    W = extra["bone_poses"][..., :3, :3]
    R0 = extra["rest"]["rest_bone_poses"][..., :3, :3]
    A = W @ R0.transpose(-1, -2)
    torch.testing.assert_close(A[:3], A[3:], atol=1e-5, rtol=0)
    # the target's ground truth = anny's own forward with the same pose parameters
    pairs = sampler.generate(src, tgt, poses)
    ph, lc = ab.body_inputs(bodies[3:], model)
    rest = ab.rest_models(bodies[3:], model)
    rest_rot = ab.rest_pose_rotations(bodies[3:], rest["rest_bone_heads"], rest["rest_bone_tails"], model)
    p_rest = pose_parameters(bodies[3:], rest_rot, None, rest, model)
    p_pose = extra["pose"][3:]
    for P, attr in ((p_rest, "rest"), (p_pose, "posed")):
        v = model(pose_parameters=P, phenotype_kwargs=ph, local_changes_kwargs=lc,
                  pose_parameterization="local-ref")["vertices"]
        v = ab.anny_to_network(v)
        if attr == "rest":
            centre, height = ab.normalisation(v)
        got = np.stack([p.tgt.rest if attr == "rest" else p.tgt_posed for p in pairs])
        np.testing.assert_allclose(got, ((v - centre) / height).numpy(), atol=2e-5)
    # and the source got the same rotations (its pose parameters differ only by the root height)
    torch.testing.assert_close(extra["pose"][:3, 1:, :3, :3], extra["pose"][3:, 1:, :3, :3])


@pytest.mark.shared
def test_stylized_pairs_and_unpaired(bank, model):
    sampler = AnnyPairSampler(bank, range(30), stylize=0.0, stylized_seeds=range(1000, 1010),
                              stylized_fraction=1.0, paired=False, model=model, seed=3)
    pairs = sampler.sample(3)
    assert all(not p.paired and p.tgt_posed is None for p in pairs)
    assert all(p.meta["src_body"]["stylized"] and p.meta["tgt_body"]["stylized"] for p in pairs)
    assert all(1000 <= p.meta["src_body"]["seed"] < 1010 and p.src.name.startswith("anny/stylized/") for p in pairs)
    mixed = AnnyPairSampler(bank, range(30), stylize=0.0, stylized_seeds=range(1000, 1010), model=model)
    kinds = [p.meta["src_body"]["stylized"] for p in mixed.sample(12)]
    assert any(kinds) and not all(kinds)
    with pytest.raises(InputError):
        AnnyPairSampler(bank, [1], model=model)
    with pytest.raises(InputError):
        AnnyPairSampler(bank, range(5), clips=["nope"], model=model)


# ---------------------------------------------------------------------------------------------
@pytest.mark.shared
def test_motion_bank_roundtrip(bank, tmp_path, shared_dir):
    path = tmp_path / "new" / "bank.safetensors"  # a folder that does not exist yet is made
    size = bank.save(path)
    assert 0 < size < 200_000
    back = MotionBank.load(path)
    assert back.names == bank.names and back.bone_names == bank.bone_names
    for a, b in zip(bank.clips, back.clips):
        assert a.fps == b.fps and abs(a.fps - 30.0) < 1e-3
        # float16 quaternions: < 0.002 in matrix entries (≈ 0.1°)
        assert (a.rotations - b.rotations).abs().max() < 2e-3
        torch.testing.assert_close(a.root, b.root)
    (tmp_path / "bad.safetensors").write_bytes(b"not a file")
    with pytest.raises(InputError, match="bad.safetensors"):
        MotionBank.load(tmp_path / "bad.safetensors")
    names = list_clips(shared_dir / "data" / "motion")
    assert len(names) == 388 and set(CLIPS) <= set(names)
    assert clip_content_style(CLIPS[0]) == ("bow", "active")
