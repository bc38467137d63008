"""Topology augmentation: re-meshed characters carry rest, posed frames and labels correctly."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from sfpt_warp.data.remesh import RemeshConfig, remesh_character, remesh_sample
from sfpt_warp.data.sample import Character, PairSample
from sfpt_warp.mesh.decimate import closest_triangles


def _char(subdiv: int = 3) -> Character:
    m = trimesh.creation.capsule(height=1.0, radius=0.3, count=[16, 16])
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    return Character("capsule", v.astype(np.float32), f.astype(np.int64), labels=(v[:, 2] > 0).astype(np.int64))


def _rigid(x: np.ndarray) -> np.ndarray:
    a = 0.7
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
    return x @ R.T + np.array([0.1, -0.2, 0.3])


def _bend(x: np.ndarray) -> np.ndarray:
    y = x.copy()
    top = x[:, 2] > 0
    a = 0.6 * x[top, 2]  # bend the upper half about the y axis, more towards the tip
    y[top, 0] = x[top, 0] * np.cos(a) + x[top, 2] * np.sin(a)
    y[top, 2] = -x[top, 0] * np.sin(a) + x[top, 2] * np.cos(a)
    return y


@pytest.mark.parametrize("subdivide", [0.0, 1.0])
def test_rigid_pose_is_carried_exactly_and_topology_changes(subdivide):
    ch = _char()
    cfg = RemeshConfig(probability=1.0, subdivide=subdivide, faces_fraction=(0.4, 0.6), max_faces=5000)
    new, (posed,) = remesh_character(ch, [_rigid(ch.rest.astype(np.float64))], np.random.default_rng(0), cfg)
    assert len(new.faces) <= 0.6 * len(ch.faces) * (4 if subdivide else 1) + 1
    assert len(new.rest) != len(ch.rest) and new.labels.shape == (len(new.rest),)
    np.testing.assert_allclose(posed, _rigid(new.rest.astype(np.float64)), atol=2e-6)
    # the new rest vertices lie on (or within a hair of) the original surface
    _, _, d = closest_triangles(new.rest.astype(np.float64), ch.rest.astype(np.float64), ch.faces)
    assert d.max() < 0.02


def test_deformed_pose_lands_on_the_deformed_surface_and_labels_follow_position():
    ch = _char()
    posed_orig = _bend(ch.rest.astype(np.float64))
    new, (posed,) = remesh_character(ch, [posed_orig], np.random.default_rng(1),
                                     RemeshConfig(probability=1.0, subdivide=1.0))
    _, _, d = closest_triangles(posed.astype(np.float64), posed_orig, ch.faces)
    assert d.max() < 0.02 and np.median(d) < 2e-3
    # labels = the side of z = 0 (the original labelling), except within one ring of the border
    z = new.rest[:, 2]
    far = np.abs(z) > 0.15
    assert np.array_equal(new.labels[far], (z[far] > 0).astype(np.int64))


def test_remesh_sample_is_deterministic_and_respects_probability():
    ch = _char()
    s = PairSample(ch, _rigid(ch.rest), ch, _bend(ch.rest), meta={})
    cfg = RemeshConfig(probability=1.0)
    a = remesh_sample(s, np.random.default_rng(5), cfg)
    b = remesh_sample(s, np.random.default_rng(5), cfg)
    assert a.meta["remeshed"] and a.src.name.endswith("+remesh")
    assert np.array_equal(a.src.rest, b.src.rest) and np.array_equal(a.tgt_posed, b.tgt_posed)
    assert a.tgt_posed.shape == a.tgt.rest.shape and a.src_posed.shape == a.src.rest.shape
    assert remesh_sample(s, np.random.default_rng(5), RemeshConfig(probability=0.0)) is s
    unpaired = PairSample(ch, _rigid(ch.rest), ch, None, meta={})
    assert remesh_sample(unpaired, np.random.default_rng(5), cfg).tgt_posed is None


def test_templates_apply_to_any_body_of_the_topology_exactly_and_fall_back_otherwise():
    from sfpt_warp.data.remesh import apply_template, build_templates

    ch = _char()
    cfg = RemeshConfig(probability=1.0, templates=3)
    tpls = build_templates(ch.rest, ch.faces, 3, seed=7, cfg=cfg)
    again = build_templates(ch.rest, ch.faces, 3, seed=7, cfg=cfg)
    assert len(tpls) == 3 and all(np.array_equal(a.map.bary, b.map.bary) for a, b in zip(tpls, again))
    # another body of the same topology: a bent, stretched capsule
    other = Character("other", (_bend(ch.rest.astype(np.float64)) * [1.0, 1.3, 0.8]).astype(np.float32),
                      ch.faces, labels=ch.labels)
    assert tpls[0].fits(other)
    new, (posed,) = apply_template(tpls[0], other, [_rigid(other.rest.astype(np.float64))])
    _, _, d = closest_triangles(new.rest.astype(np.float64), other.rest.astype(np.float64), ch.faces)
    assert d.max() < 1e-5  # on the body's own surface
    np.testing.assert_allclose(posed, _rigid(new.rest.astype(np.float64)), atol=2e-6)
    assert len(new.faces) == len(tpls[0].faces) and new.labels.shape == (len(new.rest),)
    # a character of another topology is re-meshed directly
    sphere = trimesh.creation.icosphere(3)
    alien = Character("sphere", np.asarray(sphere.vertices, np.float32), np.asarray(sphere.faces), labels=None)
    assert not tpls[0].fits(alien)
    s = remesh_sample(PairSample(alien, alien.rest, other, None, meta={}), np.random.default_rng(1), cfg, tpls)
    assert s.src.name.endswith("+remesh") and s.tgt.name.endswith("+remesh")
    assert any(np.array_equal(s.tgt.faces, t.faces) for t in tpls)
