"""Whole-pair training augmentations (sfpt_warp.data.augment): the mirror and the turn on hand-made
pairs, the random augment's bounds, determinism and no-op, and the anny source applying it."""

from __future__ import annotations

import numpy as np
import pytest

from sfpt_warp.data.augment import PairAugment, mirror_pair, turn_pair
from sfpt_warp.data.sample import Character, PairSample
from sfpt_warp.errors import InputError


def _pair(paired: bool = True) -> PairSample:
    rng = np.random.default_rng(0)
    src = Character("src", rng.normal(size=(6, 3)).astype(np.float32), np.array([[0, 1, 2], [2, 3, 4]]),
                    labels=np.arange(6))
    tgt = Character("tgt", rng.normal(size=(5, 3)).astype(np.float32), np.array([[0, 1, 2], [1, 3, 4]]))
    gt = rng.normal(size=(5, 3)).astype(np.float32) if paired else None
    return PairSample(src, rng.normal(size=(6, 3)).astype(np.float32), tgt, gt, {"id": 1})


def _meshes(s: PairSample):
    return [s.src.rest, s.src_posed, s.tgt.rest] + ([s.tgt_posed] if s.tgt_posed is not None else [])


def test_mirror_pair_negates_x_everywhere_and_reverses_faces():
    s = _pair()
    m = mirror_pair(s)
    for a, b in zip(_meshes(s), _meshes(m)):
        assert b.dtype == np.float32
        np.testing.assert_array_equal(b, a * [-1, 1, 1])
    assert np.array_equal(m.src.faces, s.src.faces[:, ::-1]) and np.array_equal(m.tgt.faces, s.tgt.faces[:, ::-1])
    assert np.array_equal(m.src.labels, s.src.labels) and m.meta == s.meta
    twice = mirror_pair(m)
    for a, b in zip(_meshes(s), _meshes(twice)):
        np.testing.assert_array_equal(a, b)
    assert mirror_pair(_pair(paired=False)).tgt_posed is None


def test_turn_pair_rotates_about_up():
    s = _pair()
    t = turn_pair(s, 90.0)
    for a, b in zip(_meshes(s), _meshes(t)):  # +Z goes to +X, +X to −Z, heights kept
        np.testing.assert_allclose(b, np.stack([a[:, 2], a[:, 1], -a[:, 0]], 1), atol=1e-6)
    assert np.array_equal(t.src.faces, s.src.faces)  # a rotation keeps the winding
    two = turn_pair(turn_pair(s, 25.0), -40.0)
    for a, b in zip(_meshes(turn_pair(s, -15.0)), _meshes(two)):
        np.testing.assert_allclose(a, b, atol=1e-6)


def test_augment_off_is_a_no_op_and_draws_nothing():
    s = [_pair(), _pair()]
    rng = np.random.default_rng(3)
    state = rng.bit_generator.state
    aug = PairAugment()
    assert not aug.active and aug(s, [rng, rng]) is s and rng.bit_generator.state == state


def test_augment_bounds_and_determinism():
    s = [_pair() for _ in range(40)]
    out = PairAugment(mirror=1.0)(s, [np.random.default_rng(1)] * 40)
    assert all(np.array_equal(o.src.rest, p.src.rest * [-1, 1, 1]) for o, p in zip(out, s))
    aug = PairAugment(mirror=0.5, heading=10.0)
    a, b = aug(s, [np.random.default_rng(7)] * 40), aug(s, [np.random.default_rng(7)] * 40)
    assert all(np.array_equal(x.tgt.rest, y.tgt.rest) for x, y in zip(a, b))  # same generator, same result
    mirrored, angles = 0, []
    for o, p in zip(a, s):
        flip = np.array_equal(o.src.faces, p.src.faces[:, ::-1])
        mirrored += flip
        src = p.src.rest * ([-1, 1, 1] if flip else 1)
        # the turn angle from the first vertex's (x, z) before and after
        before, after = np.arctan2(src[0, 0], src[0, 2]), np.arctan2(o.src.rest[0, 0], o.src.rest[0, 2])
        angles.append(np.degrees((after - before + np.pi) % (2 * np.pi) - np.pi))
        np.testing.assert_allclose(o.src.rest[:, 1], p.src.rest[:, 1], atol=1e-6)  # heights kept
    assert 5 <= mirrored <= 35 and max(abs(x) for x in angles) <= 10.0 + 1e-4 and np.std(angles) > 2.0
    for bad in ({"mirror": 1.5}, {"mirror": -0.1}, {"heading": -1.0}, {"heading": 200.0}):
        with pytest.raises(InputError):
            PairAugment(**bad)


def test_anny_source_mirrors_its_pairs(shared_dir, tmp_path):
    """make_source({"kind": "anny", "mirror": 1}) gives the mirror images of the same pairs."""
    pytest.importorskip("anny")
    from sfpt_warp.data import anny_bodies as ab
    from sfpt_warp.data.motion_bank import MotionBank
    from sfpt_warp.data.sources import make_source

    bank = MotionBank.from_bvh(shared_dir / "data" / "motion", ["cmu/131_02", "cmu/131_03", "cmu/01_01"],
                               ab.load_anny(), progress=False)
    path = tmp_path / "bank.safetensors"
    bank.save(path)
    for split in ("train", "val", "test"):  # whichever split these clips fall in
        try:
            plain = make_source({"kind": "anny", "bank": str(path)}, split, seed=3)
            break
        except InputError:
            continue
    mirror = make_source({"kind": "anny", "bank": str(path), "mirror": 1.0}, split, seed=3)
    a, b = plain.sample(2, np.random.default_rng(5)), mirror.sample(2, np.random.default_rng(5))
    for x, y in zip(a, b):
        for u, v in zip(_meshes(mirror_pair(x)), _meshes(y)):
            np.testing.assert_allclose(u, v, atol=1e-6)
