"""``sfpt transfer`` end to end on real files: one pose, frame lists, folders, animated glTF,
output formats, flags, messages and exit codes."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from _transfer_meshes import anny_characters, save_weights, seeded_model, write_obj
from sfpt_warp.cli import main
from sfpt_warp.errors import InputError
from sfpt_warp.export import export_rigged_glb, load_rigged_glb, skin_glb, top_k_weights
from sfpt_warp.mesh import load_mesh
from sfpt_warp.motion import transfer_sequence
from sfpt_warp.transfer import PoseTransfer

pytestmark = pytest.mark.filterwarnings("ignore::sfpt_warp.transfer.TransferWarning")


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """Source rest, three source frames (blends rest -> pose), target, weights: all files."""
    d = tmp_path_factory.mktemp("cli")
    sv, sp, sf, tv, tf = anny_characters()
    model = seeded_model(2, sharpen=30.0, calibrate=[(sv, sf), (sp, sf), (tv, tf)])
    frames = [sv + a * (sp - sv) for a in (0.3, 0.6, 1.0)]
    (d / "frames").mkdir()
    for i in (2, 0, 1):  # written out of order: the folder is read sorted by name
        write_obj(d / "frames" / f"pose_{i:02d}.obj", frames[i], sf)
    return {
        "dir": d, "model": model, "sv": sv, "sf": sf, "tv": tv, "tf": tf, "frames": frames,
        "rest": write_obj(d / "s_rest.obj", sv, sf),
        "pose": str(d / "frames" / "pose_02.obj"),
        "target": write_obj(d / "target.obj", tv, tf),
        "weights": save_weights(model, d / "w.safetensors"),
    }


def _top4_bound(weights, displacement) -> float:
    """Largest difference the GLB's top-4 skin can make: 2 x dropped weight mass x the largest
    displacement (the dropped parts move a vertex at most that far from the kept ones)."""
    return 2 * float(top_k_weights(weights, 4)[2].max()) * float(np.abs(displacement).max()) + 1e-5


def _run(files, *extra, posed=None, out):
    argv = ["transfer", "--source-rest", files["rest"], "--source-posed",
            *(posed or [files["pose"]]), "--target", files["target"], "--out", str(out),
            "--weights", files["weights"], "--device", "cpu", *extra]
    return main(argv)


def test_one_pose_obj_and_glb(files, tmp_path, capsys):
    """OUT has exactly the target file's vertices (order) and faces, equals the API result; the
    .glb is a rigged asset that loads and skins to the same pose."""
    import trimesh

    assert _run(files, out=tmp_path / "posed.obj") == 0
    text = capsys.readouterr().out
    assert "wrote" in text and "posed.obj" in text and f"{len(files['tv'])} vertices" in text
    out = load_mesh(tmp_path / "posed.obj")
    api = PoseTransfer(files["model"], "cpu").transfer(files["rest"], files["pose"], files["target"])
    assert np.array_equal(out.faces, files["tf"]) and out.vertices.shape == files["tv"].shape
    assert np.allclose(out.vertices, api.vertices, atol=1e-9)
    # --mirror: averaged with the mirrored pair's prediction, as the API's mirror=True
    assert _run(files, "--mirror", out=tmp_path / "mirror.obj") == 0
    mir = PoseTransfer(files["model"], "cpu", mirror=True).transfer(files["rest"], files["pose"], files["target"])
    assert np.allclose(load_mesh(tmp_path / "mirror.obj").vertices, mir.vertices, atol=1e-9)
    assert not np.allclose(mir.vertices, api.vertices, atol=1e-6)

    capsys.readouterr()
    assert _run(files, out=tmp_path / "posed.glb") == 0
    tm = trimesh.load(tmp_path / "posed.glb", force="mesh", process=False)
    assert len(tm.vertices) == len(files["tv"])
    skinned = skin_glb(load_rigged_glb(tmp_path / "posed.glb"))[-1]
    assert np.abs(skinned - api.vertices).max() < _top4_bound(api.weights, api.vertices - files["tv"])
    # the "wrote" line says how close the file's skin lands, measured on the file
    said = capsys.readouterr().out
    err = 100 * np.linalg.norm(skinned - api.vertices, axis=1).max() / np.ptp(files["tv"][:, 1])
    assert f"its skin within {err:.2f} % of the height of the transferred mesh" in said, said
    # --influences 8: two joint sets, and the skin closer to the transferred mesh
    assert _run(files, "--influences", "8", out=tmp_path / "posed8.glb") == 0
    rig8 = load_rigged_glb(tmp_path / "posed8.glb")
    assert rig8.joints.shape == (len(files["tv"]), 8)
    err4 = np.linalg.norm(skinned - api.vertices, axis=1).max()
    assert np.linalg.norm(skin_glb(rig8)[-1] - api.vertices, axis=1).max() <= err4 + 1e-6


def test_skin_fit_flag(files, tmp_path, capsys):
    """--skin-fit motion (default) / weights / off: the GLB's skin lands on the transferred mesh
    no farther in that order (measured on the files); weights and off animate the joints exactly
    as the network's parts; a bad value is a usage error (exit 2)."""
    api = PoseTransfer(files["model"], "cpu").transfer(files["rest"], files["pose"], files["target"])
    errs = {}
    for mode in ("motion", "weights", "off"):
        out = tmp_path / f"{mode}.glb"
        assert _run(files, "--skin-fit", mode, out=out) == 0
        rig = load_rigged_glb(out)
        errs[mode] = np.linalg.norm(skin_glb(rig)[-1] - api.vertices, axis=1).max()
        if mode != "motion":  # joint j's world rotation at the keyframe = its part's rotation
            from sfpt_warp.export import glb_joint_world_matrices

            parts = [rig.json["nodes"][n]["extras"]["sfpt_part"] for n in rig.joint_nodes]
            G = glb_joint_world_matrices(rig, 0.0)
            np.testing.assert_allclose(G[:, :3, :3], api.rotations[parts], atol=1e-5)
    assert errs["motion"] <= errs["weights"] + 1e-6 and errs["weights"] <= errs["off"] + 1e-6, errs
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        _run(files, "--skin-fit", "joints", out=tmp_path / "x.glb")
    assert e.value.code == 2


def test_choices_are_the_library_s():
    """The CLI spells --precision's and --skinning's choices itself (it imports no torch before a
    command runs): every subcommand that takes them offers exactly sfpt_warp.model.PRECISIONS and
    sfpt_warp.rotation_skinning.SKINNINGS."""
    import argparse

    from sfpt_warp.cli import build_parser
    from sfpt_warp.model import PRECISIONS
    from sfpt_warp.rotation_skinning import SKINNINGS

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    for flag, want in (("--precision", PRECISIONS), ("--skinning", SKINNINGS)):
        found = [a.choices for cmd in sub.choices.values() for a in cmd._actions if flag in a.option_strings]
        assert found and all(tuple(c) == want for c in found), (flag, found)


def test_precision_flag(files, tmp_path, capsys):
    """--precision float32 / bfloat16 give the API's results with that precision (the model line
    names it); bfloat16 differs from float32 by rounding only; a bad value is a usage error."""
    results = {}
    for p in ("float32", "bfloat16"):
        assert _run(files, "--precision", p, out=tmp_path / f"{p}.obj") == 0
        assert f"model on cpu, {p}" in capsys.readouterr().out
        api = PoseTransfer(files["model"], "cpu", precision=p)
        assert api.precision == p == files["model"].message_precision
        results[p] = api.transfer(files["rest"], files["pose"], files["target"]).vertices
        assert np.allclose(load_mesh(tmp_path / f"{p}.obj").vertices, results[p], atol=1e-9)
    height = np.ptp(files["tv"][:, 1])
    gap = np.linalg.norm(results["bfloat16"] - results["float32"], axis=1).mean() / height
    assert 0 < gap < 5e-2, gap  # an untrained seeded model: ~1 % (the shipped weights: test_demo.py)
    with pytest.raises(SystemExit) as e:
        _run(files, "--precision", "fp16", out=tmp_path / "x.obj")
    assert e.value.code == 2 and "invalid choice: 'fp16'" in capsys.readouterr().err
    files["model"].set_message_precision("auto")  # the shared model back to PoseTransfer's default


def test_frames_folder_and_formats(files, tmp_path, capsys):
    """Several --source-posed files -> numbered OBJs; the same frames as a folder (sorted by name)
    -> numbered PLYs, identical; -> one animated GLB with one keyframe per frame."""
    posed = [str(files["dir"] / "frames" / f"pose_{i:02d}.obj") for i in range(3)]
    assert _run(files, posed=posed, out=tmp_path / "anim.obj") == 0
    text = capsys.readouterr().out
    objs = [tmp_path / f"anim_{i:04d}.obj" for i in range(3)]
    assert all(str(p) in text for p in objs) and "3 frames at 30 fps" in text
    assert _run(files, posed=[str(files["dir"] / "frames")], out=tmp_path / "anim.ply") == 0
    for i in range(3):
        a, b = load_mesh(objs[i]), load_mesh(tmp_path / f"anim_{i:04d}.ply")
        assert np.allclose(a.vertices, b.vertices, atol=1e-9) and len(a.vertices) == len(files["tv"])
    seq = transfer_sequence(PoseTransfer(files["model"], "cpu"), files["rest"], files["frames"],
                            files["target"])
    for i in range(3):
        assert np.allclose(load_mesh(objs[i]).vertices, seq.vertices[i], atol=1e-6)
    assert not np.allclose(seq.vertices[0], seq.vertices[2])
    assert _run(files, posed=posed, out=tmp_path / "anim.glb") == 0
    rig = load_rigged_glb(tmp_path / "anim.glb")
    times = next(iter(rig.tracks.values()))[0]
    assert np.allclose(times, np.arange(3) / 30.0)
    assert np.abs(skin_glb(rig) - seq.vertices).max() < _top4_bound(seq.weights, seq.vertices - files["tv"])


def test_preview_png(files, tmp_path, capsys):
    """--preview: one pose -> source | target rest | result, front and side (320 px panels); an
    animation -> target rest + source and result for each of its (here 3) frames (240 px)."""
    from PIL import Image

    assert _run(files, "--preview", str(tmp_path / "one.png"), out=tmp_path / "one.obj") == 0
    assert f"wrote {tmp_path / 'one.png'} (preview" in capsys.readouterr().out
    img = np.asarray(Image.open(tmp_path / "one.png"))
    assert img.shape == (2 * 320, 3 * 320, 3)
    for col in range(3):  # every panel shows a mesh (not just the white background)
        assert (img[:, col * 320:(col + 1) * 320] < 200).any(axis=-1).mean() > 0.01
    posed = [str(files["dir"] / "frames" / f"pose_{i:02d}.obj") for i in range(3)]
    assert _run(files, "--preview", str(tmp_path / "anim.png"), posed=posed, out=tmp_path / "anim.glb") == 0
    img = np.asarray(Image.open(tmp_path / "anim.png"))
    assert img.shape == (2 * 240, 7 * 240, 3)
    # the three results differ (the frames blend rest -> pose), the three sources too
    panels = [img[:240, c * 240:(c + 1) * 240].astype(int) for c in range(7)]
    assert np.abs(panels[2] - panels[6]).max() > 50 and np.abs(panels[1] - panels[5]).max() > 50
    assert not list(tmp_path.glob(".*.tmp"))  # written atomically, no temporary left
    seq = transfer_sequence(PoseTransfer(files["model"], "cpu"), files["rest"], files["frames"],
                            files["target"])
    assert seq.preview(tmp_path / "last.png", n_frames=1, size=64).exists()
    assert np.asarray(Image.open(tmp_path / "last.png")).shape == (2 * 64, 3 * 64, 3)
    with pytest.raises(InputError, match="n_frames"):
        seq.preview(tmp_path / "none.png", n_frames=0)


def test_animated_gltf_source_smooth_refine(files, tmp_path, capsys):
    """An animated glTF as --source-posed: its first clip sampled at its keyframe rate; with
    --smooth and --refine."""
    sv, sf = files["sv"], files["sf"]
    K = 2  # two parts: lower / upper body, the upper one bending over 4 frames
    w = np.zeros((len(sv), K))
    w[np.arange(len(sv)), (sv[:, 1] > np.median(sv[:, 1])).astype(int)] = 1.0
    centres = np.array([sv[w[:, 0] > 0].mean(0), sv[w[:, 1] > 0].mean(0)])
    ang = np.linspace(0.0, 0.6, 4)
    quats = np.zeros((4, K, 4))
    quats[..., 3] = 1.0
    quats[:, 1, 0], quats[:, 1, 3] = np.sin(ang / 2), np.cos(ang / 2)
    anim = tmp_path / "src_anim.glb"
    export_rigged_glb(anim, sv, sf, w, centres, quats, np.zeros((4, K, 3)), fps=12.0)
    argv = ["transfer", "--source-rest", str(anim), "--source-posed", str(anim), "--target",
            files["target"], "--out", str(tmp_path / "out.glb"), "--weights", files["weights"],
            "--device", "cpu", "--smooth", "1.0", "--refine"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "4 frames at 12 fps" in text and "refine" in text and "smooth" in text
    rig = load_rigged_glb(tmp_path / "out.glb")
    times = next(iter(rig.tracks.values()))[0]
    assert np.allclose(times, np.arange(4) / 12.0)
    assert np.isfinite(skin_glb(rig)).all()


def test_errors_exit_2_with_one_line(files, tmp_path, capsys):
    """Bad paths and flags: exit 2, 'sfpt: error: <file>: <problem>' and no traceback."""
    cases = [
        (["--target", str(tmp_path / "missing.obj")], "missing.obj: file not found"),
        (["--out", str(tmp_path / "x.fbx")], "cannot write '.fbx'"),
        (["--out", str(tmp_path / "nodir" / "x.obj")], "output folder does not exist"),
        (["--smooth", "-1"], "--smooth must be"),
        (["--preview", str(tmp_path / "p.jpg")], "--preview writes a PNG"),
        (["--preview", str(tmp_path / "nodir" / "p.png")], "preview's folder does not exist"),
        (["--up", "+q"], "axis convention"),
        (["--weights", str(tmp_path / "w.pt")], "pickled checkpoints are never loaded"),
    ]
    for extra, msg in cases:
        argv = ["transfer", "--source-rest", files["rest"], "--source-posed", files["pose"],
                "--target", files["target"], "--out", str(tmp_path / "o.obj"),
                "--weights", files["weights"], "--device", "cpu"]
        flag, value = extra
        if flag in argv:
            argv[argv.index(flag) + 1] = value
        else:
            argv += [flag, value]
        assert main(argv) == 2, extra
        err = capsys.readouterr().err.strip().splitlines()
        assert err[-1].startswith("sfpt: error: ") and msg in err[-1], err
        assert "Traceback" not in "\n".join(err)
    import torch

    if not torch.cuda.is_available():
        argv = ["transfer", "--source-rest", files["rest"], "--source-posed", files["pose"],
                "--target", files["target"], "--out", str(tmp_path / "o.obj"), "--weights",
                files["weights"], "--device", "cuda"]
        assert main(argv) == 2
        assert "CUDA is not available" in capsys.readouterr().err


def test_process_exit_code(files, tmp_path):
    """The installed entry point as a process: exit status 2 and the one-line message."""
    missing = tmp_path / "nope.obj"
    r = subprocess.run([sys.executable, "-m", "sfpt_warp.cli", "transfer", "--source-rest",
                        str(missing), "--source-posed", files["pose"], "--target", files["target"],
                        "--out", str(tmp_path / "o.obj"), "--weights", files["weights"]],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines()[-1] == f"sfpt: error: {missing}: file not found"


def test_process_prints_warps_messages_only_with_verbose(files, tmp_path):
    """A transfer as a process prints its own lines; Warp's start-up banner and kernel-module lines
    only after ``sfpt --verbose``. The output is the same either way."""
    def run(*pre):
        out = tmp_path / f"o{len(pre)}.obj"
        r = subprocess.run([sys.executable, "-m", "sfpt_warp.cli", *pre, "transfer", "--source-rest", files["rest"],
                            "--source-posed", files["pose"], "--target", files["target"], "--out", str(out),
                            "--weights", files["weights"], "--device", "cpu"],
                           capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        return r.stdout + r.stderr, out.read_bytes()

    quiet, a = run()
    verbose, b = run("--verbose")
    assert "sfpt: wrote" in quiet and "sfpt: wrote" in verbose and a == b
    assert "initialized" not in quiet and "Module " not in quiet
    assert "Module " in verbose  # each kernel module loaded (from Warp's cache or compiled)


def _two_clip_glb(path, sv, sf):
    """A GLB of the source body with two clips: "Bend" (4 frames at 12 fps, the upper half bending
    about +X) and "Twist" (3 frames at 10 fps, the upper half turning about +Y), written by the
    exporter as two files and merged (the second file's animation accessors appended)."""
    import json
    from sfpt_warp.export import _glb_bytes
    from sfpt_warp.mesh.gltf_file import read_gltf

    K = 2
    w = np.zeros((len(sv), K))
    w[np.arange(len(sv)), (sv[:, 1] > np.median(sv[:, 1])).astype(int)] = 1.0
    centres = np.array([sv[w[:, 0] > 0].mean(0), sv[w[:, 1] > 0].mean(0)])
    docs = []
    for n, fps, axis in ((4, 12.0, 0), (3, 10.0, 1)):
        ang = np.linspace(0.0, 0.6, n)
        q = np.zeros((n, K, 4))
        q[..., 3] = 1.0
        q[:, 1, axis], q[:, 1, 3] = np.sin(ang / 2), np.cos(ang / 2)
        p = path.with_name(f"{path.stem}_{axis}.glb")
        export_rigged_glb(p, sv, sf, w, centres, q, np.zeros((n, K, 3)), fps=fps)
        docs.append(read_gltf(p))
    a, b = json.loads(json.dumps(docs[0].json)), docs[1].json
    bin_a = docs[0].buffers[0] + b"\0" * (-len(docs[0].buffers[0]) % 4)
    anim = json.loads(json.dumps(b["animations"][0]))
    remap = {}
    for s in anim["samplers"]:
        for key in ("input", "output"):
            old = s[key]
            if old not in remap:
                acc = dict(b["accessors"][old])
                view = dict(b["bufferViews"][acc["bufferView"]])
                view["byteOffset"] = view.get("byteOffset", 0) + len(bin_a)
                a["bufferViews"].append(view)
                acc["bufferView"] = len(a["bufferViews"]) - 1
                a["accessors"].append(acc)
                remap[old] = len(a["accessors"]) - 1
            s[key] = remap[old]
    a["animations"][0]["name"], anim["name"] = "Bend", "Twist"
    a["animations"].append(anim)
    data = bin_a + docs[1].buffers[0]
    a["buffers"] = [{"byteLength": len(data)}]
    path.write_bytes(_glb_bytes(a, data))
    return path


def test_clip_and_fps_flags(files, tmp_path, capsys):
    """--clip picks an animated glTF's clip by name or index, --fps resamples it; a clip the file
    lacks lists the file's clips (exit 2); --clip on mesh frames and a bad --fps are usage errors."""
    anim = _two_clip_glb(tmp_path / "two.glb", files["sv"], files["sf"])
    from sfpt_warp.rig.gltf import load_rigged

    rig = load_rigged(anim)
    assert rig.clip_names == ["Bend", "Twist"] and rig.clip("1") is rig.clips[1]
    base = ["transfer", "--source-rest", str(anim), "--source-posed", str(anim), "--target",
            files["target"], "--weights", files["weights"], "--device", "cpu"]
    cases = [([], "Bend", 4, 12.0), (["--clip", "Twist"], "Twist", 3, 10.0), (["--clip", "1"], "Twist", 3, 10.0),
             (["--clip", "Bend", "--fps", "24"], "Bend", 7, 24.0)]  # 0.25 s at 24 fps: 7 frames
    for i, (extra, name, n, fps) in enumerate(cases):
        out = tmp_path / f"o{i}.glb"
        assert main(base + ["--out", str(out), *extra]) == 0, extra
        text = capsys.readouterr().out
        assert f"clip {name!r}" in text and f"{n} frames at {fps:g} fps" in text, (extra, text)
        times = next(iter(load_rigged_glb(out).tracks.values()))[0]
        assert np.allclose(times, np.arange(n) / fps)
    # the clip by name equals the clip by index, frame for frame, and differs from the first clip
    bend, twist, by_index = (skin_glb(load_rigged_glb(tmp_path / f"o{i}.glb")) for i in range(3))
    np.testing.assert_array_equal(twist, by_index)
    assert np.abs(twist[-1] - bend[2]).max() > 1e-3
    bad = [(["--clip", "Run"], "no clip named 'Run'; the file's clips (index: name): 0: 'Bend'; 1: 'Twist'"),
           (["--clip", "5"], "clip index 5 out of range: the file has 2 clips"),
           (["--fps", "0"], "--fps must be a number in (0, 1000]")]
    for extra, msg in bad:
        assert main(base + ["--out", str(tmp_path / "x.glb"), *extra]) == 2, extra
        err = capsys.readouterr().err.strip().splitlines()
        assert err[-1].startswith("sfpt: error: ") and msg in err[-1], err
    assert _run(files, "--clip", "Run", out=tmp_path / "x.obj") == 2
    assert "--clip picks a clip of an animated glTF source" in capsys.readouterr().err
    # --fps on mesh frames: the output animation's rate
    assert _run(files, "--fps", "8", posed=[str(files["dir"] / "frames")], out=tmp_path / "f.glb") == 0
    assert "3 frames at 8 fps" in capsys.readouterr().out
    # without --source-rest the animated glTF's own bind pose is the rest: the same animation as
    # naming the file twice (mesh frames without --source-rest: tests/test_bvh_source.py)
    own = ["transfer", "--source-posed", str(anim), "--clip", "Twist", "--target", files["target"],
           "--weights", files["weights"], "--device", "cpu", "--out", str(tmp_path / "own.glb")]
    assert main(own) == 0
    assert "its bind pose as the rest" in capsys.readouterr().out
    np.testing.assert_array_equal(skin_glb(load_rigged_glb(tmp_path / "own.glb")), twist)


def test_skinning_flag(files, tmp_path):
    """--skinning rotation gives the API's rotation-blend result (not the LBS one); a bad value is
    a usage error."""
    for sk in ("linear", "rotation"):
        assert _run(files, "--skinning", sk, "--precision", "float32", out=tmp_path / f"{sk}.obj") == 0
        api = PoseTransfer(files["model"], "cpu", precision="float32", skinning=sk)
        want = api.transfer(files["rest"], files["pose"], files["target"]).vertices
        np.testing.assert_allclose(load_mesh(tmp_path / f"{sk}.obj").vertices, want, atol=1e-6)
    a, b = (load_mesh(tmp_path / f"{sk}.obj").vertices for sk in ("linear", "rotation"))
    assert np.abs(a - b).max() > 1e-4
    with pytest.raises(SystemExit) as e:
        _run(files, "--skinning", "dq", out=tmp_path / "x.obj")
    assert e.value.code == 2
