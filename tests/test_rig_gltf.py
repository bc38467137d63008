"""Rigged glTF reading and skinning: a hand-built two-bone file with known answers, and the
real characters in ../shared (skipped where absent)."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest

from sfpt_warp.errors import InputError
from sfpt_warp.mesh.topology import unique_edges
from sfpt_warp.mesh.gltf_file import trs_matrix
from sfpt_warp.quaternions import matrix_to_quat, quat_to_matrix, slerp
from sfpt_warp.rig.gltf import (
    Channel,
    Clip,
    decompose,
    load_rigged,
    retarget_clip,
)

# ----------------------------------------------------------------------------- a tiny GLB writer


class _Builder:
    """Accumulates binary data, bufferViews and accessors; writes a .glb."""

    def __init__(self):
        self.bin = bytearray()
        self.views, self.accessors = [], []

    def add(self, arr: np.ndarray, gl_type: str, component: int, normalized=False, stride=None) -> int:
        arr = np.ascontiguousarray(arr)
        while len(self.bin) % 4:
            self.bin.append(0)
        raw = arr.tobytes()
        view = {"buffer": 0, "byteOffset": len(self.bin), "byteLength": len(raw)}
        if stride:  # interleave with padding: each element followed by zeros up to `stride`
            elem = arr.itemsize * (arr.shape[1] if arr.ndim > 1 else 1)
            rows = arr.reshape(len(arr), -1)
            raw = b"".join(r.tobytes() + bytes(stride - elem) for r in rows)
            view.update(byteLength=len(raw), byteStride=stride)
        self.bin += raw
        self.views.append(view)
        acc = {"bufferView": len(self.views) - 1, "componentType": component, "count": len(arr), "type": gl_type}
        if normalized:
            acc["normalized"] = True
        if gl_type == "VEC3" and component == 5126:
            acc["min"] = arr.min(0).tolist()
            acc["max"] = arr.max(0).tolist()
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def write(self, path: Path, doc: dict) -> Path:
        doc = dict(doc, asset={"version": "2.0"}, buffers=[{"byteLength": len(self.bin)}],
                   bufferViews=self.views, accessors=self.accessors)
        js = json.dumps(doc).encode()
        js += b" " * (-len(js) % 4)
        binary = bytes(self.bin) + bytes(-len(self.bin) % 4)
        total = 12 + 8 + len(js) + 8 + len(binary)
        path.write_bytes(struct.pack("<4sII", b"glTF", 2, total) + struct.pack("<II", len(js), 0x4E4F534A) + js
                         + struct.pack("<II", len(binary), 0x004E4942) + binary)
        return path


def _rz(deg: float) -> np.ndarray:
    a = np.radians(deg) / 2
    return np.array([0.0, 0.0, np.sin(a), np.cos(a)])


def _two_bone_glb(path: Path, nan_weight=False) -> Path:
    """Armature (scale 2) -> root joint (origin) -> tip joint (0, 1, 0), plus a rigid cube-less
    triangle under the tip and a skinned mesh of two primitives.

    The tip's node TRS is rotated 30 deg (a stored pose that is NOT the bind pose, as in the
    Quaternius files); the inverse bind matrices say the bind pose is unrotated.
    Clip "bend": tip rotation about +Z 0 -> 90 deg over t = 0..1 (LINEAR), root translation
    (0,0,0) then (1,0,0) from t = 0.5 (STEP).
    """
    b = _Builder()
    # primitive 0: a column on the y axis (root / blend / tip); primitive 1: two tip vertices
    p0 = np.array([[0, 0, 0], [0, 1, 0], [0, 2, 0]], np.float32)
    p1 = np.array([[1, 2, 0], [0, 2, 1], [0, 2, -1]], np.float32)
    j0 = np.array([[0, 1, 0, 0], [0, 1, 0, 0], [1, 0, 0, 0]], np.uint8)
    w0 = np.array([[255, 0, 0, 0], [128, 127, 0, 0], [255, 0, 0, 0]], np.uint8)  # normalised ubyte
    j1 = np.array([[1, 0, 0, 0]] * 3, np.uint16)
    w1 = np.array([[0.5, 0.5, 0, 0], [1, 0, 0, 0], [1, 0, 0, 0]], np.float32)  # 0.5 tip + 0.5 root
    # JOINTS_1/WEIGHTS_1 on primitive 1: a second set that moves half of vertex 0's weight
    j1b = np.array([[0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0]], np.uint16)
    w1b = np.array([[0.0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0]], np.float32)
    if nan_weight:
        w1[1] = [np.nan, 0, 0, 0]
    rigid = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0]], np.float32)
    ibm = np.stack([np.eye(4), np.linalg.inv(trs_matrix([0, 1, 0], [0, 0, 0, 1], [1, 1, 1]))]).astype(np.float32)
    ibm = ibm.transpose(0, 2, 1).reshape(2, 16)  # column-major
    times = np.array([[0.0], [1.0]], np.float32)
    rots = np.stack([_rz(0), _rz(90)]).astype(np.float32)
    step_t = np.array([[0.0], [0.5]], np.float32)
    trans = np.array([[0, 0, 0], [1, 0, 0]], np.float32)
    a = {
        "p0": b.add(p0, "VEC3", 5126, stride=16),  # interleaved-style stride
        "j0": b.add(j0, "VEC4", 5121), "w0": b.add(w0, "VEC4", 5121, normalized=True),
        "i0": b.add(np.array([0, 1, 2], np.uint16), "SCALAR", 5123),
        "p1": b.add(p1, "VEC3", 5126), "j1": b.add(j1, "VEC4", 5123), "w1": b.add(w1, "VEC4", 5126),
        "j1b": b.add(j1b, "VEC4", 5123), "w1b": b.add(w1b, "VEC4", 5126),
        "pr": b.add(rigid, "VEC3", 5126),
        "ibm": b.add(ibm, "MAT4", 5126),
        "t": b.add(times, "SCALAR", 5126), "r": b.add(rots, "VEC4", 5126),
        "st": b.add(step_t, "SCALAR", 5126), "tr": b.add(trans, "VEC3", 5126),
    }
    doc = {
        "scene": 0,
        "scenes": [{"nodes": [0, 3]}],
        "nodes": [
            {"name": "Armature", "scale": [2, 2, 2], "children": [1]},
            {"name": "root", "children": [2]},
            {"name": "tip", "translation": [0, 1, 0], "rotation": _rz(30).tolist(), "children": [4]},
            {"name": "body", "mesh": 0, "skin": 0, "translation": [5, 5, 5]},  # ignored (glTF spec)
            {"name": "hat", "mesh": 1, "translation": [0, 0.5, 0]},  # rigid, under the tip
        ],
        "meshes": [
            {"name": "body", "primitives": [
                {"attributes": {"POSITION": a["p0"], "JOINTS_0": a["j0"], "WEIGHTS_0": a["w0"]}, "indices": a["i0"]},
                {"attributes": {"POSITION": a["p1"], "JOINTS_0": a["j1"], "WEIGHTS_0": a["w1"],
                                "JOINTS_1": a["j1b"], "WEIGHTS_1": a["w1b"]}},
            ]},
            {"name": "hat", "primitives": [{"attributes": {"POSITION": a["pr"]}}]},
        ],
        "skins": [{"joints": [1, 2], "inverseBindMatrices": a["ibm"], "skeleton": 1}],
        "animations": [{"name": "bend", "samplers": [
            {"input": a["t"], "output": a["r"], "interpolation": "LINEAR"},
            {"input": a["st"], "output": a["tr"], "interpolation": "STEP"},
        ], "channels": [
            {"sampler": 0, "target": {"node": 2, "path": "rotation"}},
            {"sampler": 1, "target": {"node": 1, "path": "translation"}},
        ]}],
    }
    return b.write(path, doc)


def _rot_z(deg: float, v: np.ndarray) -> np.ndarray:
    return v @ quat_to_matrix(_rz(deg)).T


# ----------------------------------------------------------------------------- hand-built file


@pytest.fixture
def two_bone(tmp_path) -> Path:
    return _two_bone_glb(tmp_path / "two_bone.glb")


def test_structure_and_rest(two_bone):
    c = load_rigged(two_bone)
    assert c.joint_names == ["root", "tip"]
    assert c.joint_parents.tolist() == [-1, 0]
    assert c.n_verts == 9 and c.faces.tolist() == [[0, 1, 2], [3, 4, 5], [6, 7, 8]]
    assert [p[3] for p in c.primitives] == ["skinned", "skinned", "rigid"]
    # bind pose in world: the armature's x2 scale, the skinned node's own transform ignored
    mesh = np.array([[0, 0, 0], [0, 1, 0], [0, 2, 0], [1, 2, 0], [0, 2, 1], [0, 2, -1]], float)
    np.testing.assert_allclose(c.rest[:6], 2 * mesh, atol=1e-6)
    # the rigid hat follows the tip: in bind, tip unrotated -> hat at 2 * ((0,1,0) + (0,0.5,0) + v)
    hat = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0]])
    np.testing.assert_allclose(c.rest[6:], 2 * (hat + [0, 1.5, 0]), atol=1e-6)
    np.testing.assert_array_equal(c.pose(), c.rest)
    # weights: normalised ubyte (128 + 127 = 255), both JOINTS/WEIGHTS sets, rigid weight 1
    w = c.weights()
    np.testing.assert_allclose(w[1], [128 / 255, 127 / 255], atol=1e-6)
    np.testing.assert_allclose(w[3], [0.5, 0.5], atol=1e-6)
    np.testing.assert_allclose(w[6:], [[0, 1]] * 3)
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-6)
    assert c.labels().tolist() == [0, 0, 1, 0, 1, 1, 1, 1, 1]  # argmax (ties -> lowest id)


def test_pose_known_answer(two_bone):
    c = load_rigged(two_bone)
    clip = c.clip("bend")
    assert (clip.start, clip.end) == (0.0, 1.0)
    # t = 1: tip rotated 90 deg about +Z about (0,1,0); STEP root translation (1,0,0) active
    p = c.pose("bend", 1.0)
    tip = lambda v: _rot_z(90, np.asarray(v, float) - [0, 1, 0]) + [0, 1, 0]  # noqa: E731
    shift = np.array([1.0, 0, 0])
    np.testing.assert_allclose(p[0], 2 * shift, atol=1e-6)  # on the root
    np.testing.assert_allclose(p[2], 2 * (tip([0, 2, 0]) + shift), atol=1e-6)
    np.testing.assert_allclose(p[4], 2 * (tip([0, 2, 1]) + shift), atol=1e-6)
    blend = 0.5 * (np.array([1, 2, 0.0]) + tip([1, 2, 0]))  # vertex 3: half root, half tip
    np.testing.assert_allclose(p[3], 2 * (blend + shift), atol=1e-6)
    hat = tip(np.array([[0, 1.5, 0], [0.1, 1.5, 0], [0, 1.6, 0]]))
    np.testing.assert_allclose(p[6:], 2 * (hat + shift), atol=1e-6)
    # t = 0.25: slerp -> 22.5 deg, STEP translation still (0,0,0)
    p = c.pose("bend", 0.25)
    tip22 = _rot_z(22.5, np.array([0, 1.0, 0])) + [0, 1, 0]
    np.testing.assert_allclose(p[2], 2 * tip22, atol=1e-6)
    # before the first / after the last key: clamped
    np.testing.assert_allclose(c.pose("bend", -3.0), c.pose("bend", 0.0))
    np.testing.assert_allclose(c.pose("bend", 9.0), c.pose("bend", 1.0))
    # t = 0: the clip poses the bind pose (tip unrotated), not the file's 30-deg node TRS
    np.testing.assert_allclose(c.pose("bend", 0.0), c.rest, atol=1e-6)


def test_nan_weights_are_repaired_and_reported(tmp_path):
    c = load_rigged(_two_bone_glb(tmp_path / "nan.glb", nan_weight=True))
    assert np.isfinite(c.joint_weight).all()
    np.testing.assert_allclose(c.weights()[4], [0, 1], atol=1e-6)  # the valid tip weight remains
    assert any("NaN" in r for r in c.report)
    assert np.isfinite(c.pose("bend", 0.7)).all()


def test_bad_files_raise_input_error(tmp_path, two_bone):
    junk = tmp_path / "junk.glb"
    junk.write_bytes(b"hello")
    with pytest.raises(InputError, match="junk.glb"):
        load_rigged(junk)
    cut = tmp_path / "cut.glb"
    cut.write_bytes(two_bone.read_bytes()[:-200])
    with pytest.raises(InputError, match="cut.glb"):
        load_rigged(cut)
    with pytest.raises(InputError, match="cannot read"):
        load_rigged(tmp_path / "missing.glb")
    with pytest.raises(InputError, match="no clip named 'dance'"):
        load_rigged(two_bone).clip("dance")
    draco = tmp_path / "draco.gltf"
    draco.write_text(json.dumps({"asset": {"version": "2.0"}, "extensionsRequired": ["KHR_draco_mesh_compression"]}))
    with pytest.raises(InputError, match="compressed"):
        load_rigged(draco)


def test_interpolation_helpers():
    q0, q1 = _rz(0), _rz(120)
    np.testing.assert_allclose(slerp(q0, q1, 0.5), _rz(60), atol=1e-12)
    np.testing.assert_allclose(abs(np.dot(slerp(q0, -q1, 0.25), _rz(30))), 1.0, atol=1e-12)  # shortest path
    step = Channel(0, "translation", np.array([0.0, 1.0]), np.array([[0.0, 0, 0], [2.0, 0, 0]]), "STEP")
    np.testing.assert_allclose(step.sample(0.99), [0, 0, 0])
    np.testing.assert_allclose(step.sample(1.0), [2, 0, 0])
    # CUBICSPLINE: hits the keys; zero tangents give smoothstep between them
    vals = np.array([[[0, 0, 0], [0, 0, 0], [0, 0, 0]], [[0, 0, 0], [1, 0, 0], [0, 0, 0]]], float)
    cub = Channel(0, "translation", np.array([0.0, 2.0]), vals, "CUBICSPLINE")
    np.testing.assert_allclose(cub.sample(2.0), [1, 0, 0])
    np.testing.assert_allclose(cub.sample(0.5), [3 * 0.25**2 - 2 * 0.25**3, 0, 0])
    for deg in (0.0, 45.0, 179.0, -100.0):
        r = quat_to_matrix(_rz(deg) if deg else np.array([0.3, -0.2, 0.5, 0.78]))
        np.testing.assert_allclose(quat_to_matrix(matrix_to_quat(r)), r, atol=1e-12)
    t, q, s = decompose(trs_matrix([1, 2, 3], _rz(40), [2, 3, 4]))
    np.testing.assert_allclose(t, [1, 2, 3])
    np.testing.assert_allclose(q, _rz(40), atol=1e-12)
    np.testing.assert_allclose(s, [2, 3, 4])


def test_retarget_onto_itself_is_identity(two_bone):
    c = load_rigged(two_bone)
    again = retarget_clip("bend", c, c)
    for t in (0.0, 0.3, 0.8):
        np.testing.assert_allclose(c.pose(again, t), c.pose("bend", t), atol=1e-9)
    assert isinstance(again, Clip) and again.name == "bend"


# ----------------------------------------------------------------------------- real files


def _files(shared_dir: Path) -> list[Path]:
    root = shared_dir / "data" / "characters"
    return sorted(p for p in root.rglob("*.gl*") if not p.name.startswith("Med_"))


def _spec_pose(path: Path, c, clip, t, sel) -> np.ndarray:
    """The glTF-spec formula written out independently for a one-skin, all-skinned file:
    ``sum_k w_k G_j IBM_j v`` with the raw inverse binds and the raw mesh-space vertices."""
    raw = path.read_bytes()
    n_json = struct.unpack_from("<I", raw, 12)[0]
    doc = json.loads(raw[20 : 20 + n_json])
    binary = raw[20 + n_json + 8 :]
    skin = doc["skins"][0]
    acc = doc["accessors"][skin["inverseBindMatrices"]]
    view = doc["bufferViews"][acc["bufferView"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    ibm = np.frombuffer(binary, "<f4", 16 * acc["count"], start).reshape(-1, 4, 4).transpose(0, 2, 1)
    world = c.world_matrices(clip, t)
    g = world[np.asarray(skin["joints"])] @ ibm  # skin order == c.joints order for one skin
    out = []
    for v in sel:
        m = sum(w * g[j] for j, w in zip(c.joint_index[v], c.joint_weight[v]))
        out.append(m[:3, :3] @ c.mesh_vertices[v] + m[:3, 3])
    return np.asarray(out)


@pytest.mark.shared
def test_real_files_load_and_pose(shared_dir):
    files = _files(shared_dir)
    assert len(files) == 51
    n_poses = 0
    for f in files:
        c = load_rigged(f)
        assert c.n_verts == sum(p[2] for p in c.primitives)
        assert np.isfinite(c.rest).all() and np.isfinite(c.joint_weight).all()
        bound = c.bound
        np.testing.assert_allclose(c.joint_weight[bound].sum(1), 1.0, atol=1e-6)
        lab = c.labels()
        assert lab.max() < c.n_joints and ((lab >= 0) == bound).all()
        size = np.linalg.norm(np.ptp(c.rest[bound], axis=0))
        e = unique_edges(c.faces)
        e = e[bound[e[:, 0]] & bound[e[:, 1]]]
        rest_len = np.linalg.norm(c.rest[e[:, 0]] - c.rest[e[:, 1]], axis=1)
        e, rest_len = e[rest_len > 1e-9], rest_len[rest_len > 1e-9]
        for clip in c.clips[:: max(1, len(c.clips) // 6)]:  # about 6 clips a file, spread
            p = c.pose(clip, 0.5 * (clip.start + clip.end))
            assert np.isfinite(p).all(), (f, clip.name)
            ratio = np.linalg.norm(np.ptp(p[bound], axis=0)) / size  # bounding-box diagonal
            if (f.name, clip.name) != ("snake-with-8-animations.glb", "Coiled"):  # coils to 1/3
                assert 0.5 < ratio < 2.0, (f.name, clip.name, ratio)
            stretch = np.median(np.linalg.norm(p[e[:, 0]] - p[e[:, 1]], axis=1) / rest_len)
            assert 0.8 < stretch < 1.25, (f.name, clip.name, stretch)  # LBS keeps edges ~rigid
            n_poses += 1
    assert n_poses > 200


@pytest.mark.shared
def test_real_bind_pose_and_spec_formula(shared_dir):
    root = shared_dir / "data" / "characters"
    # KayKit's "T-Pose" clip is the bind pose: skinned and rigid (weapons, hats) vertices alike
    k = load_rigged(root / "kaykit_adventurers/adventurers/Knight.glb")
    np.testing.assert_allclose(k.pose("T-Pose", 0.0), k.rest, atol=1e-5)
    assert sum(p[2] for p in k.primitives if p[3] == "rigid") == 3308  # MANIFEST.md
    # Mesh2Motion's "Rest Pose" clip: within 0.5 % of the height
    h = load_rigged(root / "mesh2motion/human/human-mesh2motion-with-37-animations.glb")
    clip = h.clip("Rest Pose")
    d = np.linalg.norm(h.pose(clip, clip.start) - h.rest, axis=1).max()
    assert d < 0.005 * np.ptp(h.rest[:, 1])
    # the wasp's 6 NaN-weight vertices are repaired and reported (MANIFEST.md)
    w = load_rigged(root / "quaternius/misc/EasyEnemy_Wasp.glb")
    assert any(r.startswith("6 vertices had NaN") for r in w.report)
    # LBS vs. the spec formula from raw inverse binds, on a Quaternius rig whose stored node
    # pose is not its bind pose, on a sample of vertices
    path = root / "quaternius/misc/KnightCharacter.glb"
    q = load_rigged(path)
    assert len(q.inverse_bind) == 2 and all(p[3] == "skinned" for p in q.primitives)
    clip = q.clip(3)
    t = 0.4 * clip.end
    sel = np.arange(0, q.n_verts, 37)
    ref = _spec_pose(path, q, clip, t, sel)
    np.testing.assert_allclose(q.pose(clip, t)[sel], ref, atol=1e-6 * np.ptp(q.rest))
    # the node TRS of this file is another pose: its T-pose bind is much wider than tall
    ext = np.ptp(q.rest, axis=0)
    assert ext[0] > ext[1]


@pytest.mark.shared
def test_real_exact_pair_retarget_equals_own_clip(shared_dir):
    root = shared_dir / "data" / "characters" / "kaykit_adventurers" / "adventurers"
    knight, barb = load_rigged(root / "Knight.glb"), load_rigged(root / "Barbarian.glb")
    clip = knight.clip("Walking_A")
    moved = retarget_clip(clip, knight, barb, translation_scale=1.0)
    for t in (clip.start, 0.37 * clip.end, clip.end):
        np.testing.assert_allclose(barb.pose(moved, t), barb.pose("Walking_A", t), atol=1e-5)
