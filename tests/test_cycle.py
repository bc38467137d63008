"""The cycle check (sfpt_warp.cycle): reversed rest halves equal the network's, the cycle error
equals a transfer back computed the long way, it is zero for a body at rest onto itself, it grows
when the forward transforms are wrong, and the API / sequence / CLI report it."""

from __future__ import annotations

import subprocess
import sys
import warnings
from dataclasses import replace

import numpy as np
import pytest
import torch

from sfpt_warp.cycle import UNRELIABLE_ABOVE
from sfpt_warp.demo import ASSETS_DIR
from sfpt_warp.mesh import load_mesh
from sfpt_warp.model import quat_mul, quaternion_to_matrix
from sfpt_warp.halves import pair_halves
from sfpt_warp.transfer import PoseTransfer, TransferWarning, _warn_cycle

pytestmark = pytest.mark.filterwarnings("ignore::sfpt_warp.transfer.TransferWarning")

REST, POSE, POSE2 = ASSETS_DIR / "source_rest.ply", ASSETS_DIR / "source_wave.ply", ASSETS_DIR / "source_lunge.ply"
TARGET = ASSETS_DIR / "target_child.ply"


@pytest.fixture(scope="module")
def pt_cpu():
    return PoseTransfer.from_pretrained(device="cpu")


def _pt(pt_cpu, device):
    return pt_cpu if device == "cpu" else PoseTransfer.from_pretrained(device=device)


def _case(pt, poses=(POSE,)):
    src, tgt = pt.prepare(REST, "source rest"), pt.prepare(TARGET)
    _, net = pt.source_frames(src, list(poses))
    return src, tgt, net, pt.predict(src, net, tgt)


def test_back_halves_are_the_networks_for_the_reversed_pair(pt_cpu, device):
    """The halves the check's way back uses (the cached per-mesh halves, roles swapped) are what
    the network computes with the target as the source and the source as the target."""
    from sfpt_warp.model import OPS, column_normalise

    pt = _pt(pt_cpu, device)
    src, tgt, net, pred = _case(pt)  # fills the cache the way a transfer does
    sb, tb = pt._batch(src), pt._batch(tgt)
    got = pair_halves(pt._mesh_half(tgt, tb), pt._mesh_half(src, sb))
    with torch.no_grad():
        _, Wt, _ = pt.model.skinning(tb)
        _, Ws, _ = pt.model.skinning(sb)
        pool = column_normalise(Wt, tb.mask)
        want = {"Ws": Wt, "Ws_pool": pool, "Wt": Ws, "z_rest": pt.model.encoder(tb, pool),
                "z_tgt": pt.model.encoder(sb, column_normalise(Ws, sb.mask)),
                "centres": OPS.part_centroids(sb.verts, Ws, n_verts=sb.n_verts),
                "src_centres": OPS.part_centroids(tb.verts, Wt, n_verts=tb.n_verts)}
    for k, v in want.items():
        torch.testing.assert_close(getattr(got, k).double(), v.double(), atol=1e-5, rtol=1e-4,
                                   msg=lambda m, k=k: f"{k}: {m}")


def test_rest_halves_of_two_meshes_in_one_batch_equal_one_at_a_time(pt_cpu, device):
    """``mesh_halves`` (the pair as one padded batch, what a CUDA transfer runs) gives each mesh's
    ``mesh_half``: the smaller mesh padded, both in one network pass."""
    from sfpt_warp.halves import mesh_half, mesh_halves

    pt = _pt(pt_cpu, device)
    import trimesh

    tgt_mesh = trimesh.load(TARGET, process=False).subdivide()  # another topology (decimated to 5k faces)
    src, tgt = pt.prepare(REST, "source rest"), pt.prepare(tgt_mesh)
    sb, tb = pt._batch(src), pt._batch(tgt)
    assert sb.max_verts < tb.max_verts  # the source is padded
    for got, b in zip(mesh_halves(pt.model, [sb, tb]), (sb, tb)):
        want = mesh_half(pt.model, b)
        for k in ("W", "W_pool", "z", "centres"):
            g, w = getattr(got, k), getattr(want, k)
            assert g.shape == w.shape and g.is_contiguous(), k
            torch.testing.assert_close(g, w, atol=1e-5, rtol=1e-4, msg=lambda m, k=k: f"{k}: {m}")


def test_cycle_error_equals_the_transfer_back(pt_cpu, device):
    """cycle_errors = mean distance (% height) between the posed source and the LBS of a plain
    PoseTransfer.predict run the other way (target posed by the forward result → source rest),
    the way back by the network alone (no mirror average) whatever the forward run used."""
    pt = PoseTransfer(_pt(pt_cpu, device).model, device, mirror=True)  # a mirror-averaged forward run
    src, tgt, net, pred = _case(pt, (POSE, POSE2))
    dist = pt.check(src, net, tgt, pred)
    posed_t = pt.pose(tgt, pred)[1]  # (T, M_t, 3) network space
    plain = PoseTransfer(pt.model, pt.device, mirror=False)
    back = plain.predict(plain.prepare(TARGET), list(posed_t), plain.prepare(REST, "source rest"))
    posed_s = pt.pose(src, back)[1]
    want = 100.0 * np.linalg.norm(posed_s - np.stack(net), axis=-1)
    assert dist.shape == (2, len(src.net.vertices))
    np.testing.assert_allclose(dist, want, rtol=1e-3, atol=2e-3)
    got = dist.mean(-1)
    np.testing.assert_allclose(got, want.mean(-1), rtol=1e-3, atol=1e-4)
    assert np.all(got > 0.05) and np.all(got < UNRELIABLE_ABOVE)  # a bundled case: reliable


def test_rest_onto_itself_is_zero(pt_cpu):
    """A body at rest onto itself: every transform is the identity, there and back."""
    res = pt_cpu.transfer(REST, REST, REST, check=True)
    assert res.cycle_error is not None and res.cycle_error < 1e-3


def test_wrong_transforms_raise_the_cycle_error(pt_cpu):
    """Corrupt the forward prediction (each part turned by a random 60° rotation): the round trip
    lands far from the posed source, well above the network's own cycle error and the warning level."""
    src, tgt, net, pred = _case(pt_cpu)
    good = pt_cpu.check(src, net, tgt, pred).mean(-1)[0]
    g = torch.Generator().manual_seed(0)
    axis = torch.nn.functional.normalize(torch.randn(pred.quats.shape[:-1] + (3,), generator=g), dim=-1)
    half = torch.tensor(np.pi / 6)
    turn = torch.cat([axis * torch.sin(half), torch.cos(half).expand(axis.shape[:-1] + (1,))], -1)
    bad_pred = replace(pred, quats=quat_mul(turn.to(pred.quats), pred.quats))
    assert torch.allclose(quaternion_to_matrix(bad_pred.quats).det(), torch.ones(1), atol=1e-5)
    bad = pt_cpu.check(src, net, tgt, bad_pred).mean(-1)[0]
    assert bad > 3 * good and bad > UNRELIABLE_ABOVE, (good, bad)


def test_api_sequence_and_warning(pt_cpu):
    """transfer(check=True) fills result.cycle_error; transfer_sequence(check=True) gives one error
    per frame, the frames' results carry theirs; without the check nothing is computed."""
    from sfpt_warp.motion import transfer_sequence

    res = pt_cpu.transfer(REST, POSE, TARGET)
    assert res.cycle_error is None and "check_s" not in res.timings
    res = pt_cpu.transfer(REST, POSE, TARGET, check=True)
    assert 0 < res.cycle_error < UNRELIABLE_ABOVE and res.timings["check_s"] > 0
    n_src = len(load_mesh(REST).vertices)
    assert res.cycle_source.shape == (n_src,) and np.all(res.cycle_source >= 0)
    assert res.cycle_error == pytest.approx(float(res.cycle_source.mean()), rel=0.25)  # network vs file vertices
    seq = transfer_sequence(pt_cpu, REST, [POSE, POSE2, POSE], TARGET, smooth=1.0, check=True)
    assert seq.cycle_errors.shape == (3,)
    np.testing.assert_allclose(seq.cycle_errors[0], seq.cycle_errors[2], rtol=1e-5)  # same pose
    # 1e-3: with bfloat16 messages (PoseTransfer's default on AMX CPUs) a 3-frame batch rounds a little differently
    np.testing.assert_allclose(seq.cycle_errors[0], res.cycle_error, rtol=1e-3)
    assert seq.frame(1).cycle_error == pytest.approx(float(seq.cycle_errors[1]))
    assert transfer_sequence(pt_cpu, REST, [POSE, POSE2], TARGET).cycle_errors is None


def test_preview_colours_the_source_by_round_trip(pt_cpu, tmp_path):
    """After the check the preview's source panel is shaded white → red by the per-vertex
    round-trip distance: none of it red where the distances are 0, red where they are large."""
    from PIL import Image

    res = pt_cpu.transfer(REST, POSE, TARGET, check=True)
    size = 160

    def red_fraction(dist):
        res.cycle_source = dist
        a = np.asarray(Image.open(res.preview(tmp_path / "p.png", size=size)).convert("RGB")).astype(int)
        panel = a[:, :size]  # the first column: the source
        return ((panel[..., 0] - panel[..., 1]) > 100).mean()

    n = len(res.cycle_source)
    assert red_fraction(np.zeros(n)) == 0.0
    assert red_fraction(np.full(n, 10.0)) > 0.02


def test_sequence_preview_colours_each_source_frame(pt_cpu, tmp_path, monkeypatch):
    """An animation's preview after the check shades every source frame by its own round trip
    (the same colours and title as that frame's one-pose preview), and leaves them grey without it."""
    import sfpt_warp.render as render
    from sfpt_warp.motion import transfer_sequence

    drawn = []
    monkeypatch.setattr(render, "render_views", lambda meshes, path, **kw: drawn.append(meshes))
    seq = transfer_sequence(pt_cpu, REST, [POSE, POSE2], TARGET, check=True)
    seq.preview(tmp_path / "s.png", n_frames=2, size=64)
    sources = [m for m in drawn[0] if m[3].startswith("source")]
    assert len(sources) == 2
    for i, (_, _, shade, title) in enumerate(sources):
        fr = seq.frame(i)
        assert f"round trip {fr.cycle_error:.1f} %" in title
        np.testing.assert_array_equal(shade, fr.source_view("source")[2])
        assert shade.shape == (len(fr.cycle_source), 3)
    drawn.clear()
    transfer_sequence(pt_cpu, REST, [POSE, POSE2], TARGET).preview(tmp_path / "t.png", n_frames=2, size=64)
    assert [m[2] for m in drawn[0] if m[3].startswith("source")] == [None, None]


def test_warning_names_the_file_and_the_frames(pt_cpu):
    tgt = pt_cpu.prepare(TARGET)
    with warnings.catch_warnings(record=True) as got:
        warnings.simplefilter("always")
        _warn_cycle(np.array([0.5, UNRELIABLE_ABOVE + 1.0, 0.7]), tgt)
        _warn_cycle(np.array([0.5, 1.0]), tgt)  # nothing flagged: silent
    msgs = [str(w.message) for w in got if issubclass(w.category, TransferWarning)]
    assert len(msgs) == 1
    assert "target_child.ply" in msgs[0] and "1 of 3 frames" in msgs[0] and "likely unreliable" in msgs[0]


def test_cli_check(tmp_path):
    """sfpt transfer --check prints the score and its verdict, exit 0."""
    out = tmp_path / "posed.obj"
    r = subprocess.run([sys.executable, "-m", "sfpt_warp.cli", "transfer", "--source-rest", str(REST),
                        "--source-posed", str(POSE), "--target", str(TARGET), "--out", str(out),
                        "--device", "cpu", "--check"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    line = [s for s in r.stdout.splitlines() if "cycle check:" in s]
    assert len(line) == 1 and "no sign of trouble" in line[0], r.stdout
    assert out.is_file()
