"""Bad and awkward inputs, one test per case, through both user-facing entries: the Python API
(``PoseTransfer.transfer``) and the CLI (``sfpt transfer``). Fatal problems raise InputError /
print ``sfpt: error: <file>: <problem>`` and exit 2; fixable ones warn and still give a finite
mesh with exactly the target's vertices and faces."""

from __future__ import annotations

import time

import numpy as np
import pytest

from _transfer_meshes import anny_characters, blob, save_weights, seeded_model, write_obj
from sfpt_warp.cli import main
from sfpt_warp.errors import InputError
from sfpt_warp.mesh import load_mesh
from sfpt_warp.transfer import PoseTransfer, TransferWarning

pytestmark = pytest.mark.filterwarnings("ignore::sfpt_warp.transfer.TransferWarning")


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    d = tmp_path_factory.mktemp("bad")
    v, f = blob(2)
    vp, _ = blob(2, bend=0.5)
    model = seeded_model(4, calibrate=[(v, f), (vp, f)])
    return {"dir": d, "v": v, "f": f, "vp": vp, "model": model, "pt": PoseTransfer(model, "cpu"),
            "rest": write_obj(d / "rest.obj", v, f), "pose": write_obj(d / "pose.obj", vp, f),
            "target": write_obj(d / "target.obj", v * [1.1, 0.9, 1.0], f),
            "weights": save_weights(model, d / "w.safetensors")}


def cli(env, tmp_path, capsys, *, rest=None, pose=None, target=None, out="out.obj", extra=()):
    """Run ``sfpt transfer``; returns (exit code, stdout, stderr, output path)."""
    out = tmp_path / out
    argv = ["transfer", "--source-rest", str(rest or env["rest"]), "--source-posed",
            str(pose or env["pose"]), "--target", str(target or env["target"]), "--out", str(out),
            "--weights", env["weights"], "--device", "cpu", *extra]
    rc = main(argv)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err, out


def expect_cli_error(env, tmp_path, capsys, path, msg, **kw):
    rc, _, err, _ = cli(env, tmp_path, capsys, **kw)
    last = err.strip().splitlines()[-1]
    assert rc == 2 and last.startswith(f"sfpt: error: {path}: ") and msg in last, err
    assert "Traceback" not in err


def expect_cli_ok(env, tmp_path, capsys, target_path, warn=None, **kw):
    rc, out, err, path = cli(env, tmp_path, capsys, target=target_path, **kw)
    assert rc == 0, err
    if warn:
        assert "sfpt: warning:" in err and warn in err, err
    res, ref = load_mesh(path), load_mesh(target_path)
    assert res.vertices.shape == ref.vertices.shape and np.array_equal(res.faces, ref.faces)
    assert np.isfinite(res.vertices).all()
    return res


def transfer_ok(env, target, warn=None, **kw):
    pt = kw.pop("pt", env["pt"])
    if warn:
        with pytest.warns(TransferWarning, match=warn):
            res = pt.transfer(env["rest"], env["pose"], target, **kw)
    else:
        res = pt.transfer(env["rest"], env["pose"], target, **kw)
    assert np.isfinite(res.vertices).all()
    return res


# ----------------------------------------------------------------------------------------------
# fatal


def test_missing_file(env, tmp_path, capsys):
    missing = tmp_path / "nope.obj"
    with pytest.raises(InputError, match="nope.obj: file not found"):
        env["pt"].transfer(env["rest"], env["pose"], missing)
    expect_cli_error(env, tmp_path, capsys, missing, "file not found", target=missing)
    expect_cli_error(env, tmp_path, capsys, missing, "file not found", pose=missing)


@pytest.mark.parametrize("ext, data", [(".obj", b"\x00\x01garbage\xff\nf 1 2 x\n"),
                                       (".glb", b"glTF\x02\x00\x00\x00junk"),
                                       (".ply", b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")])
def test_garbage_file(env, tmp_path, capsys, ext, data):
    bad = tmp_path / f"garbage{ext}"
    bad.write_bytes(data)
    with pytest.raises(InputError, match=f"garbage{ext}"):
        env["pt"].transfer(env["rest"], env["pose"], bad)
    expect_cli_error(env, tmp_path, capsys, bad, "", target=bad)


def test_empty_mesh(env, tmp_path, capsys):
    empty = tmp_path / "empty.obj"
    empty.write_text("# nothing here\n")
    with pytest.raises(InputError, match="empty.obj: the file contains no vertices"):
        env["pt"].transfer(env["rest"], env["pose"], empty)
    with pytest.raises(InputError, match="target mesh is empty"):
        env["pt"].transfer(env["rest"], env["pose"], (np.zeros((0, 3)), np.zeros((0, 3), int)))
    points = write_obj(tmp_path / "points.obj", env["v"], np.zeros((0, 3), int))
    with pytest.raises(InputError, match="no faces"):
        env["pt"].transfer(env["rest"], env["pose"], points)
    expect_cli_error(env, tmp_path, capsys, empty, "no vertices", target=empty)


@pytest.mark.filterwarnings("error::RuntimeWarning")  # the clear error only, no numpy warning before it
def test_nan_inf_coordinates(env, tmp_path, capsys):
    v = env["v"].copy()
    v[7] = [np.nan, 0.0, 0.0]
    v[9, 1] = np.inf
    bad = write_obj(tmp_path / "nan.obj", v, env["f"])
    with pytest.raises(InputError, match="nan.obj: the target mesh has 2 vertices with NaN or Inf"):
        env["pt"].transfer(env["rest"], env["pose"], bad)
    bad_pose = write_obj(tmp_path / "nan_pose.obj", v, env["f"])
    with pytest.raises(InputError, match="nan_pose.obj: the posed source has NaN or Inf"):
        env["pt"].transfer(env["rest"], bad_pose, env["target"])
    expect_cli_error(env, tmp_path, capsys, bad, "NaN or Inf", target=bad)
    expect_cli_error(env, tmp_path, capsys, bad_pose, "NaN or Inf", pose=bad_pose)


def test_source_rest_and_posed_differ(env, tmp_path, capsys):
    v = np.concatenate([env["vp"], [[0.0, 0.0, 0.0]]])
    bad = write_obj(tmp_path / "pose_plus1.obj", v, env["f"])
    n = len(env["v"])
    with pytest.raises(InputError, match=f"pose_plus1.obj: the posed source has {n + 1} vertices "
                                         f"but its rest mesh has {n}"):
        env["pt"].transfer(env["rest"], bad, env["target"])
    with pytest.raises(InputError, match="same vertices, same order"):
        env["pt"].transfer(env["rest"], env["vp"][:-3], env["target"])
    expect_cli_error(env, tmp_path, capsys, bad, f"has {n + 1} vertices", pose=bad)


# ----------------------------------------------------------------------------------------------
# fixable: warn (where useful) and work


def test_non_triangle_faces(env, tmp_path, capsys):
    """Quads and an n-gon cap (a closed cylinder figure) are fan-triangulated and work."""
    n, rings = 12, 8
    ang = 2 * np.pi * np.arange(n) / n
    v = np.concatenate([np.stack([0.3 * np.cos(ang), np.full(n, y), 0.2 * np.sin(ang)], 1)
                        for y in np.linspace(0, 2, rings)])
    quads = [[r * n + i, r * n + (i + 1) % n, (r + 1) * n + (i + 1) % n, (r + 1) * n + i]
             for r in range(rings - 1) for i in range(n)]
    polys = quads + [list(range(n))[::-1], list(range((rings - 1) * n, rings * n))]
    path = write_obj(tmp_path / "quads.obj", v, None, polygons=polys)
    res = transfer_ok(env, path)
    assert len(res.faces) == 2 * len(quads) + 2 * (n - 2) and len(res.vertices) == len(v)
    res2 = env["pt"].transfer(env["rest"], env["pose"], (v, np.asarray(quads)))
    assert len(res2.faces) == 2 * len(quads)
    expect_cli_ok(env, tmp_path, capsys, path)


def test_degenerate_faces(env, tmp_path, capsys):
    """Zero-area and repeated-corner faces: dropped for the graph, kept in the output."""
    f = np.concatenate([env["f"], [[0, 0, 1], [2, 2, 2]]])
    path = write_obj(tmp_path / "degenerate.obj", env["v"], f)
    res = transfer_ok(env, path, warn="2 of .* faces are degenerate")
    assert np.array_equal(res.faces, f)
    expect_cli_ok(env, tmp_path, capsys, path, warn="degenerate")


def test_unreferenced_vertices(env, tmp_path, capsys):
    """Vertices no face uses still come back, moved with the nearest surface point."""
    extra = np.array([[0.0, 1.05, 0.0], [0.45, 0.0, 0.0], [0.0, -1.2, 0.1]])
    v = np.concatenate([env["v"], extra])
    path = write_obj(tmp_path / "loose.obj", v, env["f"])
    res = transfer_ok(env, path, warn="3 of .* vertices are not used by any face")
    assert res.vertices.shape == v.shape
    # posed by their own weights like every vertex: the file-space LBS of the result reproduces them
    per = np.einsum("kab,nkb->nka", res.rotations_file, v[:, None] - res.centres_file[None])
    lbs = np.einsum("nk,nka->na", res.weights, per + (res.centres_file + res.translations_file)[None])
    assert np.abs(res.vertices - lbs).max() < 1e-5 * np.ptp(v[:, 1])
    dec = transfer_ok(env, path, warn="not used by any face",
                      pt=PoseTransfer(env["model"], "cpu", max_faces=100))
    assert dec.vertices.shape == v.shape and len(dec.network_faces) <= 100
    expect_cli_ok(env, tmp_path, capsys, path, warn="not used by any face")


def test_several_components(env, tmp_path, capsys):
    v2 = np.concatenate([env["v"], env["v"] * 0.5 + [1.0, -0.5, 0.0]])
    f2 = np.concatenate([env["f"], env["f"] + len(env["v"])])
    path = write_obj(tmp_path / "two.obj", v2, f2)
    res = transfer_ok(env, path, warn="2 connected components")
    assert res.vertices.shape == v2.shape
    expect_cli_ok(env, tmp_path, capsys, path, warn="connected components")


@pytest.mark.parametrize("scale", [1e-6, 1e6])
def test_tiny_or_huge_scale(env, tmp_path, capsys, scale):
    """Normalised away: the result is the unit-scale result times the scale; a warning says so."""
    if "base" not in env:
        env["base"] = env["pt"].transfer(env["rest"], env["pose"], env["target"])
    base = env["base"]
    t = load_mesh(env["target"]).vertices * scale
    path = write_obj(tmp_path / "scaled.obj", t, env["f"])
    res = transfer_ok(env, path, warn="units tall")
    assert np.allclose(res.vertices / scale, base.vertices, rtol=1e-5, atol=1e-5)
    expect_cli_ok(env, tmp_path, capsys, path, warn="units tall")


@pytest.mark.slow
def test_far_above_network_resolution(env, tmp_path, capsys):
    """A 100k-face target: decimated automatically (warning), every vertex mapped back, finite.
    The network budget is lowered to 1,000 faces to keep the suite fast; the CLI (same
    ``PoseTransfer.transfer``, default 5,000-face budget) is not run on it here: a 2.5k-vertex
    network pass takes 5-25 s on the shared 2-core CPU."""
    import trimesh

    s = trimesh.creation.uv_sphere(count=[160, 160])
    v = np.asarray(s.vertices) * [0.4, 1.0, 0.25]
    assert len(s.faces) > 100_000
    path = tmp_path / "dense.ply"
    s2 = trimesh.Trimesh(v, s.faces, process=False)
    s2.export(path)
    pt = PoseTransfer(env["model"], "cpu", max_faces=1000)
    t0 = time.perf_counter()
    res = transfer_ok(env, str(path), warn="decimated to", pt=pt)
    elapsed = time.perf_counter() - t0
    ref = load_mesh(path)
    assert res.vertices.shape == ref.vertices.shape and np.array_equal(res.faces, ref.faces)
    assert len(res.network_faces) < len(res.faces) / 50  # decimate may land a little above budget
    print(f"100k-face target: {elapsed:.1f} s ({res.timings})")


def test_lying_down_or_facing_away(env, tmp_path, capsys):
    """A Z-up (lying) target and a target facing -Z: transferred, with a warning saying what to pass."""
    sv, sp, sf, tv, tf = anny_characters()
    Rx = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # stood up along Y -> lying along Z
    lying = write_obj(tmp_path / "lying.obj", tv @ Rx.T, tf)
    res = transfer_ok(env, lying, warn="lying down.*--up \\+z --front -y")
    assert res.vertices.shape == tv.shape
    expect_cli_ok(env, tmp_path, capsys, lying, warn="--up +z --front -y")
    away = write_obj(tmp_path / "away.obj", tv * [-1, 1, -1], tf)
    transfer_ok(env, away, warn="may face away.*--front -z")
    expect_cli_ok(env, tmp_path, capsys, away, warn="--front -z")
    upright = write_obj(tmp_path / "upright.obj", tv, tf)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", TransferWarning)
        env["pt"].prepare(upright)  # the same checks transfer() runs: no warning when upright
