"""Mesh reading / writing: vertex order kept per format, axis conventions, glTF scene graphs."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from sfpt_warp.errors import InputError
from sfpt_warp.mesh import axis_rotation, load_mesh, save_mesh
from sfpt_warp.mesh.gltf_file import node_local
from sfpt_warp.mesh.io import load_gltf_primitives, read_gltf


def _mesh(seed=0):
    """A small mesh with a known, non-sorted vertex order, an unreferenced vertex and float64
    values that float32 cannot hold exactly."""
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(9, 3)) * np.array([1.0, 2.0, 0.5]) + 1e-9
    f = np.array([[8, 3, 1], [1, 3, 5], [0, 7, 2], [2, 7, 6], [6, 5, 3]])  # vertex 4 unused
    return v, f


@pytest.mark.parametrize("ext,exact", [(".obj", True), (".off", True), (".ply", True),
                                       (".glb", False)])
def test_round_trip_keeps_order_and_values(tmp_path, ext, exact):
    v, f = _mesh()
    p = tmp_path / f"m{ext}"
    save_mesh(p, v, f)
    m = load_mesh(p)
    assert m.vertices.shape == v.shape and m.faces.shape == f.shape
    if exact:  # float64 text (17 digits) / binary double
        np.testing.assert_array_equal(m.vertices, v)
    else:  # glTF POSITION is float32
        np.testing.assert_array_equal(m.vertices, v.astype(np.float32).astype(np.float64))
    np.testing.assert_array_equal(m.faces, f)
    assert m.vertices.dtype == np.float64 and m.faces.dtype == np.int64


def test_stl_is_a_soup_of_corners(tmp_path):
    v, f = _mesh()
    save_mesh(tmp_path / "m.stl", v, f)
    m = load_mesh(tmp_path / "m.stl")
    # input order of an STL = the 3F corners, facet by facet
    np.testing.assert_array_equal(m.vertices, v[f].reshape(-1, 3).astype(np.float32))
    np.testing.assert_array_equal(m.faces, np.arange(3 * len(f)).reshape(-1, 3))


def test_ascii_stl_through_trimesh(tmp_path):
    text = ("solid t\n facet normal 0 0 1\n  outer loop\n   vertex 0 0 0\n   vertex 1 0 0\n"
            "   vertex 0 1 0\n  endloop\n endfacet\n facet normal 0 0 1\n  outer loop\n"
            "   vertex 1 0 0\n   vertex 1 1 0\n   vertex 0 1 0\n  endloop\n endfacet\nendsolid t\n")
    (tmp_path / "a.stl").write_text(text)
    m = load_mesh(tmp_path / "a.stl")
    np.testing.assert_array_equal(m.vertices, [[0, 0, 0], [1, 0, 0], [0, 1, 0],
                                               [1, 0, 0], [1, 1, 0], [0, 1, 0]])


def test_obj_polygons_groups_negative_indices_and_seams(tmp_path):
    text = """# quad + pentagon, uv seams in the face tokens, groups, negative indices
o first
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
vt 0 0
vt 1 1
f 1/1 2/2 3/1 4/2
o second
v 9 9 9
v 2 0 0
v 2 1 0
f -2//1 -1//1 3//1
f 1 2 6 7 3
"""
    (tmp_path / "p.obj").write_text(text)
    m = load_mesh(tmp_path / "p.obj")
    assert m.n_verts == 7  # every v line, the unreferenced one (9 9 9) included
    np.testing.assert_array_equal(m.vertices[4], [9, 9, 9])
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3], [5, 6, 2],
                                            [0, 1, 5], [0, 5, 6], [0, 6, 2]])
    assert [(p.name, p.face_start, p.face_count) for p in m.pieces] == [("first", 0, 2),
                                                                        ("second", 2, 4)]


def test_off_polygons_and_comments(tmp_path):
    (tmp_path / "q.off").write_text("OFF\n# comment\n5 2 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n"
                                    "2 2 2 # trailing\n4 0 1 2 3\n3 1 4 2\n")
    m = load_mesh(tmp_path / "q.off")
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3], [1, 4, 2]])
    np.testing.assert_array_equal(m.vertices[4], [2, 2, 2])


def test_ply_ascii_quads_keep_vertex_order(tmp_path):
    (tmp_path / "q.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\nproperty float y\n"
        "property float z\nelement face 2\nproperty list uchar int vertex_indices\nend_header\n"
        "0 0 0\n1 0 0\n1 1 0\n0 1 0\n2 2 2\n4 0 1 2 3\n3 1 4 2\n")
    m = load_mesh(tmp_path / "q.ply")
    np.testing.assert_array_equal(m.vertices, [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0],
                                               [2, 2, 2]])
    # PLY faces come in trimesh's order: compare as a set of triangles
    tri = {tuple(np.roll(t, -int(np.argmin(t)))) for t in m.faces.tolist()}
    assert tri == {(0, 1, 2), (0, 2, 3), (1, 4, 2)}


def test_axis_conventions():
    np.testing.assert_array_equal(axis_rotation("+y", "+z"), np.eye(3))
    r = axis_rotation("+z", "-y")  # anny / Blender: Z up, -Y front, +X left
    np.testing.assert_allclose(r @ [0, 0, 1], [0, 1, 0])
    np.testing.assert_allclose(r @ [0, -1, 0], [0, 0, 1])
    np.testing.assert_allclose(r @ [1, 0, 0], [1, 0, 0])
    for up in ("+x", "-x", "+y", "-y", "+z", "-z"):
        for front in ("+x", "-x", "+y", "-y", "+z", "-z"):
            if up[1] == front[1]:
                with pytest.raises(InputError):
                    axis_rotation(up, front)
                continue
            r = axis_rotation(up, front)
            np.testing.assert_allclose(r @ r.T, np.eye(3), atol=0)
            assert np.linalg.det(r) == pytest.approx(1.0)
    with pytest.raises(InputError, match="one of"):
        axis_rotation("up", "+z")


def test_declared_axes_round_trip(tmp_path):
    v, f = _mesh(1)
    z_up = v @ axis_rotation("+z", "-y")  # the same mesh written by a Z-up tool
    save_mesh(tmp_path / "z.obj", z_up, f)  # raw, no rotation
    m = load_mesh(tmp_path / "z.obj", up="+z", front="-y")
    np.testing.assert_allclose(m.vertices, v, atol=1e-12)
    # write back in the file's convention -> the original file values
    save_mesh(tmp_path / "back.obj", m.vertices, m.faces, up=m.up, front=m.front)
    np.testing.assert_allclose(load_mesh(tmp_path / "back.obj").vertices, z_up, atol=1e-12)
    np.testing.assert_allclose(m.to_file_frame(m.vertices), z_up, atol=1e-12)


# ----------------------------------------------------------------------------- glTF by hand
def _glb(doc: dict, blob: bytes) -> bytes:
    blob += b"\0" * (-len(blob) % 4)
    doc = dict(doc, buffers=[{"byteLength": len(blob)}])
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    body = struct.pack("<II", len(js), 0x4E4F534A) + js + struct.pack("<II", len(blob), 0x004E4942) + blob
    return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body


def _quat(axis, angle):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    return [*(a * np.sin(angle / 2)), np.cos(angle / 2)]


def _scene_file(tmp_path):
    """Two meshes, three mesh nodes (one instanced twice) under a transformed parent, a
    strided interleaved POSITION buffer, a triangle strip and uint8 indices."""
    tri = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], np.float32)
    # interleave POSITION with a fake 2-float attribute: byteStride 20
    inter = np.zeros((4, 5), np.float32)
    inter[:, :3] = tri
    inter[:, 3:] = 7.0
    b_pos = inter.tobytes()                                   # 80 bytes
    b_idx = np.array([0, 1, 2, 2, 1, 3], np.uint16).tobytes()  # 12 bytes
    b_strip = np.array([0, 1, 2, 3], np.uint8).tobytes() + b"\0" * 4
    blob = b_pos + b_idx + b_strip
    doc = {
        "asset": {"version": "2.0"},
        "scene": 0,
        "scenes": [{"nodes": [0, 4]}],
        "nodes": [
            {"name": "parent", "translation": [0, 0, 5], "rotation": _quat([0, 1, 0], np.pi / 2),
             "scale": [2, 2, 2], "children": [1, 2]},
            {"name": "a", "mesh": 0, "translation": [1, 0, 0]},
            {"name": "b", "mesh": 1, "matrix": [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 3, 0, 1]},
            {"name": "not_in_scene", "mesh": 0},
            {"name": "c", "mesh": 0, "scale": [1, -1, 1]},  # mirrored instance of mesh 0
        ],
        "meshes": [
            {"primitives": [{"attributes": {"POSITION": 0}, "indices": 1}]},
            {"primitives": [{"attributes": {"POSITION": 0}, "indices": 2, "mode": 5},
                            {"attributes": {"POSITION": 0}, "mode": 0}]},  # points: skipped
        ],
        "bufferViews": [
            {"buffer": 0, "byteOffset": 0, "byteLength": 80, "byteStride": 20},
            {"buffer": 0, "byteOffset": 80, "byteLength": 12},
            {"buffer": 0, "byteOffset": 92, "byteLength": 4},
        ],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": 4, "type": "VEC3"},
            {"bufferView": 1, "componentType": 5123, "count": 6, "type": "SCALAR"},
            {"bufferView": 2, "componentType": 5121, "count": 4, "type": "SCALAR"},
        ],
    }
    p = tmp_path / "scene.glb"
    p.write_bytes(_glb(doc, blob))
    return p, tri.astype(np.float64)


def test_gltf_node_transforms_and_order(tmp_path):
    p, tri = _scene_file(tmp_path)
    m = load_mesh(p)
    assert m.n_verts == 12 and m.n_faces == 2 + 2 + 2
    assert [pc.node for pc in m.pieces] == [1, 2, 4]  # ascending node index, node 3 not in scene

    def world(*mats):
        out = np.eye(4)
        for x in mats:
            out = out @ x
        return out

    r = np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], float)  # 90 deg about +Y
    parent = np.eye(4)
    parent[:3, :3] = 2 * r
    parent[:3, 3] = [0, 0, 5]
    t_a = np.eye(4)
    t_a[0, 3] = 1
    t_b = np.eye(4)
    t_b[1, 3] = 3
    h = np.c_[tri, np.ones(4)]
    np.testing.assert_allclose(m.vertices[0:4], (h @ world(parent, t_a).T)[:, :3], atol=1e-12)
    np.testing.assert_allclose(m.vertices[4:8], (h @ world(parent, t_b).T)[:, :3], atol=1e-12)
    np.testing.assert_allclose(m.vertices[8:12], tri * [1, -1, 1], atol=1e-12)
    np.testing.assert_array_equal(m.faces[:2], [[0, 1, 2], [2, 1, 3]])
    np.testing.assert_array_equal(m.faces[2:4], [[4, 5, 6], [5, 7, 6]])  # strip (spec order)
    np.testing.assert_array_equal(m.faces[4:], [[8, 10, 9], [10, 11, 9]])  # mirrored: flipped
    # winding stays outward: the mirrored copy's normals still point along +Z
    n = np.cross(m.vertices[m.faces[4:, 1]] - m.vertices[m.faces[4:, 0]],
                 m.vertices[m.faces[4:, 2]] - m.vertices[m.faces[4:, 0]])
    assert (n[:, 2] > 0).all()


def test_gltf_matches_trimesh_scene(tmp_path):
    """trimesh's own scene flattening gives the same point set (it orders geometry its way)."""
    import trimesh

    p, _ = _scene_file(tmp_path)
    m = load_mesh(p)
    scene = trimesh.load(str(p), process=False, maintain_order=True)
    ref = np.concatenate([g.vertices for g in scene.dump() if isinstance(g, trimesh.Trimesh)])
    key = lambda x: np.round(x, 9)[np.lexsort(np.round(x, 9).T)]  # noqa: E731
    np.testing.assert_allclose(key(m.vertices), key(ref), atol=1e-6)


def test_node_local_matrix_matches_trs():
    q = _quat([1, 2, 3], 0.7)
    node = {"translation": [1, 2, 3], "rotation": q, "scale": [2, 3, 4]}
    m = node_local(node)
    from scipy.spatial.transform import Rotation

    np.testing.assert_allclose(m[:3, :3], Rotation.from_quat(q).as_matrix() @ np.diag([2, 3, 4]),
                               atol=1e-12)
    np.testing.assert_allclose(m[:3, 3], [1, 2, 3])


def _skinned_file(tmp_path, rest_angle: float):
    """One triangle pair skinned to two joints (root at 'armature' scale x100); the file's
    rest TRS rotates joint 1 by ``rest_angle`` away from its bind pose."""
    v = np.array([[0, 0, 0], [0.01, 0, 0], [0, 0.01, 0], [0.01, 0.02, 0]], np.float32)
    joints = np.array([[0, 0, 0, 0], [0, 0, 0, 0], [1, 0, 0, 0], [1, 0, 0, 0]], np.uint8)
    weights = np.array([[1, 0, 0, 0]] * 4, np.float32)
    ibm = np.stack([np.eye(4), np.eye(4)]).astype(np.float32)
    ibm[1][1, 3] = -0.01  # joint 1 bound at y = 0.01 (in armature units)
    ibm_cm = ibm.transpose(0, 2, 1).copy()  # column-major
    idx = np.array([0, 1, 2, 2, 1, 3], np.uint16)
    blob = v.tobytes() + joints.tobytes() + weights.tobytes() + ibm_cm.tobytes() + idx.tobytes()
    o = np.cumsum([0, v.nbytes, joints.nbytes, weights.nbytes, ibm_cm.nbytes, idx.nbytes])
    doc = {
        "asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}],
        "nodes": [
            {"name": "armature", "scale": [100, 100, 100], "children": [1, 3]},
            {"name": "root", "children": [2]},
            {"name": "j1", "translation": [0, 0.01, 0], "rotation": _quat([0, 0, 1], rest_angle)},
            {"name": "body", "mesh": 0, "skin": 0, "translation": [50, 0, 0]},  # ignored (spec)
        ],
        "skins": [{"joints": [1, 2], "inverseBindMatrices": 3}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "JOINTS_0": 1, "WEIGHTS_0": 2},
                                    "indices": 4}]}],
        "bufferViews": [{"buffer": 0, "byteOffset": int(o[i]), "byteLength": int(o[i + 1] - o[i])}
                        for i in range(5)],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": 4, "type": "VEC3"},
            {"bufferView": 1, "componentType": 5121, "count": 4, "type": "VEC4"},
            {"bufferView": 2, "componentType": 5126, "count": 4, "type": "VEC4"},
            {"bufferView": 3, "componentType": 5126, "count": 2, "type": "MAT4"},
            {"bufferView": 4, "componentType": 5123, "count": 6, "type": "SCALAR"},
        ],
    }
    p = tmp_path / "skinned.glb"
    p.write_bytes(_glb(doc, blob))
    return p, v.astype(np.float64)


def test_gltf_skinned_bind_rest_node_raw(tmp_path):
    p, v = _skinned_file(tmp_path, rest_angle=np.pi / 2)
    bind = load_mesh(p).vertices
    np.testing.assert_allclose(bind, 100 * v, atol=1e-9)  # bind shape placed by the armature
    rest = load_mesh(p, skinned="rest").vertices
    np.testing.assert_allclose(rest[:2], 100 * v[:2], atol=1e-9)  # joint 0: not rotated
    # joint 1 rotated 90 deg about +Z around its head at y = 1 (armature x100)
    head = np.array([0, 1.0, 0])
    rz = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    np.testing.assert_allclose(rest[2:], (100 * v[2:] - head) @ rz.T + head, atol=1e-6)
    np.testing.assert_allclose(load_mesh(p, skinned="raw").vertices, v, atol=0)
    node = load_mesh(p, skinned="node").vertices  # the spec-ignored node transform applied
    np.testing.assert_allclose(node, 100 * (v + [50, 0, 0]), atol=1e-6)
    # with the rest TRS equal to the bind pose, bind == rest
    p2, _ = _skinned_file(tmp_path, rest_angle=0.0)
    np.testing.assert_allclose(load_mesh(p2).vertices, load_mesh(p2, skinned="rest").vertices,
                               atol=1e-9)
    with pytest.raises(InputError, match="skinned="):
        load_mesh(p, skinned="posed")


# ----------------------------------------------------------------------------- bad files
def test_bad_files_raise_input_error_naming_the_file(tmp_path):
    with pytest.raises(InputError, match="missing.obj: file not found"):
        load_mesh(tmp_path / "missing.obj")
    (tmp_path / "x.fbx").write_text("x")
    with pytest.raises(InputError, match="unsupported mesh format"):
        load_mesh(tmp_path / "x.fbx")
    (tmp_path / "bad.obj").write_text("v 0 0 0\nv 1 nope 0\n")
    with pytest.raises(InputError, match=r"bad.obj: line 2"):
        load_mesh(tmp_path / "bad.obj")
    (tmp_path / "range.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")
    with pytest.raises(InputError, match="out of range"):
        load_mesh(tmp_path / "range.obj")
    (tmp_path / "empty.obj").write_text("# nothing\n")
    with pytest.raises(InputError, match="no vertices"):
        load_mesh(tmp_path / "empty.obj")
    for name in ("garbage.glb", "garbage.gltf", "garbage.ply", "garbage.stl", "garbage.off"):
        (tmp_path / name).write_bytes(b"\x00\x01garbage\xff" * 3)
        with pytest.raises(InputError, match=name):
            load_mesh(tmp_path / name)
    p, _ = _scene_file(tmp_path)
    (tmp_path / "trunc.glb").write_bytes(p.read_bytes()[:-60])
    with pytest.raises(InputError, match="trunc.glb"):
        load_mesh(tmp_path / "trunc.glb")
    (tmp_path / "d.gltf").write_text(json.dumps({"asset": {"version": "2.0"},
                                                 "extensionsRequired": ["KHR_draco_mesh_compression"]}))
    with pytest.raises(InputError, match="compressed"):
        load_mesh(tmp_path / "d.gltf")


def test_gltf_json_with_data_uri_and_sparse(tmp_path):
    import base64

    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    sp_idx = np.array([2], np.uint16).tobytes() + b"\0\0"
    sp_val = np.array([[5, 5, 5]], np.float32).tobytes()
    blob = pos.tobytes() + sp_idx + sp_val
    doc = {"asset": {"version": "2.0"}, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
           "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}],
           "buffers": [{"byteLength": len(blob),
                        "uri": "data:application/octet-stream;base64," + base64.b64encode(blob).decode()}],
           "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": 36},
                           {"buffer": 0, "byteOffset": 36, "byteLength": 4},
                           {"buffer": 0, "byteOffset": 40, "byteLength": 12}],
           "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3",
                          "sparse": {"count": 1, "indices": {"bufferView": 1, "componentType": 5123},
                                     "values": {"bufferView": 2}}}]}
    (tmp_path / "s.gltf").write_text(json.dumps(doc))
    m = load_mesh(tmp_path / "s.gltf")
    np.testing.assert_array_equal(m.vertices, [[0, 0, 0], [1, 0, 0], [5, 5, 5]])
    np.testing.assert_array_equal(m.faces, [[0, 1, 2]])  # no indices: sequential


# ----------------------------------------------------------------------------- real files
@pytest.mark.shared
def test_real_characters_load_with_declared_vertex_counts(shared_dir):
    """Every shared character with geometry: vertex count = the sum of its scene mesh nodes'
    POSITION accessor counts, and the same rest vertices as the rigged reader."""
    files = sorted((shared_dir / "data" / "characters").rglob("*.gl*"))
    assert files
    checked = 0
    for path in files[::5] + [f for f in files if f.name == "Knight.glb"]:
        doc = read_gltf(path)
        js = doc.json
        if not js.get("meshes"):
            with pytest.raises(InputError, match="no vertices"):
                load_mesh(path)
            continue
        prims = load_gltf_primitives(doc)
        declared = sum(js["accessors"][js["meshes"][js["nodes"][pr.node]["mesh"]]["primitives"]
                                       [pr.primitive]["attributes"]["POSITION"]]["count"]
                       for pr in prims)
        m = load_mesh(path)
        assert m.n_verts == declared == sum(pc.vertex_count for pc in m.pieces)
        assert np.isfinite(m.vertices).all() and m.faces.max() < m.n_verts
        checked += 1
    assert checked >= 5


@pytest.mark.shared
def test_real_character_agrees_with_rig_reader(shared_dir):
    from sfpt_warp.rig.gltf import load_rigged

    for name in ("quaternius/misc/KnightCharacter.glb", "singles/Fox_Classic.glb"):
        path = shared_dir / "data" / "characters" / name
        m = load_mesh(path)
        r = load_rigged(path)
        np.testing.assert_allclose(m.vertices, r.rest, atol=1e-9 * np.ptp(m.vertices))
        np.testing.assert_array_equal(m.faces, r.faces)
