"""Padded collation: MeshBatch, the EdgeConv graph, torch normals, PairBatch, input errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from sfpt_warp.batch import (collate_characters, collate_frames, collate_meshes, collate_pairs,
                             vertex_normals_torch)
from sfpt_warp.data.sample import Character, PairSample
from sfpt_warp.errors import InputError
from sfpt_warp.mesh.topology import unique_edges, vertex_normals


def _mesh(m: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(m.vertices, np.float32)
    v = v - (v.max(0) + v.min(0)) / 2
    return v / (v[:, 1].max() - v[:, 1].min()), np.asarray(m.faces, np.int64)


def _char(name, m, labelled=True) -> Character:
    v, f = _mesh(m)
    labels = np.clip(((v[:, 1] + 0.5) * 3).astype(np.int64), 0, 2) if labelled else None
    return Character(name, v, f, labels=labels)


MESHES = [_mesh(trimesh.creation.icosphere(1)), _mesh(trimesh.creation.cylinder(0.3, 1.0, sections=8))]


def test_collate_meshes_pads_with_counts(device):
    mb = collate_meshes(MESHES, device)
    assert mb.verts.shape == (2, 42, 3) and mb.verts.device.type == device
    assert mb.n_verts.tolist() == [42, 18] and mb.n_verts.dtype == torch.int32
    assert mb.mask.sum(1).tolist() == [42, 18]
    for b, (v, f) in enumerate(MESHES):
        n, e = len(v), unique_edges(f)
        np.testing.assert_array_equal(mb.verts[b, :n].cpu().numpy(), v)
        np.testing.assert_allclose(mb.normals[b, :n].cpu().numpy(), vertex_normals(v, f), atol=1e-6)
        assert mb.n_edges[b] == len(e) and mb.n_faces[b] == len(f)
        np.testing.assert_array_equal(mb.edges[b, : len(e)].cpu().numpy(), e)
        assert mb.edges.dtype == torch.int64
        assert torch.all(mb.verts[b, n:] == 0) and torch.all(mb.normals[b, n:] == 0)
        assert torch.all(mb.edges[b, len(e):] == 0) and torch.all(mb.faces[b, len(f):] == 0)


def test_graph_is_both_directions_plus_self_loops():
    mb = collate_meshes(MESHES)
    N = mb.max_verts
    pairs = set(zip(mb.nbr_dst.tolist(), mb.nbr_src.tolist()))
    assert len(pairs) == len(mb.nbr_dst)  # no duplicates
    expected = set()
    for b, (v, f) in enumerate(MESHES):
        for i, j in unique_edges(f):
            expected |= {(b * N + i, b * N + j), (b * N + j, b * N + i)}
        expected |= {(b * N + i, b * N + i) for i in range(len(v))}
    assert pairs == expected


def test_collate_frames_equals_collating_each_frame(device):
    """B posed frames on the rest mesh's graph = collate_meshes of the B frames, tensor for tensor."""
    v, f = MESHES[0]
    rng = np.random.default_rng(0)
    frames = [v + 0.05 * rng.standard_normal(v.shape).astype(np.float32) for _ in range(3)]
    rest = collate_meshes([(v, f)], device)
    got, ref = collate_frames(rest, frames, f), collate_meshes([(p, f) for p in frames], device)
    for k in ref.__dataclass_fields__:
        a, b = getattr(got, k), getattr(ref, k)
        assert a.dtype == b.dtype and a.device == b.device, k
        assert torch.equal(a, b), k


def test_stack_meshes_equals_collating_together(device):
    """One-mesh batches stacked on the device = collate_meshes of the meshes together."""
    from sfpt_warp.batch import stack_meshes

    ref = collate_meshes(MESHES, device)
    got = stack_meshes([collate_meshes([m], device) for m in MESHES])
    for k in ref.__dataclass_fields__:
        a, b = getattr(got, k), getattr(ref, k)
        assert a.dtype == b.dtype and a.device == b.device, k
        assert torch.equal(a, b), k
    with pytest.raises(InputError, match="one mesh each"):
        stack_meshes([ref])


def test_collate_frames_rejects_bad_frames():
    v, f = MESHES[1]
    rest = collate_meshes([(v, f)])
    with pytest.raises(InputError, match=r"posed source: expected \(18, 3\)"):
        collate_frames(rest, [v[:-1]], f, "posed source")
    bad = v.copy()
    bad[3, 1] = np.nan
    with pytest.raises(InputError, match="posed source 1: vertices contain NaN"):
        collate_frames(rest, [v, bad], f, "posed source")
    with pytest.raises(InputError, match="one mesh"):
        collate_frames(collate_meshes(MESHES), [v], f)
    with pytest.raises(InputError, match="no posed frames"):
        collate_frames(rest, [], f)


def test_torch_normals_match_numpy_and_have_gradients():
    mb = collate_meshes(MESHES)
    n = vertex_normals_torch(mb.verts, mb.faces)
    torch.testing.assert_close(n, mb.normals, atol=1e-6, rtol=0)
    v = (mb.verts * 1.3).requires_grad_(True)
    moved = mb.with_verts(v)
    for b, (vv, f) in enumerate(MESHES):
        np.testing.assert_allclose(moved.normals[b, : len(vv)].detach().numpy(), vertex_normals(vv * 1.3, f), atol=1e-6)
    (moved.normals * torch.randn_like(moved.normals)).sum().backward()
    assert torch.isfinite(v.grad).all() and v.grad.abs().sum() > 0
    assert moved.nbr_dst is mb.nbr_dst  # topology shared, not rebuilt


def test_collate_pairs_labels_confidence_and_pairing(device):
    a = _char("ico", trimesh.creation.icosphere(1))
    c = _char("cyl", trimesh.creation.cylinder(0.3, 1.0, sections=8), labelled=False)
    conf = np.linspace(0.5, 1.0, len(a.rest)).astype(np.float32)
    a.label_confidence = conf  # optional per-vertex confidence (max GT skin weight)
    posed = a.rest * np.float32(1.2)
    batch = collate_pairs([PairSample(a, posed, c, c.rest + 0.5), PairSample(c, c.rest, a, None)], device)
    assert batch.paired.tolist() == [True, False]
    assert batch.src_rest.max_verts == 42 and batch.tgt_rest.max_verts == 42
    np.testing.assert_allclose(batch.src_posed.verts[0].cpu().numpy(), posed)
    np.testing.assert_allclose(batch.src_posed.normals[0].cpu().numpy(), vertex_normals(posed, a.faces), atol=1e-6)
    assert batch.src_posed.nbr_dst is batch.src_rest.nbr_dst
    np.testing.assert_allclose(batch.tgt_posed[0, :18].cpu().numpy(), c.rest + 0.5)
    assert torch.all(batch.tgt_posed[1] == 0)
    np.testing.assert_array_equal(batch.src_labels[0].cpu().numpy(), a.labels)
    assert torch.all(batch.src_labels[1] == -1) and torch.all(batch.src_conf[1] == 0)  # unrigged + padding
    np.testing.assert_allclose(batch.src_conf[0].cpu().numpy(), conf)
    np.testing.assert_array_equal(batch.tgt_labels[1].cpu().numpy(), a.labels)
    np.testing.assert_allclose(batch.tgt_conf[1].cpu().numpy(), conf)
    assert torch.all(batch.tgt_labels[0, 18:] == -1)  # padding of the 18-vertex target
    _, labels, hard_conf = collate_characters([_char("ico", trimesh.creation.icosphere(1))])
    assert torch.all(hard_conf[labels >= 0] == 1)  # hard labels: confidence 1
    moved = batch.to("cpu")
    assert moved.src_rest.verts.device.type == "cpu" and moved.names == batch.names


@pytest.mark.parametrize("problem", ["nan", "posed_shape", "face_range", "labels", "empty", "tgt_shape"])
def test_bad_input_raises_input_error_naming_the_character(problem):
    a = _char("ico", trimesh.creation.icosphere(1))
    b = _char("cyl", trimesh.creation.cylinder(0.3, 1.0, sections=8))
    posed, tgt_posed = a.rest.copy(), None
    if problem == "nan":
        a.rest = a.rest.copy()
        a.rest[3, 1] = np.nan
    elif problem == "posed_shape":
        posed = posed[:-1]
    elif problem == "face_range":
        a.faces = a.faces.copy()
        a.faces[0, 0] = 42
    elif problem == "labels":
        a.labels = a.labels[:-2]
    elif problem == "tgt_shape":
        tgt_posed = np.zeros((5, 3), np.float32)
    samples = [] if problem == "empty" else [PairSample(a, posed, b, tgt_posed)]
    with pytest.raises(InputError) as err:
        collate_pairs(samples)
    if problem in ("nan", "posed_shape", "face_range", "labels"):
        assert "ico" in str(err.value)
    if problem == "tgt_shape":
        assert "cyl" in str(err.value)
