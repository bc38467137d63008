"""sfpt_warp.piece_smoothing: the predicted weights of meshes in many pieces, smoothed over their
edges and across touching pieces, at inference only; one-piece meshes untouched."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from sfpt_warp.batch import collate_meshes, stack_meshes
from sfpt_warp.piece_smoothing import BRIDGE, ITERATIONS, smooth_piece_weights


def _grid(nx: int, ny: int, origin=(0.0, 0.0, 0.0), h: float = 0.1):
    """A flat nx × ny vertex grid of squares of side h (two triangles each) at ``origin``."""
    xs, ys = np.meshgrid(np.arange(nx) * h, np.arange(ny) * h, indexing="ij")
    v = np.stack([xs.ravel(), ys.ravel(), np.zeros(nx * ny)], 1) + np.asarray(origin)
    idx = np.arange(nx * ny).reshape(nx, ny)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    return v, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def _mesh(pieces):
    """One MeshBatch of several (v, f) pieces."""
    vs, fs, n = [], [], 0
    for v, f in pieces:
        vs.append(v)
        fs.append(f + n)
        n += len(v)
    return collate_meshes([(np.concatenate(vs), np.concatenate(fs))], "cpu")


def _weights(n: int, K: int = 5, seed: int = 0) -> torch.Tensor:
    w = np.random.default_rng(seed).dirichlet(np.ones(K) * 0.3, size=n)
    return torch.as_tensor(w, dtype=torch.float64)[None]


def _reference(W: np.ndarray, v: np.ndarray, f: np.ndarray, labels: np.ndarray, iterations: int, radius: float):
    """Plain numpy: every round, each vertex's weights := the mean over itself, its edge
    neighbours and the vertices of other pieces within ``radius``."""
    n = len(v)
    nbrs = [{i} for i in range(n)]
    for a, b in np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]):
        nbrs[a].add(b)
        nbrs[b].add(a)
    d = np.linalg.norm(v[:, None] - v[None], axis=-1)
    for i, j in zip(*np.nonzero((d < radius) & (labels[:, None] != labels[None]))):
        nbrs[i].add(j)
    for _ in range(iterations):
        W = np.stack([W[sorted(s)].mean(0) for s in nbrs])
    return W


def test_one_piece_mesh_is_left_bit_for_bit():
    mesh = _mesh([_grid(6, 5)])
    W = _weights(30)
    assert torch.equal(smooth_piece_weights(W, mesh), W)


def test_many_pieces_match_a_plain_reference_and_stay_on_the_simplex():
    """Three pieces: two touching (a gap of half an edge), one far away; the smoothing equals a
    plain loop over edges plus the cross-piece pairs within BRIDGE median edge lengths; the far
    piece gets no weight from the others; rows sum to 1, weights ≥ 0; a constant field is fixed."""
    pieces = [_grid(4, 4), _grid(4, 4, origin=(0.35, 0.0, 0.0)), _grid(3, 3, origin=(5.0, 0.0, 0.0))]
    mesh = _mesh(pieces)
    v = np.concatenate([p[0] for p in pieces])
    f = np.concatenate([pieces[0][1], pieces[1][1] + 16, pieces[2][1] + 32])
    labels = np.repeat([0, 1, 2], [16, 16, 9])
    W = _weights(41, seed=3)
    out = smooth_piece_weights(W, mesh)
    e = mesh.edges[0, : int(mesh.n_edges[0])].numpy()
    radius = BRIDGE * np.median(np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1))
    ref = _reference(W[0].numpy(), v, f, labels, ITERATIONS, radius)
    np.testing.assert_allclose(out[0].numpy(), ref, atol=1e-12)
    np.testing.assert_allclose(out.sum(-1).numpy(), 1.0, atol=1e-12)
    assert out.min() >= 0
    # the touching pieces exchanged weight; the far one matches smoothing it alone
    alone = _reference(W[0, 32:].numpy(), v[32:], pieces[2][1], np.zeros(9, int), ITERATIONS, 0.0)
    np.testing.assert_allclose(out[0, 32:].numpy(), alone, atol=1e-12)
    no_bridge = smooth_piece_weights(W, mesh, bridge=0.0)
    assert not torch.allclose(no_bridge[0, :32], out[0, :32])
    const = torch.full_like(W, 1 / W.shape[-1])
    torch.testing.assert_close(smooth_piece_weights(const, mesh), const)
    assert torch.equal(smooth_piece_weights(W, mesh, iterations=0), W)


def test_padded_batch_equals_each_mesh_alone():
    one = _mesh([_grid(5, 5)])
    many = _mesh([_grid(3, 3), _grid(3, 3, origin=(0.25, 0.0, 0.0)), _grid(3, 4, origin=(0.0, 0.5, 0.0))])
    W1, W2 = _weights(25, seed=1), _weights(30, seed=2)
    both = stack_meshes([one, many])
    Wb = torch.zeros(2, both.max_verts, W1.shape[-1], dtype=W1.dtype)
    Wb[0, :25], Wb[1, :30] = W1[0], W2[0]
    out = smooth_piece_weights(Wb, both)
    assert torch.equal(out[0, :25], W1[0])
    torch.testing.assert_close(out[1, :30], smooth_piece_weights(W2, many)[0], rtol=0, atol=1e-12)
    assert (out[0, 25:] == 0).all()


def test_the_model_smooths_in_eval_mode_only_and_pools_raw_weights():
    from sfpt_warp.model import SkinningPredictor, column_normalise

    torch.manual_seed(0)
    pred = SkinningPredictor(num_parts=8)
    mesh = _mesh([_grid(4, 4), _grid(4, 4, origin=(0.35, 0.0, 0.0)), _grid(3, 3, origin=(0.0, 0.5, 0.0))])
    pred.train()
    _, W_train, pool_train = pred(mesh)
    pred.eval()
    logits, W_eval, pool_eval = pred(mesh)
    raw = torch.softmax(logits, -1)
    torch.testing.assert_close(W_eval, smooth_piece_weights(raw, mesh))
    assert not torch.allclose(W_eval, raw)
    torch.testing.assert_close(pool_eval, column_normalise(raw, mesh.mask))
    pred.piece_smoothing = False
    torch.testing.assert_close(pred(mesh)[1], raw)
    assert W_train.shape == W_eval.shape and pool_train.shape == pool_eval.shape


SHARED = Path(os.environ.get("SFPT_SHARED_DIR", Path(__file__).resolve().parents[2] / "shared"))
SINTEL = SHARED / "data" / "characters" / "mesh2motion" / "human" / "human-sintel.glb"


@pytest.mark.shared
@pytest.mark.skipif(not SINTEL.exists(), reason="needs ../shared (Mesh2Motion human-sintel)")
def test_a_kitbashed_character_loses_its_spikes():
    """The shipped network onto Mesh2Motion's human-sintel (27 pieces at the network's resolution,
    largest 23 %) in the bundled wave: the network mesh's edges stretched more than 5× (the spikes)
    fall from 460 to 2 with the smoothing (measured), the largest growth of an edge from 19 % of
    the height to 3 %."""
    import warnings

    from sfpt_warp.demo import ASSETS_DIR
    from sfpt_warp.mesh.topology import unique_edges
    from sfpt_warp.transfer import PoseTransfer

    def stretched(res):
        v0, v1, f = res.network_vertices, res.network_posed, res.network_faces
        e = unique_edges(f, len(v0))
        l0, l1 = (np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1) for x in (v0, v1))
        return int((l1 > 5 * l0).sum()), float((l1 - l0).max())

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pt = PoseTransfer.from_pretrained(device="cpu", precision="float32")
        args = (ASSETS_DIR / "source_rest.ply", ASSETS_DIR / "source_wave.ply", SINTEL)
        smooth = stretched(pt.transfer(*args))
        pt.model.skinning.piece_smoothing = False
        pt.clear_cache()  # the cached rest halves hold the smoothed weights
        raw = stretched(pt.transfer(*args))
    assert raw[0] > 200 and smooth[0] < 20, (raw, smooth)
    assert smooth[1] < 0.05 < raw[1], (raw, smooth)


def test_halves_of_a_kitbashed_mesh_batched_with_a_body_equal_each_alone(device):
    """What a CUDA transfer runs (``mesh_halves``: the source and the target in one padded network
    pass) gives each mesh's own half, the smoothing included, for the shipped network on a
    one-piece body and a mesh of 12 separate pieces; the pieces' weights are the smoothed ones."""
    import warnings

    import trimesh

    from sfpt_warp.batch import largest_piece_fraction
    from sfpt_warp.demo import ASSETS_DIR
    from sfpt_warp.halves import mesh_half, mesh_halves
    from sfpt_warp.transfer import PoseTransfer

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pt = PoseTransfer.from_pretrained(device=device, precision="float32")
        parts = [trimesh.creation.box((0.3, 0.25, 0.3)).subdivide().subdivide()]  # a trunk and 11 boxes round it
        for k in range(11):
            box = trimesh.creation.box((0.12, 0.35, 0.12)).subdivide()
            a = 2 * np.pi * k / 11
            box.apply_translation((0.22 * np.cos(a), 0.1 * (k % 3) - 0.1, 0.22 * np.sin(a)))
            parts.append(box)
        many = trimesh.util.concatenate(parts)
        body, kit = pt._batch(pt.prepare(ASSETS_DIR / "source_rest.ply", "source rest")), pt._batch(pt.prepare(many))
    assert largest_piece_fraction(kit)[0] < 0.5 <= largest_piece_fraction(body)[0]
    for got, b in zip(mesh_halves(pt.model, [body, kit]), (body, kit)):
        want = mesh_half(pt.model, b)
        for k in ("W", "W_pool", "z", "centres"):
            torch.testing.assert_close(getattr(got, k), getattr(want, k), atol=1e-5, rtol=1e-4)
    pt.model.skinning.piece_smoothing = False
    with torch.no_grad():
        raw = pt.model.skinning(kit)[1]
    pt.model.skinning.piece_smoothing = True
    half = mesh_half(pt.model, kit)
    torch.testing.assert_close(half.W, smooth_piece_weights(raw, kit), atol=1e-5, rtol=1e-4)
    assert (half.W - raw).abs().max() > 1e-2
