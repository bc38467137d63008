"""Character catalogue, loading into network space and ground-truth pairs (needs ../shared)."""

from __future__ import annotations

import numpy as np
import pytest

from sfpt_warp.data import characters as C
from sfpt_warp.data.sample import Character, PairSample
from sfpt_warp.errors import InputError


def test_catalogue_is_consistent():
    files = C.all_files()
    assert len(files) == len(set(files)) == 51
    counts = C.character_counts()
    assert counts["groups"] == 14 and counts["characters"] == 51
    for p in C.gt_pairs():
        g = C.group_of(p.a)
        assert p.b in g.files and p.a != p.b and p.match in ("exact", "near")
        assert p.clips_from is None or p.clips_from in g.files
    with pytest.raises(InputError, match="unknown character group"):
        C.get_group("nope")


@pytest.mark.shared
def test_catalogue_matches_the_folder(shared_dir):
    root = C.characters_dir(shared_dir)
    on_disk = sorted(str(p.relative_to(root)) for p in root.rglob("*.gl*"))
    listed = sorted(C.all_files() + [f for g in C.GROUPS for f in g.clip_files])
    assert on_disk == listed


def _bind_relative_rotations(rig, clip, t):
    """{joint name: (3, 3) rotation of G_j(t) G_bind_j^-1} (scale removed)."""
    g = rig.joint_world_matrices(clip, t) @ np.linalg.inv(rig.bind_matrices)
    out = {}
    for name, m in zip(rig.joint_names, g):
        r = m[:3, :3] / np.linalg.norm(m[:3, :3], axis=0)
        out[name] = r
    return out


def _angles_deg(a: dict, b: dict) -> np.ndarray:
    names = sorted(set(a) & set(b))
    cos = [(np.trace(a[n].T @ b[n]) - 1) / 2 for n in names]
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


@pytest.mark.shared
def test_pairs_pose_both_characters_alike(shared_dir):
    """Ground truth = the same motion: bind-relative joint rotations agree by joint name."""
    sd = str(shared_dir)
    cases = {  # pair -> bound on the median angle (deg)
        C.gt_pairs(["kaykit_adventurers"])[0]: 1e-3,  # exact, own identical clips
        # Bull = Cow, exact: their bind poses sit 0.33 deg apart in world (the root's stored
        # TRS places the bind), a uniform offset on every joint
        C.gt_pairs(["quaternius/animals"])[0]: 0.5,
        C.gt_pairs(["quaternius/cyberpunk"])[0]: 1e-3,  # exact by copying
        next(p for p in C.gt_pairs(["quaternius/animals"]) if p.clips_from): 0.5,  # copied: same deltas
        # near, male / female both from the 37-clip file: bind-local frames differ by a few
        # degrees (MANIFEST.md), so bind-relative *local* copying leaves ~3 deg in world
        C.gt_pairs(["mesh2motion/human"])[2]: 5.0,
    }
    for pair, bound in cases.items():
        clip = C.pair_clips(pair, sd)[0]
        t0, t1 = C.clip_time_range(pair, clip, sd)
        t = 0.6 * t0 + 0.4 * t1
        ra, rb = (C.load_rig(f, sd) for f in (pair.a, pair.b))
        ca = C._clip_for(pair, C.PreparedCharacter(pair.a, "", ra, None, None, None), clip, sd)
        cb = C._clip_for(pair, C.PreparedCharacter(pair.b, "", rb, None, None, None), clip, sd)
        ang = _angles_deg(_bind_relative_rotations(ra, ca, t), _bind_relative_rotations(rb, cb, t))
        assert np.median(ang) < bound, (pair, clip, np.median(ang))
        # and the motion is not trivial
        moved = _angles_deg(_bind_relative_rotations(ra, ca, t), {n: np.eye(3) for n in ra.joint_names})
        assert moved.max() > 5.0


@pytest.mark.shared
def test_pair_sample_in_network_space(shared_dir):
    pair = C.gt_pairs(["quaternius/animals"])[0]  # Bull / Cow: small, no decimation needed
    clip = "Walk" if "Walk" in C.pair_clips(pair, shared_dir) else C.pair_clips(pair, shared_dir)[0]
    s = C.pair_sample(pair, clip, 0.3, shared_dir)
    assert isinstance(s, PairSample) and s.paired and s.meta["clip"] == clip
    for ch, posed in ((s.src, s.src_posed), (s.tgt, s.tgt_posed)):
        assert isinstance(ch, Character)
        lo, hi = ch.rest.min(0), ch.rest.max(0)
        np.testing.assert_allclose((lo + hi) / 2, 0, atol=1e-5)  # bbox centre at the origin
        np.testing.assert_allclose(hi[1] - lo[1], 1, atol=1e-5)  # height 1
        assert posed.shape == ch.rest.shape and posed.dtype == np.float32 and np.isfinite(posed).all()
        assert 0.5 < np.ptp(posed[:, 1]) < 2.0
        assert ch.faces.max() < len(ch.rest) and ch.labels.shape == (len(ch.rest),)
        assert ch.labels.min() >= 0 and ch.labels.max() < len(ch.label_names)
    # the posed source equals the rig's own LBS pose brought through the same normalisation
    src = C.load_character(pair.a, shared_dir)
    ref = src.network.to_network(src.rig.pose(clip, 0.3)[src.kept])
    np.testing.assert_allclose(s.src_posed, ref, atol=1e-6)
    # swapping gives the other direction
    s2 = C.pair_sample(pair, clip, 0.3, shared_dir, swap=True)
    np.testing.assert_allclose(s2.src_posed, s.tgt_posed, atol=1e-6)


@pytest.mark.shared
def test_weld_decimate_and_labels(shared_dir):
    # Horse: flat-shaded (every triangle split): welding merges the copies, no decimation
    horse = C.load_character("quaternius/animals/Horse.glb", shared_dir)
    assert len(horse.character.rest) < 0.3 * horse.rig.n_verts
    assert len(horse.character.faces) == len(horse.rig.faces)
    # labels are the argmax joint of the welded vertices' skin weights
    w = horse.rig.weights()[horse.kept][horse.network.weld_first]
    np.testing.assert_array_equal(horse.character.labels, np.argmax(w, axis=1))
    assert len(np.unique(horse.character.labels)) > 30
    # the Fox's display pedestal (no skin, no joint) is not part of the character
    fox = C.load_character("singles/Fox_Classic.glb", shared_dir)
    assert len(fox.kept) == 1728 and fox.rig.n_verts == 6433
    # a character over 5k faces is decimated
    manny = C.load_character("kaykit_mannequin/manny_med_mod.gltf", shared_dir)
    assert len(manny.character.faces) <= C.MAX_FACES < len(manny.rig.faces)
    assert len(np.unique(manny.character.labels)) >= 15


@pytest.mark.shared
def test_rest_only_characters(shared_dir):
    chars = C.rest_characters(["quaternius/dinosaurs"], shared_dir, progress=False)
    assert len(chars) == 6
    for ch in chars:
        assert np.isfinite(ch.rest).all() and abs(np.ptp(ch.rest[:, 1]) - 1) < 1e-5


@pytest.mark.shared
def test_character_pair_source(shared_dir):
    from sfpt_warp.data.sources import make_source
    from sfpt_warp.data.splits import TEST_GROUPS, VAL_GROUPS, get_split

    src = make_source({"kind": "character_pairs", "cross": 0.5, "shared_dir": str(shared_dir)}, "train")
    groups = get_split("train", shared_dir=shared_dir).character_groups
    train_files = set(C.all_files(groups))
    assert train_files.isdisjoint(C.all_files(TEST_GROUPS + VAL_GROUPS))
    # only the train split's characters; every pair in both directions
    assert {f for p, _ in src.self_pairs + src.cross_pairs for f in (p.a, p.b)} <= train_files
    assert len(src.cross_pairs) == 2 * len(C.gt_pairs(groups))
    assert all(p.a == p.b for p, _ in src.self_pairs) and len(src.self_pairs) >= 15
    a = src.sample(6, np.random.default_rng(3))
    b = src.sample_each([np.random.default_rng(3 + i) for i in range(6)])
    c = src.sample(6, np.random.default_rng(3))
    for s, s2 in zip(a, c):  # the same rng state, the same samples
        assert s.meta == s2.meta
        np.testing.assert_array_equal(s.tgt_posed, s2.tgt_posed)
    kinds = set()
    for s in a + b:
        assert s.paired and s.tgt_posed.shape == s.tgt.rest.shape and np.isfinite(s.tgt_posed).all()
        assert s.tgt.labels is not None and s.src.labels is not None
        assert set(s.meta["pair"]) <= train_files and s.tgt.name == s.meta["pair"][1].rsplit(".", 1)[0]
        if s.src.name == s.tgt.name:  # a self pair: the ground truth is the source's own pose
            np.testing.assert_array_equal(s.tgt_posed, s.src_posed)
            kinds.add("self")
        else:
            kinds.add("cross")
    assert kinds == {"self", "cross"}
    only_self = make_source({"kind": "character_pairs", "cross": 0.0, "shared_dir": str(shared_dir)}, "train")
    assert all(s.src.name == s.tgt.name for s in only_self.sample(4, np.random.default_rng(0)))
    with pytest.raises(InputError, match="cross"):
        make_source({"kind": "character_pairs", "cross": 1.5, "shared_dir": str(shared_dir)}, "train")


def test_character_pair_source_needs_the_shared_folder(monkeypatch, tmp_path):
    from sfpt_warp.data.sources import make_source

    monkeypatch.delenv("SFPT_SHARED_DIR", raising=False)
    with pytest.raises(InputError, match="shared data folder"):
        make_source({"kind": "character_pairs"}, "train")
    with pytest.raises(InputError, match="not found"):  # a folder without the data in it
        make_source({"kind": "character_pairs", "shared_dir": str(tmp_path)}, "train")
