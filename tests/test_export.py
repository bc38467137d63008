"""Skinned, animated GLB export: round trip against float64 part-LBS, hierarchy, skin, validator."""

from __future__ import annotations

import functools
import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from sfpt_warp.errors import InputError
from sfpt_warp.export import (
    export_rigged_glb,
    glb_joint_world_matrices,
    load_rigged_glb,
    part_hierarchy,
    skin_glb,
    top_k_weights,
)


def reference_lbs(rest, weights, centres, rots, trans):
    """(T, N, 3) float64 v' = Σ_k w_k (R_k (v − C_k) + C_k + t_k) with the full weights."""
    w = weights / weights.sum(axis=1, keepdims=True)
    local = rest[None, :, None, :] - centres[None, None]  # (1, N, K, 3)
    moved = np.einsum("tkab,tnkb->tnka", rots, np.broadcast_to(local, (len(rots),) + local.shape[1:]))
    moved = moved + centres[None, None] + trans[:, None]
    return np.einsum("nk,tnka->tna", w, moved)


def tube(n_around=12, n_along=31, x_range=(-1.5, 1.5), radius=0.25):
    """A closed-ish tube along X: (N, 3) vertices, (F, 3) faces (outward, CCW)."""
    xs = np.linspace(*x_range, n_along)
    ang = np.linspace(0, 2 * np.pi, n_around, endpoint=False)
    v = np.stack(np.broadcast_arrays(xs[:, None], radius * np.cos(ang)[None], radius * np.sin(ang)[None]), -1)
    v = v.reshape(-1, 3)
    faces = []
    for i in range(n_along - 1):
        for j in range(n_around):
            a, b = i * n_around + j, i * n_around + (j + 1) % n_around
            c, d = a + n_around, b + n_around
            faces += [(a, c, b), (b, c, d)]
    return v, np.asarray(faces, dtype=np.int64)


def three_part_arms():
    """Left arm / torso / right arm along X with smooth blends at x = ±0.5 (K = 3)."""
    v, f = tube()
    x = v[:, 0]
    s_left = 1 / (1 + np.exp((x + 0.5) / 0.08))
    s_right = 1 / (1 + np.exp(-(x - 0.5) / 0.08))
    w = np.stack([s_left, np.clip(1 - s_left - s_right, 0, None), s_right], axis=1)
    w /= w.sum(1, keepdims=True)
    centres = (w.T @ v) / w.sum(0)[:, None]
    return v, f, w, centres


def random_motion(k, t, seed, angle=0.6, shift=0.2):
    rng = np.random.default_rng(seed)
    rots = Rotation.from_rotvec(rng.normal(scale=angle, size=(t * k, 3))).as_matrix().reshape(t, k, 3, 3)
    trans = rng.normal(scale=shift, size=(t, k, 3))
    return rots, trans


def height(v):
    return float(np.ptp(v[:, 1])) if np.ptp(v[:, 1]) > 0 else float(np.ptp(v))


def test_round_trip_three_parts_exact(tmp_path):
    v, f, w, c = three_part_arms()
    rots, trans = random_motion(3, 5, seed=0)
    out = tmp_path / "arms.glb"
    info = export_rigged_glb(out, v, f, w, c, rots, trans, fps=24)
    rig = load_rigged_glb(out)

    # exact vertices in order, faces unchanged
    np.testing.assert_allclose(rig.vertices, v, atol=1e-6)
    np.testing.assert_array_equal(rig.faces, f)
    # torso (part 1) is the root; both arms hang off it
    assert info.joint_parts.tolist() == [0, 1, 2]
    assert info.root == 1
    assert info.parents.tolist() == [1, -1, 1]
    # K = 3 ≤ 4: the skin is the full weights, so the GLB reproduces LBS to float32 accuracy
    ref = reference_lbs(v, w, c, rots, trans)
    got = skin_glb(rig)
    assert got.shape == ref.shape == (5, len(v), 3)
    assert np.abs(got - ref).max() < 1e-5
    # keyframe times
    times = next(iter(rig.tracks.values()))[0]
    np.testing.assert_allclose(times, np.arange(5) / 24, atol=1e-7)


def test_world_matrices_and_inverse_bind(tmp_path):
    v, f, w, c = three_part_arms()
    rots, trans = random_motion(3, 3, seed=1)
    out = tmp_path / "arms.glb"
    export_rigged_glb(out, v, f, w, c, rots, trans)
    rig = load_rigged_glb(out)
    # IBM_k is the inverse of the bind world matrix T(C_k) (from the rest node hierarchy)
    bind = glb_joint_world_matrices(rig, None)
    for j in range(3):
        np.testing.assert_allclose(bind[j] @ rig.inverse_bind[j], np.eye(4), atol=1e-6)
        np.testing.assert_allclose(bind[j][:3, 3], c[j], atol=1e-6)
        np.testing.assert_allclose(bind[j][:3, :3], np.eye(3), atol=1e-7)
    # frame f: G_k = [R_k | C_k + t_k]
    for fr in range(3):
        g = glb_joint_world_matrices(rig, fr / 30.0)
        for j in range(3):
            np.testing.assert_allclose(g[j][:3, :3], rots[fr, j], atol=1e-6)
            np.testing.assert_allclose(g[j][:3, 3], c[j] + trans[fr, j], atol=1e-5)


def chain_parts(k=8, seed=3, width=0.35, stand_up=True):
    """A tube split into k softly blended parts along X (Gaussian blends of ``width``: spread
    weights, top-4 truncates), stood up so its height is along Y unless ``stand_up`` is False."""
    v, f = tube(n_along=41, x_range=(-2, 2))
    mids = np.linspace(-2, 2, k)
    logits = -((v[:, :1] - mids[None]) ** 2) / (2 * width**2)
    w = np.exp(logits - logits.max(1, keepdims=True))
    w /= w.sum(1, keepdims=True)
    if stand_up:  # rotate X → Y
        v = v @ Rotation.from_euler("z", 90, degrees=True).as_matrix().T
    c = (w.T @ v) / w.sum(0)[:, None]
    return v, f, w, c


def test_top4_truncation_within_one_percent_of_height(tmp_path):
    v, f, w, c = chain_parts()
    rots, trans = random_motion(8, 6, seed=4, angle=0.25, shift=0.05)
    out = tmp_path / "chain.glb"
    info = export_rigged_glb(out, v, f, w, c, rots, trans, refit=False)
    rig = load_rigged_glb(out)
    assert info.max_dropped_weight > 1e-6  # truncation really happens here
    err = np.linalg.norm(skin_glb(rig) - reference_lbs(v, w, c, rots, trans), axis=-1).max()
    assert err < 0.01 * height(v)
    assert abs(info.max_skin_error - err) < 1e-5  # the summary reports what the file does
    # the same skin evaluated with the top-4 weights in float64 is what the GLB encodes
    idx, w4, _ = top_k_weights(w, 4)
    w_trunc = np.zeros_like(w)
    np.put_along_axis(w_trunc, idx, w4, axis=1)
    err4 = np.abs(skin_glb(rig) - reference_lbs(v, w_trunc, c, rots, trans)).max()
    assert err4 < 1e-5
    # refitted (the default): the kept weights land closer to the full-weight LBS
    fit = export_rigged_glb(tmp_path / "fit.glb", v, f, w, c, rots, trans)
    err_fit = np.linalg.norm(skin_glb(load_rigged_glb(tmp_path / "fit.glb")) - reference_lbs(v, w, c, rots, trans),
                             axis=-1).max()
    assert err_fit < 0.9 * err and abs(fit.max_skin_error - err_fit) < 1e-5, (err, err_fit)
    # hierarchy: a tree (every joint reaches the root, no cycles) rooted at a central part
    parents = info.parents
    assert (parents == -1).sum() == 1 and parents[info.root] == -1
    for j in range(len(parents)):
        seen, p = set(), j
        while p != -1:
            assert p not in seen
            seen.add(p)
            p = parents[p]
    assert info.joint_parts[info.root] in (3, 4)
    # a chain's maximum spanning tree links neighbours only
    for j, p in enumerate(parents):
        if p >= 0:
            assert abs(int(info.joint_parts[j]) - int(info.joint_parts[p])) == 1


def test_eight_influences_exact_for_eight_parts(tmp_path):
    v, f, w, c = chain_parts()
    rots, trans = random_motion(8, 3, seed=12, angle=0.25, shift=0.05)
    out = tmp_path / "chain8.glb"
    info = export_rigged_glb(out, v, f, w, c, rots, trans, influences=8)
    rig = load_rigged_glb(out)
    assert rig.joints.shape == (len(v), 8) and info.max_dropped_weight < 1e-12
    assert "JOINTS_1" in rig.json["meshes"][0]["primitives"][0]["attributes"]
    assert np.abs(rig.weights.sum(1, dtype=np.float64) - 1).max() < 2e-7
    assert np.abs(skin_glb(rig) - reference_lbs(v, w, c, rots, trans)).max() < 1e-5


def test_weights_renormalised_and_joint_indices(tmp_path):
    v, f, w, c = chain_parts()
    rots, trans = random_motion(8, 2, seed=5)
    out = tmp_path / "chain.glb"
    info = export_rigged_glb(out, v, f, w * 3.0, c, rots, trans, refit=False)  # unnormalised input rows
    rig = load_rigged_glb(out)
    assert rig.weights.dtype == np.float32 and rig.joints.shape == (len(v), 4)
    assert np.abs(rig.weights.sum(1, dtype=np.float64) - 1).max() < 2e-7
    assert rig.weights.min() >= 0
    # the joints are the 4 largest parts of each vertex (where the weight is kept)
    top_parts = np.argsort(-w, axis=1, kind="stable")[:, :4]
    nz = rig.weights > 0
    np.testing.assert_array_equal(info.joint_parts[rig.joints][nz], top_parts[nz])
    # ratios between kept weights are those of the input (truncation, no refit)
    both = nz[:, 1]
    w_sorted = np.take_along_axis(w, top_parts, axis=1)
    np.testing.assert_allclose(rig.weights[both, 1] / rig.weights[both, 0],
                               w_sorted[both, 1] / w_sorted[both, 0], rtol=1e-4)
    gl = json.loads(_json_chunk(out))
    assert gl["accessors"][gl["meshes"][0]["primitives"][0]["attributes"]["JOINTS_0"]]["componentType"] == 5123


def _json_chunk(path: Path) -> str:
    data = Path(path).read_bytes()
    n = int.from_bytes(data[12:16], "little")
    return data[20: 20 + n].decode()


def test_empty_parts_dropped_or_kept(tmp_path):
    v, f, w3, c3 = three_part_arms()
    w = np.concatenate([w3, np.zeros((len(v), 2))], axis=1)  # parts 3, 4 empty
    c = np.concatenate([c3, v.mean(0, keepdims=True).repeat(2, 0)], axis=0)
    rots, trans = random_motion(5, 2, seed=6)
    ref = reference_lbs(v, w, c, rots, trans)
    a = export_rigged_glb(tmp_path / "a.glb", v, f, w, c, rots, trans, names=[f"p{i}" for i in range(5)])
    b = export_rigged_glb(tmp_path / "b.glb", v, f, w, c, rots, trans, keep_empty=True)
    assert a.joint_parts.tolist() == [0, 1, 2]
    assert b.joint_parts.tolist() == [0, 1, 2, 3, 4] and (b.parents == -1).sum() == 1
    for p in ("a.glb", "b.glb"):
        assert np.abs(skin_glb(load_rigged_glb(tmp_path / p)) - ref).max() < 1e-5
    names = [n["name"] for n in load_rigged_glb(tmp_path / "a.glb").json["nodes"][1:]]
    assert names == ["p0", "p1", "p2"]


def test_single_frame_quaternions_and_first_pose(tmp_path):
    v, f, w, c = three_part_arms()
    rots, trans = random_motion(3, 1, seed=7)
    quats = Rotation.from_matrix(rots[0]).as_quat()  # (K, 4) xyzw, no T axis
    out = tmp_path / "one.glb"
    export_rigged_glb(out, v, f, w, c, -quats, trans[0], node_pose="first")  # -q = q
    rig = load_rigged_glb(out)
    ref = reference_lbs(v, w, c, rots, trans)
    assert np.abs(skin_glb(rig) - ref).max() < 1e-5  # the one-frame animation
    assert np.abs(skin_glb(rig, [None]) - ref).max() < 1e-5  # nodes hold the pose too
    export_rigged_glb(out, v, f, w, c, quats, trans[0])  # default: nodes at rest
    rig = load_rigged_glb(out)
    assert np.abs(skin_glb(rig, [None])[0] - v).max() < 1e-6


def test_scale_metres(tmp_path):
    v, f, w, c = three_part_arms()
    rots, trans = random_motion(3, 2, seed=8)
    out = tmp_path / "s.glb"
    export_rigged_glb(out, v, f, w, c, rots, trans, scale=1.8)
    ref = reference_lbs(v * 1.8, w, c * 1.8, rots, trans * 1.8)
    assert np.abs(skin_glb(load_rigged_glb(out)) - ref).max() < 1e-5


def test_torch_inputs(tmp_path):
    torch = pytest.importorskip("torch")
    v, f, w, c = three_part_arms()
    rots, trans = random_motion(3, 2, seed=13)
    quats = Rotation.from_matrix(rots.reshape(-1, 3, 3)).as_quat().reshape(2, 3, 4)
    args = [torch.tensor(a, dtype=torch.float32) for a in (v, w, c, quats, trans)]
    out = tmp_path / "t.glb"
    export_rigged_glb(out, args[0], torch.tensor(f), *args[1:])
    # float32 inputs: agreement to float32 accuracy
    assert np.abs(skin_glb(load_rigged_glb(out)) - reference_lbs(v, w, c, rots, trans)).max() < 1e-5


def test_trimesh_loads_in_order(tmp_path):
    v, f, w, c = three_part_arms()
    rots, trans = random_motion(3, 4, seed=9)
    out = tmp_path / "arms.glb"
    export_rigged_glb(out, v, f, w, c, rots, trans, colors=np.tile([0.2, 0.5, 0.9], (len(v), 1)))
    mesh = trimesh.load(out, force="mesh", process=False)
    np.testing.assert_allclose(mesh.vertices, v, atol=1e-6)
    np.testing.assert_array_equal(mesh.faces, f)


def test_bad_inputs_raise(tmp_path):
    v, f, w, c = three_part_arms()
    rots, trans = random_motion(3, 2, seed=10)
    out = tmp_path / "bad.glb"
    bad_w = w.copy()
    bad_w[5] = 0
    with pytest.raises(InputError, match="all-zero weights"):
        export_rigged_glb(out, v, f, bad_w, c, rots, trans)
    with pytest.raises(InputError, match="NaN"):
        export_rigged_glb(out, v * np.nan, f, w, c, rots, trans)
    with pytest.raises(InputError, match="face indices"):
        export_rigged_glb(out, v, f + len(v), w, c, rots, trans)
    with pytest.raises(InputError, match="frames"):
        export_rigged_glb(out, v, f, w, c, rots[:1], trans)
    with pytest.raises(InputError, match="proper rotation"):
        export_rigged_glb(out, v, f, w, c, rots * 2, trans)
    with pytest.raises(InputError, match="bad.glb"):
        export_rigged_glb(out, v, f, w[:, :2], c, rots, trans)
    assert not out.exists()
    (tmp_path / "junk.glb").write_bytes(b"not a glb file at all")
    with pytest.raises(InputError, match="junk.glb"):
        load_rigged_glb(tmp_path / "junk.glb")


def test_part_hierarchy_disconnected_attaches_nearest():
    adj = np.zeros((4, 4))
    adj[0, 1] = adj[1, 0] = 1.0
    centres = np.array([[0, 0, 0], [1, 0, 0], [5, 0, 0], [1.2, 0, 0]], float)
    parents = part_hierarchy(adj, centres, root=0)
    assert parents.tolist() == [-1, 0, 3, 1]


@functools.lru_cache(maxsize=1)
def _validator_env():
    """(node, env) to run Khronos glTF-Validator, or None when node or the module is absent.

    The npm package ``gltf-validator`` is found through NODE_PATH (or the global npm root)."""
    node = shutil.which("node")
    if node is None:
        return None
    env = dict(os.environ)
    paths = [p for p in env.get("NODE_PATH", "").split(os.pathsep) if p]
    npm = shutil.which("npm")
    if npm:
        try:
            paths.append(subprocess.run([npm, "root", "-g"], capture_output=True, text=True, timeout=20).stdout.strip())
        except (OSError, subprocess.TimeoutExpired):
            pass
    env["NODE_PATH"] = os.pathsep.join(paths)
    ok = subprocess.run([node, "-e", "require('gltf-validator')"], env=env, capture_output=True, timeout=30)
    return (node, env) if ok.returncode == 0 else None


_VALIDATE_JS = """
const fs = require('fs'); const v = require('gltf-validator');
v.validateBytes(new Uint8Array(fs.readFileSync(process.argv[1])), {maxIssues: 50})
  .then(r => { console.log(JSON.stringify(r.issues)); })
  .catch(e => { console.error(e); process.exit(3); });
"""


def assert_valid_glb(path) -> bool:
    """Khronos glTF-Validator on a written file finds no errors and no warnings, where it is
    installed; returns whether it ran."""
    found = _validator_env()
    if found is None:
        return False
    node, env = found
    res = subprocess.run([node, "-e", _VALIDATE_JS, str(path)], env=env, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    issues = json.loads(res.stdout)
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues["messages"]
    return True


@pytest.mark.parametrize("n_frames, influences", [(1, 4), (4, 4), (3, 8)])
def test_khronos_validator(tmp_path, n_frames, influences):
    if _validator_env() is None:
        pytest.skip("node or the npm package gltf-validator not found (set NODE_PATH)")
    v, f, w, c = chain_parts()
    rots, trans = random_motion(8, n_frames, seed=11)
    out = tmp_path / "chain.glb"
    export_rigged_glb(out, v, f, w, c, rots, trans, colors=np.full((len(v), 3), 0.5), influences=influences)
    assert assert_valid_glb(out)


def test_real_character_round_trip(shared_dir, tmp_path):
    """A shipped rigged character (its own skin as the parts, a clip's skinning matrices as the
    part transforms): the export reproduces the file's own animation, read back by this module
    and by the independent reader ``sfpt_warp.rig.gltf``."""
    from sfpt_warp.rig.gltf import load_rigged

    src = shared_dir / "data/characters/mesh2motion/human/human-mesh2motion-with-37-animations.glb"
    if not src.exists():
        pytest.skip(f"{src.name} not in the shared folder")
    ch = load_rigged(src)
    clip = ch.clip("Backflip")
    times = np.linspace(clip.start, clip.end, 4)
    w = ch.weights().astype(np.float64)
    s = np.stack([ch.skinning_matrices(clip, t)[0] for t in times])  # (T, J, 4, 4), one binding
    rots, shift = s[..., :3, :3], s[..., :3, 3]
    mass = w.sum(0)
    centres = np.where(mass[:, None] > 0, (w.T @ ch.rest) / np.maximum(mass, 1e-12)[:, None], ch.rest.mean(0))
    trans = np.einsum("tjab,jb->tja", rots, centres) + shift - centres  # R v + T = R (v − C) + C + t
    fps = (len(times) - 1) / (clip.end - clip.start)
    out = tmp_path / "human.glb"
    info = export_rigged_glb(out, ch.rest, ch.faces, w, centres, rots, trans, names=ch.joint_names, fps=fps)

    ref = np.stack([ch.pose(clip, t) for t in times])
    h = np.ptp(ch.rest[:, 1])
    assert np.abs(skin_glb(load_rigged_glb(out)) - ref).max() < 1e-4 * h
    back = load_rigged(out)
    np.testing.assert_allclose(back.rest, ch.rest, atol=1e-5 * h)
    other = np.stack([back.pose(0, f / fps) for f in range(len(times))])
    assert np.abs(other - ref).max() < 1e-4 * h
    # the derived hierarchy is rooted in the trunk and follows the limbs
    names = [ch.joint_names[p] for p in info.joint_parts]
    assert names[info.root] in ("pelvis", "spine_01", "spine_02")
    parent_name = {names[j]: names[p] for j, p in enumerate(info.parents) if p >= 0}
    assert parent_name["lowerarm_l"] == "upperarm_l" and parent_name["calf_r"] == "thigh_r"


def _spread_case():
    """A tube with 12 parts of wide blends along X: most vertices spread over more than 4 parts."""
    return chain_parts(12, width=0.6, stand_up=False)


def _bend(c, frames=10):
    """A coherent motion: the chain bends about Z, each part by an angle growing along X (a
    limb's parts move together, unlike random per-part rotations)."""
    ang = np.array([[0.8 * np.sin(0.5 * t + 0.3) * cx / 2 for cx in c[:, 0]] for t in range(frames)])
    rots = Rotation.from_euler("z", ang.reshape(-1, 1)).as_matrix().reshape(frames, len(c), 3, 3)
    return rots, np.zeros((frames, len(c), 3))


def test_refit_weights_lands_closer_and_stays_a_valid_skin():
    """Spread weights: one random pose (3 equations per vertex, the sum and 4 unknowns) and a
    10-frame bend: the refitted 4-part skin (the best 4 of the top 8) is closer to the full-weight
    LBS than renormalised truncation (at every vertex at least as close; the largest error down
    ≥ 35 % / 3×), weights ≥ 0, rows summing to 1; the reported error is the skin's."""
    from sfpt_warp.skin_influences import refit_weights

    v, f, w, c = _spread_case()
    idx, w4, dropped = top_k_weights(w, 4)
    assert dropped.max() > 0.2
    for motion, gain in ((random_motion(len(c), 1, seed=1, angle=0.3, shift=0.05), 0.65), (_bend(c), 1 / 3)):
        rots, trans = motion
        parts, a, err = refit_weights(v, w, c, rots, trans, idx, w4)
        assert a.min() >= 0 and np.abs(a.sum(1) - 1).max() < 1e-12
        assert all(len(set(row)) == 4 for row in parts)  # four distinct parts (of the top 8)
        top8 = np.argsort(-w, axis=1, kind="stable")[:, :8]
        assert all(set(p_) <= set(t8) for p_, t8 in zip(parts, top8))
        full = reference_lbs(v, w, c, rots, trans)
        dense = np.zeros_like(w)
        np.put_along_axis(dense, parts, a, axis=1)
        got = np.linalg.norm(reference_lbs(v, dense, c, rots, trans) - full, axis=-1).max(0)
        np.testing.assert_allclose(err, got, atol=1e-12)
        trunc = np.zeros_like(w)
        np.put_along_axis(trunc, idx, w4, axis=1)
        before = np.linalg.norm(reference_lbs(v, trunc, c, rots, trans) - full, axis=-1).max(0)
        assert (got <= before + 1e-12).all() and got.max() < gain * before.max(), (got.max(), before.max())


def test_refit_keeps_weights_the_frames_do_not_decide():
    """Already 4-sparse weights are reproduced exactly and kept; at rest (every part still) any
    weights reproduce the mesh, and the regulariser keeps the truncated ones."""
    from sfpt_warp.skin_influences import refit_weights

    v, f, w, c = three_part_arms()
    idx, w3, _ = top_k_weights(w, 4)
    rots, trans = random_motion(3, 5, seed=2)
    parts, a, err = refit_weights(v, w, c, rots, trans, idx, w3)
    np.testing.assert_array_equal(parts, idx)
    np.testing.assert_allclose(a, w3, atol=1e-9)
    assert err.max() < 1e-9
    v, f, w, c = _spread_case()
    idx, w4, _ = top_k_weights(w, 4)
    still = np.broadcast_to(np.eye(3), (1, len(c), 3, 3)), np.zeros((1, len(c), 3))
    parts, a, err = refit_weights(v, w, c, *still, idx, w4)
    np.testing.assert_array_equal(parts, idx)
    np.testing.assert_allclose(a, w4, atol=1e-9)
    assert err.max() < 1e-9


def test_the_shipped_network_s_glb_reproduces_a_transfer_within_one_percent(tmp_path):
    """The bundled weights are soft (up to half a vertex's weight beyond its top 4 parts): with
    the refit, the 4-joint GLB of a transfer onto each bundled body skins back within 1 % of its
    height (truncation alone: over 2 %)."""
    import warnings

    from sfpt_warp.demo import ASSETS_DIR
    from sfpt_warp.transfer import PoseTransfer

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pt = PoseTransfer.from_pretrained(device="cpu")
        for name in ("target_child.ply", "target_cartoon.ply"):
            res = pt.transfer(ASSETS_DIR / "source_rest.ply", ASSETS_DIR / "source_wave.ply", ASSETS_DIR / name)
            h = np.ptp(res.rest_vertices[:, 1])
            errs = {}
            for refit in (False, True):
                out = tmp_path / f"{name}_{refit}.glb"
                s, c = res.norm_scale, res.norm_centre  # as TransferResult.save writes it (+Y up file)
                export_rigged_glb(out, res.rest_vertices, res.faces, res.weights, res.centres * s + c,
                                  res.rotations[None], res.translations[None] * s, refit=refit)
                errs[refit] = np.linalg.norm(skin_glb(load_rigged_glb(out))[-1] - res.vertices, axis=1).max() / h
            assert errs[True] < 0.01 and errs[False] > 0.015, (name, errs)


def test_refit_with_exact_zero_weights_among_the_candidates():
    """Weights on exactly 5 parts a vertex (the 6th–8th candidates weigh 0): finite weights, no
    division warnings, never worse than truncation, and the fifth part's mass recovered."""
    import warnings

    from sfpt_warp.skin_influences import refit_weights, skin_errors

    v, f, w, c = _spread_case()
    keep = np.argsort(-w, axis=1, kind="stable")[:, :5]
    w5 = np.zeros_like(w)
    np.put_along_axis(w5, keep, np.take_along_axis(w, keep, axis=1), axis=1)
    w5 /= w5.sum(1, keepdims=True)
    idx, w4, _ = top_k_weights(w5, 4)
    rots, trans = _bend(c)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        parts, a, err = refit_weights(v, w5, c, rots, trans, idx, w4)
    assert np.isfinite(a).all() and a.min() >= 0 and np.abs(a.sum(1) - 1).max() < 1e-12
    (before,) = skin_errors(v, w5, c, rots, trans, (idx, w4))
    assert (err <= before + 1e-12).all() and err.max() < 0.5 * before.max()
