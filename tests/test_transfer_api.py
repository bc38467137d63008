"""PoseTransfer end to end: batched network = SFPT.transfer, file order / axes / units, GLB rig,
input kinds, weights loading, refinement, previews, shared rigged characters."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from _transfer_meshes import anny_characters, seeded_model, save_weights, write_obj
from sfpt_warp.batch import collate_meshes
from sfpt_warp.errors import InputError
from sfpt_warp.export import load_rigged_glb, skin_glb, top_k_weights
from sfpt_warp.mesh import Mesh, load_mesh, save_mesh
from sfpt_warp.transfer import (DEFAULT_WEIGHTS, PoseTransfer, TransferWarning, as_mesh,
                                load_model, predict_transforms)

pytestmark = pytest.mark.filterwarnings("ignore::sfpt_warp.transfer.TransferWarning")


@pytest.fixture(scope="module")
def chars():
    return anny_characters()


@pytest.fixture(scope="module")
def model(chars):
    sv, sp, sf, tv, tf = chars
    return seeded_model(0, calibrate=[(sv, sf), (sp, sf), (tv, tf)])


def _lbs64(v, w, R, C, t):
    """float64 oracle: v'_i = Σ_k w_ik (R_k (v_i - C_k) + C_k + t_k)."""
    per = np.einsum("kab,nkb->nka", R, v[:, None, :] - C[None]) + (C + t)[None]
    return np.einsum("nk,nka->na", w, per)


@pytest.mark.parametrize("correction,upright", [((0.0, 0.0), (0.0, 0.0)), ((0.5, 1.0), (0.0, 0.0)),
                                                ((1.0, 1.0), (40.0, 80.0))])
def test_batched_frames_equal_model_transfer(chars, model, device, correction, upright):
    """predict_transforms (rest halves once, B = frames) gives SFPT.transfer's numbers per frame,
    with and without the decoder's self-correction (both paths hand it the source's rest code) and
    with the source's global motion undone (frames turned by 0°, in the ramp and past it)."""
    sv, sp, sf, tv, tf = chars
    m = model.to(device)
    m.decoder.correction, m.upright_setting = correction, upright
    src, tgt = collate_meshes([(sv, sf)], device), collate_meshes([(tv, tf)], device)
    c, th = sp.mean(0), np.radians(100.0)
    turned = (sp - c) @ np.array([[1, 0, 0], [0, np.cos(th), -np.sin(th)], [0, np.sin(th), np.cos(th)]]).T + c
    frames = [sp.astype(np.float32), (0.5 * (sv + sp)).astype(np.float32), turned.astype(np.float32)]
    pred = predict_transforms(m, src, frames, sf, tgt, batch_size=2)
    for i, f in enumerate(frames):
        with torch.no_grad():
            ref = m.transfer(src, collate_meshes([(f, sf)], device), tgt)
        torch.testing.assert_close(pred.quats[i], ref.tgt_quat[0], atol=2e-5, rtol=1e-4)
        torch.testing.assert_close(pred.translations[i], ref.tgt_trans[0], atol=2e-5, rtol=1e-4)
        torch.testing.assert_close(pred.src_rot[i], ref.src_rot[0], atol=2e-5, rtol=1e-4)
        torch.testing.assert_close(pred.weights, ref.tgt_weights[0], atol=1e-6, rtol=1e-5)
        torch.testing.assert_close(pred.centres, ref.tgt_centres[0], atol=1e-6, rtol=1e-5)
    model.decoder.correction, model.upright_setting = (0.0, 0.0), (0.0, 0.0)
    model.to("cpu")


def test_files_end_to_end_order_axes_units(chars, model, tmp_path):
    """Paths in, result on the target file's own vertices: the file-space LBS of the result's own
    weights and file-space transforms reproduces it (no decimation: exact map), a permuted copy of
    the target gives the permuted result, and a Z-up, centimetre copy gives the same pose in its
    own axes and units."""
    sv, sp, sf, tv, tf = chars
    s_rest = write_obj(tmp_path / "s_rest.obj", sv, sf)
    s_pose = write_obj(tmp_path / "s_pose.obj", sp, sf)
    t_path = write_obj(tmp_path / "t.obj", tv, tf)
    pt = PoseTransfer(model, "cpu")
    res = pt.transfer(s_rest, s_pose, t_path)
    assert res.vertices.shape == tv.shape and np.array_equal(res.faces, tf)
    assert np.isfinite(res.vertices).all() and np.allclose(res.rest_vertices, tv)
    assert res.weights.shape == (len(tv), 40) and np.allclose(res.weights.sum(1), 1, atol=1e-5)
    oracle = _lbs64(tv, res.weights.astype(np.float64), res.rotations_file, res.centres_file,
                    res.translations_file)
    h = np.ptp(tv[:, 1])
    assert np.abs(res.vertices - oracle).max() < 1e-5 * h
    assert np.abs(res.vertices - tv).max() > 1e-3 * h  # it moved

    perm = np.random.default_rng(0).permutation(len(tv))
    inv = np.argsort(perm)
    res_p = pt.transfer(s_rest, s_pose, (tv[perm], inv[tf]))
    assert np.abs(res_p.vertices - res.vertices[perm]).max() < 1e-4 * h

    A = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # project (x, y, z) -> Z-up (x, -z, y)
    z_path = tmp_path / "t_zup_cm.obj"
    save_mesh(z_path, tv * 100.0, tf, up="+z", front="-y")
    assert np.allclose(load_mesh(z_path).vertices, 100 * tv @ A.T)  # as stored: Z up
    res_z = pt.transfer(s_rest, s_pose, load_mesh(z_path, up="+z", front="-y"))
    assert res_z.up == "+z" and res_z.front == "-y"
    assert np.abs(res_z.vertices - 100 * res.vertices @ A.T).max() < 1e-4 * 100 * h
    assert np.abs(res_z.centres_file - 100 * res.centres_file @ A.T).max() < 1e-4 * 100 * h
    out = tmp_path / "posed_z.obj"
    res_z.save(out)
    raw = load_mesh(out)  # read as stored (no axes declared): Z-up, centimetres, file order
    assert np.allclose(raw.vertices, res_z.vertices) and np.array_equal(raw.faces, tf)


def test_decimated_target_maps_back_to_every_vertex(chars, model):
    """A target above the face budget is decimated; the result still has every file vertex, close
    to the file-space LBS of its weights (the map back follows the moved network mesh)."""
    sv, sp, sf, tv, tf = chars
    pt = PoseTransfer(model, "cpu", max_faces=200)
    with pytest.warns(TransferWarning, match="decimated"):
        res = pt.transfer((sv, sf), sp, (tv, tf))
    assert len(res.network_vertices) < len(tv) and res.vertices.shape == tv.shape
    oracle = _lbs64(tv, res.weights.astype(np.float64), res.rotations_file, res.centres_file,
                    res.translations_file)
    h = np.ptp(tv[:, 1])
    assert np.abs(res.vertices - oracle).mean() < 0.01 * h


def test_glb_is_a_rigged_asset_reproducing_the_obj(chars, tmp_path):
    """.glb output loads with trimesh (all vertices, in order) and skinning it reproduces the
    OBJ result within the dropped weight mass, at least as closely as the renormalised top-4 LBS
    (the kept weights are refitted: sfpt_warp.skin_influences.refit_weights)."""
    import trimesh

    sv, sp, sf, tv, tf = chars
    pt = PoseTransfer(seeded_model(1, sharpen=30.0, calibrate=[(sv, sf), (sp, sf), (tv, tf)]), "cpu")
    res = pt.transfer((sv, sf), sp, (tv, tf))
    res.save(tmp_path / "t.glb")
    res.save(tmp_path / "t.obj")
    tm = trimesh.load(tmp_path / "t.glb", force="mesh", process=False)
    assert len(tm.vertices) == len(tv)
    rig = load_rigged_glb(tmp_path / "t.glb")
    assert np.allclose(rig.vertices, tv, atol=1e-6) and np.array_equal(rig.faces, tf)
    skinned = skin_glb(rig)[-1]
    idx, w4, dropped = top_k_weights(res.weights, 4)
    w_top = np.zeros_like(res.weights, dtype=np.float64)
    np.put_along_axis(w_top, idx, w4, axis=1)
    oracle = _lbs64(tv, w_top, res.rotations_file, res.centres_file, res.translations_file)
    h = np.ptp(tv[:, 1])
    obj = load_mesh(tmp_path / "t.obj").vertices
    assert np.linalg.norm(skinned - obj, axis=1).max() <= np.linalg.norm(oracle - obj, axis=1).max() + 1e-5 * h
    assert dropped.mean() < 0.01 and len(np.unique(res.weights.argmax(1))) > 10
    # the 4 influences carry >= 1 - dropped of each vertex: the OBJ differs by the rest's share
    spread = np.abs(obj - tv).max()
    assert np.abs(skinned - obj).max() < 2 * dropped.max() * spread + 1e-5 * h


def test_input_kinds_agree(chars, tmp_path):
    """Path, trimesh, Mesh and arrays (quads too) become the same network mesh."""
    import trimesh

    sv, _, sf, tv, tf = chars
    pt = PoseTransfer(seeded_model(0), "cpu")
    path = write_obj(tmp_path / "t.obj", tv, tf)
    kinds = [path, trimesh.Trimesh(tv, tf, process=False), Mesh(tv, tf), (tv, tf),
             (torch.as_tensor(tv), torch.as_tensor(tf))]
    ref = pt.prepare(path)
    for k in kinds[1:]:
        p = pt.prepare(k)
        assert np.array_equal(p.net.vertices, ref.net.vertices)
        assert np.array_equal(p.net.faces, ref.net.faces)
    quads = np.array([[0, 1, 2, 3], [0, 2, 3, 4]])
    m = as_mesh((np.eye(5, 3), quads))
    assert np.array_equal(m.faces, [[0, 1, 2], [0, 2, 3], [0, 2, 3], [0, 3, 4]])
    with pytest.raises(InputError, match="expected a mesh file path"):
        pt.prepare(42)
    with pytest.raises(InputError, match="Scene"):
        pt.prepare(trimesh.Scene([trimesh.creation.box()]))


def test_weights_loading(tmp_path, chars, monkeypatch):
    """from_pretrained: the bundled weights load (when shipped), missing ones give a clear error;
    a file (state_dict or a training checkpoint with 'model.' keys) -> the same parameters; bad
    files -> InputError naming them."""
    import sfpt_warp.transfer as tr

    model = seeded_model(3)
    if DEFAULT_WEIGHTS.is_file():
        shipped = PoseTransfer.from_pretrained(device="cpu")
        assert not shipped.model.training and shipped.model.num_parts == 40
    monkeypatch.setattr(tr, "DEFAULT_WEIGHTS", tmp_path / "absent" / "sfpt_default.safetensors")
    with pytest.raises(InputError, match="bundled weights .* missing.*--weights"):
        PoseTransfer.from_pretrained()
    monkeypatch.undo()
    path = save_weights(model, tmp_path / "w.safetensors")
    pt = PoseTransfer.from_pretrained(path, device="cpu")
    assert pt.device == torch.device("cpu") and not pt.model.training
    for (k, a), b in zip(model.state_dict().items(), pt.model.state_dict().values()):
        assert torch.equal(a, b), k
    from sfpt_warp.checkpoint import save_tensors

    ck = tmp_path / "last.safetensors"
    save_tensors(ck, {f"model.{k}": v for k, v in model.state_dict().items()} | {"optim.0.step": torch.ones(1)})
    m2 = load_model(ck)
    assert torch.equal(m2.decoder.net[0].weight, model.decoder.net[0].weight)
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a safetensors file")
    with pytest.raises(InputError, match="bad.safetensors"):
        PoseTransfer.from_pretrained(bad)
    partial = tmp_path / "partial.safetensors"
    save_tensors(partial, {"skinning.head.weight": torch.zeros(40, 128)})
    with pytest.raises(InputError, match="do not fit"):
        load_model(partial)
    with pytest.raises(InputError, match="pickle"):
        load_model(tmp_path / "w.pt")
    with pytest.raises(InputError, match="weights file not found"):
        load_model(tmp_path / "nope.safetensors")
    if not torch.cuda.is_available():
        with pytest.raises(InputError, match="CUDA is not available"):
            PoseTransfer(model, "cuda")


def test_refine_and_preview(chars, model, tmp_path):
    """refine=True polishes the transforms (loss not worse, edge term down); preview writes a PNG."""
    from PIL import Image

    sv, sp, sf, tv, tf = chars
    pt = PoseTransfer(model, "cpu")
    res = pt.transfer((sv, sf), sp, (tv, tf), refine=True, refine_steps=40)
    info = res.refine_info
    assert info is not None and float(info.loss_final[0]) <= float(info.loss_init[0]) + 1e-7
    assert float(info.terms_final["edge"][0]) <= float(info.terms_init["edge"][0]) + 1e-7
    assert np.isfinite(res.vertices).all() and "refine_s" in res.timings
    png = res.preview(tmp_path / "p.png", size=96)
    img = np.asarray(Image.open(png))
    assert img.shape == (2 * 96, 3 * 96, 3) and img.std() > 5


@pytest.mark.shared
def test_shared_rigged_characters(shared_dir, model):
    """A shared rigged GLB target (decimated for the network) posed by a shared character's clip:
    every file vertex comes back, in load_mesh's order, finite."""
    from sfpt_warp.transfer import clip_frames

    chars = shared_dir / "data" / "characters"
    target = chars / "kaykit_adventurers" / "adventurers" / "Knight.glb"
    source = chars / "quaternius" / "misc" / "Platformer_Character.glb"
    if not (target.is_file() and source.is_file()):
        pytest.skip("shared characters not found")
    frames, fps, _ = clip_frames(source)
    pt = PoseTransfer(model, "cpu", max_faces=500)
    res = pt.transfer(source, frames[len(frames) // 2], target)
    t = load_mesh(target)
    assert res.vertices.shape == t.vertices.shape and np.array_equal(res.faces, t.faces)
    assert np.isfinite(res.vertices).all() and fps > 0


def test_repeated_transfer_reuses_preparation_and_rest_halves(chars, model):
    """A second transfer onto the same target from the same source rest (other pose) is served
    from the content-keyed caches and gives exactly the uncached result; a mesh edited in place
    is a new key; cache=0 keeps nothing; a cached preparation re-emits its warnings."""
    import warnings as W

    sv, sp, sf, tv, tf = chars
    pt = PoseTransfer(model, "cpu")
    pose2 = 0.5 * (sv + sp)
    first = pt.transfer((sv, sf), (sp, sf), (tv, tf))
    assert len(pt._prepared) == 2 and len(pt._halves) == 2  # one rest half per mesh
    assert len(pt._batches) == 2  # and one collated batch per mesh
    batches = dict(pt._batches)
    calls = []
    real = type(model.skinning).forward
    try:  # count the skinning predictor's runs: a hit runs none
        type(model.skinning).forward = lambda self, *a, **k: calls.append(1) or real(self, *a, **k)
        again = pt.transfer((sv, sf), (pose2, sf), (tv, tf))
    finally:
        type(model.skinning).forward = real
    assert calls == [] and len(pt._halves) == 2
    assert all(pt._batches[k] is b for k, b in batches.items())  # the same batches, not collated again
    fresh = PoseTransfer(model, "cpu", cache=0)
    ref = fresh.transfer((sv, sf), (pose2, sf), (tv, tf))
    assert not fresh._prepared and not fresh._halves and not fresh._batches
    np.testing.assert_array_equal(again.vertices, ref.vertices)
    np.testing.assert_array_equal(again.weights, ref.weights)
    assert not np.array_equal(again.vertices, first.vertices)
    moved = tv.copy()
    moved[:, 0] *= 1.1  # an edited target: new preparation, new rest halves
    calls.clear()
    try:  # a new target from the same source rest: only the target's rest half runs
        type(model.skinning).forward = lambda self, *a, **k: calls.append(1) or real(self, *a, **k)
        wide = pt.transfer((sv, sf), (sp, sf), (moved, tf))
    finally:
        type(model.skinning).forward = real
    assert calls == [1] and len(pt._prepared) == 3 and len(pt._halves) == 3
    np.testing.assert_array_equal(wide.vertices, fresh.transfer((sv, sf), (sp, sf), (moved, tf)).vertices)
    big = tv * 1e6  # a huge scale warns; the cached second preparation warns the same
    with W.catch_warnings(record=True) as rec:
        W.simplefilter("always")
        pt.prepare((big, tf))
        n1 = len(rec)
        pt.prepare((big, tf))
    assert n1 >= 1 and len(rec) == 2 * n1 and str(rec[0].message) == str(rec[n1].message)
    pt.clear_cache()
    assert not pt._prepared and not pt._halves and not pt._batches
    with pytest.raises(InputError, match="cache"):
        PoseTransfer(model, "cpu", cache=-1)
