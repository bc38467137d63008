"""sfpt_warp.mesh.gltf_file: the one glTF container reader — accessors against the bytes written,
and every broken file an InputError that names it."""

import base64
import json
import struct

import numpy as np
import pytest

from sfpt_warp.errors import InputError
from sfpt_warp.mesh.gltf_file import node_local, primitive_faces, read_gltf, trs_matrix


def _glb(doc: dict, blob: bytes) -> bytes:
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    blob += b"\0" * (-len(blob) % 4)
    total = 12 + 8 + len(js) + 8 + len(blob)
    return (struct.pack("<4sII", b"glTF", 2, total) + struct.pack("<II", len(js), 0x4E4F534A) + js
            + struct.pack("<II", len(blob), 0x004E4942) + blob)


def _doc(n_bytes: int, accessors: list, views: list) -> dict:
    return {"asset": {"version": "2.0"}, "buffers": [{"byteLength": n_bytes}], "bufferViews": views,
            "accessors": accessors}


def test_accessors_strided_normalised_and_glb_equals_gltf(tmp_path):
    pos = np.arange(12, dtype=np.float32).reshape(4, 3)
    w = np.array([[255, 0], [128, 127], [0, 255], [51, 204]], dtype=np.uint8)
    inter = b"".join(p.tobytes() + x.tobytes() + b"\0\0" for p, x in zip(pos, w))  # 16-byte stride
    doc = _doc(len(inter), [{"bufferView": 0, "componentType": 5126, "count": 4, "type": "VEC3"},
                            {"bufferView": 0, "byteOffset": 12, "componentType": 5121, "count": 4,
                             "type": "VEC2", "normalized": True}],
               [{"buffer": 0, "byteLength": len(inter), "byteStride": 16}])
    (tmp_path / "a.glb").write_bytes(_glb(doc, inter))
    doc2 = json.loads(json.dumps(doc))
    doc2["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(inter).decode()
    (tmp_path / "a.gltf").write_text(json.dumps(doc2))
    for f in ("a.glb", "a.gltf"):
        g = read_gltf(tmp_path / f)
        np.testing.assert_array_equal(g.accessor(0), pos.astype(np.float64))
        np.testing.assert_allclose(g.accessor(1), w / 255.0)
        assert g.accessor(0) is not g.accessor(0)  # a new array each call


@pytest.mark.parametrize("bad, what", [
    (b"glTF\x02\x00\x00\x00", "truncated GLB header"),
    (b"{not json", "invalid JSON"),
    (json.dumps({"asset": {"version": "1.0"}}).encode(), "not a glTF 2.0"),
    (json.dumps({"asset": "2.0"}).encode(), "not a glTF 2.0"),
    (json.dumps({"asset": {"version": "2.0"}, "buffers": [3]}).encode(), "not a list of objects"),
    (json.dumps({"asset": {"version": "2.0"}, "extensionsRequired": ["KHR_draco_mesh_compression"]}).encode(),
     "compressed"),
])
def test_broken_files_name_the_file(tmp_path, bad, what):
    p = tmp_path / "broken.gltf"
    p.write_bytes(bad)
    with pytest.raises(InputError, match=what) as e:
        read_gltf(p)
    assert "broken.gltf" in str(e.value)
    with pytest.raises(InputError, match="cannot read"):
        read_gltf(tmp_path / "missing.glb")


def test_broken_accessors_and_faces(tmp_path):
    blob = np.arange(6, dtype=np.uint16).tobytes()
    doc = _doc(len(blob), [{"bufferView": 0, "componentType": 5123, "count": 6, "type": "SCALAR"},
                           {"bufferView": 0, "componentType": 5123, "count": 7, "type": "SCALAR"},
                           {"bufferView": 5, "componentType": 5123, "count": 1, "type": "SCALAR"},
                           {"bufferView": 0, "componentType": 1, "count": 1, "type": "SCALAR"}],
               [{"buffer": 0, "byteLength": len(blob)}])
    (tmp_path / "f.glb").write_bytes(_glb(doc, blob))
    g = read_gltf(tmp_path / "f.glb")
    for i, what in ((1, "runs past"), (2, "does not exist"), (3, "is broken"), (9, "does not exist")):
        with pytest.raises(InputError, match=what):
            g.accessor(i)
    np.testing.assert_array_equal(primitive_faces(g, {"indices": 0}, 6), [[0, 1, 2], [3, 4, 5]])
    np.testing.assert_array_equal(primitive_faces(g, {"indices": 0, "mode": 5}, 6)[:2], [[0, 1, 2], [1, 3, 2]])
    assert primitive_faces(g, {"indices": 0, "mode": 1}, 6) is None  # lines
    with pytest.raises(InputError, match="out of range"):
        primitive_faces(g, {"indices": 0}, 5)


def test_node_local_matrix_and_trs():
    m = trs_matrix([1, 2, 3], [0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)], [2, 2, 2])  # 90° about z
    np.testing.assert_allclose(m @ [1, 0, 0, 1], [1, 4, 3, 1], atol=1e-12)
    node = {"translation": [1, 2, 3], "rotation": [0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)], "scale": [2, 2, 2]}
    np.testing.assert_allclose(node_local(node), m, atol=1e-12)
    np.testing.assert_allclose(node_local({"matrix": m.T.ravel().tolist()}), m)  # column-major in the file
    np.testing.assert_array_equal(node_local({}), np.eye(4))


def _skinned_doc(tmp_path, ibms: list[np.ndarray], skins: list[list[int]], mesh_skins: list[int]):
    """Joints 0 (root: turned 30° about +Y, lifted 1) → 1 (child, 0.5 up, turned 40° about +Z),
    then one mesh node per entry of ``mesh_skins``; skin s uses the inverse binds listed for it."""
    blob = b"".join(m.T.astype(np.float32).tobytes() for m in ibms)  # column-major
    accessors, views, start = [], [], 0
    for s in skins:
        views.append({"buffer": 0, "byteOffset": start * 64, "byteLength": len(s) * 64})
        accessors.append({"bufferView": len(views) - 1, "componentType": 5126, "count": len(s), "type": "MAT4"})
        start += len(s)
    doc = _doc(len(blob), accessors, views)
    s30, c30 = np.sin(np.radians(15)), np.cos(np.radians(15))  # half angles: quaternions (xyzw)
    s40, c40 = np.sin(np.radians(20)), np.cos(np.radians(20))
    doc["nodes"] = [{"translation": [0, 1, 0], "rotation": [0, s30, 0, c30], "children": [1]},
                    {"translation": [0, 0.5, 0], "rotation": [0, 0, s40, c40]}]
    doc["nodes"] += [{"mesh": 0, "skin": k} for k in mesh_skins]
    doc["skins"] = [{"joints": s, "inverseBindMatrices": i} for i, s in enumerate(skins)]
    doc["scenes"] = [{"nodes": [0] + list(range(2, 2 + len(mesh_skins)))}]
    (tmp_path / "s.glb").write_bytes(_glb(doc, blob))
    return read_gltf(tmp_path / "s.glb"), doc["nodes"]


def test_skin_bind_frames_place_the_bind_pose_by_the_main_root(tmp_path):
    """Hand-made skins: frames = world where the node TRS is the bind pose; otherwise the bind
    shape follows the root rigidly (A = world(r) IBM_r, frames A IBM_j^-1); the first skin wins a
    shared joint and the disagreement is measured; singular and missing skins are InputErrors."""
    from sfpt_warp.mesh.gltf_file import skin_bind_frames

    def worlds(nodes):
        w0 = node_local(nodes[0])
        return {0: w0, 1: w0 @ node_local(nodes[1])}

    bind0 = np.eye(4)  # the bind pose: root at the origin, child 0.5 up, no turns
    bind1 = np.eye(4)
    bind1[1, 3] = 0.5
    ibm = [np.linalg.inv(bind0), np.linalg.inv(bind1)]
    doc, nodes = _skinned_doc(tmp_path, ibm, [[0, 1]], [0])
    w = worlds(nodes)
    placement, frames, worst = skin_bind_frames(doc, [0, 1, 2], {1: 0}, w.__getitem__)
    a = w[0] @ ibm[0]
    np.testing.assert_allclose(placement[2], a, atol=1e-7)
    np.testing.assert_allclose(frames[0], w[0], atol=1e-7)  # the root: its world matrix
    np.testing.assert_allclose(frames[1], a @ bind1, atol=1e-7)  # the child: rigid with the root
    assert not np.allclose(frames[1], w[1], atol=1e-3)  # not the file's (turned) child pose
    assert worst == 0.0

    # node TRS = the bind pose: every frame is the joint's world matrix, A the identity
    doc, nodes = _skinned_doc(tmp_path, [np.linalg.inv(m) for m in worlds(nodes).values()], [[0, 1]], [0])
    placement, frames, _ = skin_bind_frames(doc, [0, 1, 2], {1: 0}, worlds(nodes).__getitem__)
    np.testing.assert_allclose(placement[2], np.eye(4), atol=1e-6)
    for j in (0, 1):
        np.testing.assert_allclose(frames[j], worlds(nodes)[j], atol=1e-6)

    # a second skin with another bind for joint 1: the first skin's frame is kept, the gap measured
    other = bind1.copy()
    other[1, 3] = 0.6
    doc, nodes = _skinned_doc(tmp_path, ibm + [np.linalg.inv(bind0), np.linalg.inv(other)], [[0, 1], [0, 1]], [0, 1])
    placement, frames, worst = skin_bind_frames(doc, [0, 1, 2, 3], {1: 0}, worlds(nodes).__getitem__)
    assert sorted(placement) == [2, 3]
    np.testing.assert_allclose(frames[1], w[0] @ ibm[0] @ bind1, atol=1e-6)
    assert worst == pytest.approx(0.1, rel=1e-5)  # the 0.1 shift against a unit rotation block

    singular = np.eye(4)
    singular[0, 0] = 0.0
    doc, nodes = _skinned_doc(tmp_path, [ibm[0], singular], [[0, 1]], [0])
    with pytest.raises(InputError, match="inverse bind matrix 1 is singular") as e:
        skin_bind_frames(doc, [0, 1, 2], {1: 0}, worlds(nodes).__getitem__)
    assert "s.glb" in str(e.value)
    doc, nodes = _skinned_doc(tmp_path, ibm, [[0, 1]], [3])
    with pytest.raises(InputError, match="skin 3 does not exist"):
        skin_bind_frames(doc, [0, 1, 2], {1: 0}, worlds(nodes).__getitem__)
