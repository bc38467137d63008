"""``sfpt demo`` end to end (bundled weights and characters) and the bundled characters themselves."""

from __future__ import annotations

import contextlib
import io
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import needs_warp_cpu
from sfpt_warp.cli import main as cli_main
from sfpt_warp.demo import ASSETS_DIR, load_assets, run_demo
from sfpt_warp.errors import InputError
from sfpt_warp.evaluate.metrics import edge_length_change, pmd
from sfpt_warp.mesh import check_pair, load_mesh, unique_edges
from sfpt_warp.transfer import orientation_warnings

ROOT = Path(__file__).resolve().parents[1]
N_VERTS, N_FACES = 1229, 2454


@pytest.fixture(scope="module")
def assets():
    return load_assets()


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory, assets):
    """One ``sfpt demo`` through the CLI on CPU: (output folder, printed text, summary.json)."""
    out = tmp_path_factory.mktemp("demo") / "out"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = cli_main(["demo", "--out", str(out), "--device", "cpu"])
    assert rc == 0
    return out, buf.getvalue(), json.loads((out / "summary.json").read_text())


# ---------------------------------------------------------------------------------------------
# the bundled characters


def test_assets_are_small_plain_files_in_the_project_frame(assets):
    files = list(ASSETS_DIR.iterdir())
    assert sum(f.stat().st_size for f in files) < 600_000
    assert set(assets.poses) == {"arms_up", "lunge", "wave"}
    assert set(assets.targets) == {"child", "heavy", "cartoon"}
    src = load_mesh(assets.source_rest)
    assert src.vertices.shape == (N_VERTS, 3) and src.faces.shape == (N_FACES, 3)
    heights = {}
    for name, path in [("source", assets.source_rest), *assets.targets.items()]:
        m = load_mesh(path)
        np.testing.assert_array_equal(m.faces, src.faces)  # anny's network topology
        lo, hi = m.vertices.min(0), m.vertices.max(0)
        ext = hi - lo
        assert abs(lo[1]) < 1e-6 and ext[1] > max(ext[0], ext[2]) * 0.9  # +Y up, feet on y = 0
        assert np.allclose([lo[0] + hi[0], lo[2] + hi[2]], 0, atol=1e-6)  # centred in x, z
        assert orientation_warnings(m.vertices, name) == []  # upright, facing +Z
        heights[name] = ext[1]
    # contrasting bodies, metres: the child and the cartoon are shorter than the adult source
    assert 1.6 < heights["source"] < 1.95
    assert heights["child"] < 0.9 * heights["source"] and heights["cartoon"] < 0.95 * heights["source"]


def test_source_poses_and_ground_truth_are_poses_of_their_rest_bodies(assets):
    src = load_mesh(assets.source_rest)
    edges = unique_edges(src.faces, N_VERTS)
    for pose, path in assets.poses.items():
        v = load_mesh(path).vertices
        check_pair(src.vertices, v, path=path)
        moved = np.linalg.norm(v - src.vertices, axis=1).mean()
        assert moved > 0.05  # metres: a real pose, not the rest
        assert edge_length_change(v, src.vertices, edges) < 0.1  # skinned, not scrambled
    assert set(assets.ground_truth) == {(t, p) for t in assets.targets for p in assets.poses}
    for (t, p), gt in assets.ground_truth.items():
        rest = load_mesh(assets.targets[t]).vertices
        assert gt.shape == (N_VERTS, 3) and gt.dtype == np.float32
        assert edge_length_change(gt, rest, edges) < 0.1
        assert pmd(rest, gt, rest) > 5.0  # the pose moves the target by > 5 % of its height


def _has_anny_cache() -> bool:
    try:
        from sfpt_warp.data.anny_bodies import compact_cache_file

        return compact_cache_file().exists()
    except Exception:  # anny missing or its layout changed
        return False


@pytest.mark.skipif(not _has_anny_cache(), reason="anny's model cache is not built here")
def test_make_demo_assets_reproduces_the_bundled_files(assets):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import make_demo_assets as mda
    finally:
        sys.path.pop(0)
    from sfpt_warp.data.anny_bodies import load_anny

    meshes = mda.build(load_anny("cpu", dtype=torch.float64, skinning="lbs"))
    np.testing.assert_allclose(load_mesh(assets.source_rest).vertices, meshes["source_rest"], atol=1e-6)
    for p, path in assets.poses.items():
        np.testing.assert_allclose(load_mesh(path).vertices, meshes["source"][p], atol=1e-6)
    for t, path in assets.targets.items():
        np.testing.assert_allclose(load_mesh(path).vertices, meshes["targets"][t], atol=1e-6)
    for key, gt in assets.ground_truth.items():
        np.testing.assert_allclose(gt, meshes["ground_truth"][key], atol=1e-6)
    info = json.loads(mda.outputs(meshes)["characters.json"])
    assert info == assets.info


def test_pose_rotations_point_the_named_bones():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import make_demo_assets as mda
    finally:
        sys.path.pop(0)
    # a 3-bone chain along anny's -Z (down): root, upper arm, forearm
    names, parents = ["root", "arm", "fore"], [-1, 0, 1]
    heads = np.array([[0, 0, 0], [0, 0, 0], [0, 0, -1.0]])
    tails = np.array([[0, 0, 0.1], [0, 0, -1.0], [0, 0, -2.0]])
    # project frame (+Y up, +Z front): arm to the front, forearm up
    D = mda.pose_rotations({"arm": (0, 0, 1.0), "fore": (0, 1.0, 0)}, heads, tails, names, parents)
    A_arm = D[1]
    A_fore = A_arm @ D[2]
    to_proj = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])  # anny (Z up, -Y front) -> project
    np.testing.assert_allclose(to_proj @ A_arm @ (tails[1] - heads[1]), [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(to_proj @ A_fore @ (tails[2] - heads[2]), [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(D[0], np.eye(3))
    for R in D:
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)


# ---------------------------------------------------------------------------------------------
# the demo's outputs


def test_demo_writes_every_output(demo_run, assets):
    out, text, summary = demo_run
    expected = [f"{t}_{p}.obj" for t in assets.targets for p in assets.poses]
    expected += [f"{t}_animated.glb" for t in assets.targets] + ["preview.png", "summary.json"]
    for name in expected:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
        assert f"wrote {out / name}" in text
    assert sorted(summary["files"]) == sorted(expected)
    assert "done in" in text and "PMD" in text and "edges" in text
    assert not list(out.glob("*.tmp"))


def test_demo_meshes_keep_the_target_vertices_and_faces(demo_run, assets):
    out, _, _ = demo_run
    for t, path in assets.targets.items():
        target = load_mesh(path)
        for p in assets.poses:
            m = load_mesh(out / f"{t}_{p}.obj")
            assert m.vertices.shape == target.vertices.shape
            np.testing.assert_array_equal(m.faces, target.faces)
            assert np.isfinite(m.vertices).all()


def test_demo_glb_loads_and_animates_the_poses(demo_run, assets):
    import trimesh

    from sfpt_warp.rig.gltf import load_rigged

    out, _, _ = demo_run
    for t, path in assets.targets.items():
        glb = out / f"{t}_animated.glb"
        scene = trimesh.load(glb)
        geom = list(scene.geometry.values())
        assert len(geom) == 1 and len(geom[0].vertices) == N_VERTS
        rig = load_rigged(glb)
        clip = rig.clips[0]
        assert clip.duration == pytest.approx(len(assets.poses) - 1)  # one pose per second
        rest = load_mesh(path).vertices
        for i, p in enumerate(assets.poses):
            obj = load_mesh(out / f"{t}_{p}.obj").vertices
            # 4 influences in the GLB vs all K in the OBJ: close, far closer than the rest pose
            assert pmd(rig.pose(clip, clip.start + i), obj, rest) < 1.5
            assert pmd(rest, obj, rest) > 5.0


def test_demo_preview_is_an_image_of_every_character(demo_run, assets):
    from PIL import Image

    out, _, _ = demo_run
    img = Image.open(out / "preview.png")
    img.load()
    assert img.format == "PNG" and img.mode == "RGB"
    cols, rows = 1 + len(assets.targets), 1 + len(assets.poses)
    assert img.size[0] % cols == 0 and img.size[1] % rows == 0
    a = np.asarray(img)
    h, w = a.shape[0] // rows, a.shape[1] // cols
    for r in range(rows):
        for c in range(cols):
            panel = a[r * h + h // 10:(r + 1) * h, c * w:(c + 1) * w]  # below the title
            drawn = (panel < 240).any(-1).mean()
            assert 0.01 < drawn < 0.6, (r, c)  # a character, not an empty or a full panel
    # targets are coloured by part (saturated pixels), the source is grey
    sat = a.max(-1).astype(int) - a.min(-1)
    assert (sat[:, w:] > 80).mean() > 0.01 and (sat[:, :w] > 80).mean() < 1e-3


def test_demo_transfer_beats_the_rest_baseline(demo_run, assets):
    out, _, summary = demo_run
    for (t, p), gt in assets.ground_truth.items():
        rest = load_mesh(assets.targets[t]).vertices
        pred = load_mesh(out / f"{t}_{p}.obj").vertices
        ours, baseline = pmd(pred, gt, rest), pmd(rest, gt, rest)
        assert ours < baseline, (t, p, ours, baseline)
        assert summary["pmd_pct_height"][f"{t}/{p}"] == pytest.approx(ours, abs=1e-3)
        assert summary["pmd_rest_baseline_pct_height"][f"{t}/{p}"] == pytest.approx(baseline, abs=1e-3)
    mean = np.mean(list(summary["pmd_pct_height"].values()))
    assert mean < 0.5 * np.mean(list(summary["pmd_rest_baseline_pct_height"].values()))
    # a transfer bends at the joints, it does not stretch the mesh
    assert all(0 < v < 15 for v in summary["edge_length_change_pct"].values())
    assert set(summary["edge_length_change_ground_truth_pct"]) == set(summary["pmd_pct_height"])
    # the bundled cases pass the cycle check (computed without the ground truth)
    cyc = summary["cycle_error_pct_source_height"]
    assert set(cyc) == set(summary["pmd_pct_height"]) and all(0 < v < 2.0 for v in cyc.values()), cyc


def test_bfloat16_messages_leave_the_shipped_transfers_as_they_are(assets):
    """The shipped weights on every bundled case: bfloat16 messages (PoseTransfer's default on
    AMX CPUs) move the vertices ~0.01–0.02 % of the height from float32 (the cases' PMD is ~1 %)
    and change no PMD by more than 0.02."""
    from sfpt_warp.transfer import PoseTransfer

    runs = {p: PoseTransfer.from_pretrained(device="cpu", precision=p) for p in ("float32", "bfloat16")}
    for (t, p), gt in assets.ground_truth.items():
        rest = load_mesh(assets.targets[t]).vertices
        v32, v16 = (runs[k].transfer(assets.source_rest, assets.poses[p], assets.targets[t]).vertices
                    for k in ("float32", "bfloat16"))
        gap = np.linalg.norm(v16 - v32, axis=1).mean() / np.ptp(rest[:, 1]) * 100
        assert 0 < gap < 0.05, (t, p, gap)
        assert abs(pmd(v16, gt, rest) - pmd(v32, gt, rest)) < 0.02, (t, p)


# ---------------------------------------------------------------------------------------------
# errors


def test_demo_missing_assets_name_the_file(tmp_path):
    with pytest.raises(InputError, match="characters.json"):
        load_assets(tmp_path)
    (tmp_path / "characters.json").write_text("{not json")
    with pytest.raises(InputError, match="not a demo characters index"):
        load_assets(tmp_path)
    info = json.loads((ASSETS_DIR / "characters.json").read_text())
    (tmp_path / "characters.json").write_text(json.dumps(info))
    with pytest.raises(InputError, match="source_rest.ply"):
        load_assets(tmp_path)


def test_demo_bad_device_exits_2(tmp_path, capsys):
    assert cli_main(["demo", "--out", str(tmp_path / "o"), "--device", "tpu"]) == 2
    assert "device" in capsys.readouterr().err


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@needs_warp_cpu
def test_demo_on_cuda_matches_cpu(demo_run, tmp_path, assets):
    out_cpu, _, _ = demo_run
    rep = run_demo(tmp_path, device="cuda", verbose=False)
    for (t, p), path in rep.meshes.items():
        rest = load_mesh(assets.targets[t]).vertices
        assert pmd(load_mesh(path).vertices, load_mesh(out_cpu / f"{t}_{p}.obj").vertices, rest) < 0.05
