"""A glTF target's look (materials, textures, texture coordinates, vertex colours) read on the rows
of its loaded mesh and kept by the rigged GLB export, on a hand-made two-material file."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
from PIL import Image

from sfpt_warp.errors import InputError
from sfpt_warp.export import _Bin, _glb_bytes, export_rigged_glb, load_rigged_glb, skin_glb
from sfpt_warp.mesh import load_mesh
from sfpt_warp.mesh.gltf_file import read_gltf
from sfpt_warp.mesh.gltf_look import gltf_look, image_mime
from test_export import assert_valid_glb

_FLOAT, _UINT = 5126, 5125
pytestmark = pytest.mark.filterwarnings("ignore::sfpt_warp.transfer.TransferWarning")


def _png(rgb) -> bytes:
    out = io.BytesIO()
    Image.new("RGB", (4, 2), rgb).save(out, format="PNG")
    return out.getvalue()


def _grid(nx, ny, x0, y0):
    """(nx·ny, 3) vertices of a flat grid in z = 0, (2(nx−1)(ny−1), 3) CCW faces."""
    x, y = np.meshgrid(np.linspace(x0, x0 + 0.4, nx), np.linspace(y0, y0 + 1.0, ny))
    v = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], 1)
    i = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, 1:].ravel(), i[1:, :-1].ravel()
    return v, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


@pytest.fixture()
def textured(tmp_path):
    """A GLB with two mesh nodes: a textured grid (material 0: a PNG base colour through
    KHR_texture_transform, TEXCOORD_0) and, moved by its node, a vertex-coloured grid (material 1,
    KHR_materials_emissive_strength, COLOR_0, no texture coordinates)."""
    rng = np.random.default_rng(0)
    v0, f0 = _grid(4, 6, -0.5, 0.0)
    v1, f1 = _grid(3, 5, 0.0, 0.0)
    uv0 = rng.uniform(0, 1, (len(v0), 2))
    col1 = rng.uniform(0, 1, (len(v1), 4))
    n0 = np.stack([0.3 * v0[:, 0], np.zeros(len(v0)), np.full(len(v0), 2.0)], 1)  # not unit length
    png = _png((200, 30, 10))
    b = _Bin()
    p0 = {"attributes": {"POSITION": b.add(v0, _FLOAT, "VEC3", bounds=True), "TEXCOORD_0": b.add(uv0, _FLOAT, "VEC2"),
                         "NORMAL": b.add(n0, _FLOAT, "VEC3")},
          "indices": b.add(f0.reshape(-1), _UINT, "SCALAR"), "material": 0}
    p1 = {"attributes": {"POSITION": b.add(v1, _FLOAT, "VEC3", bounds=True), "COLOR_0": b.add(col1, _FLOAT, "VEC4")},
          "indices": b.add(f1.reshape(-1), _UINT, "SCALAR"), "material": 1}
    image_view = b.add_bytes(png)
    materials = [
        {"name": "skin", "pbrMetallicRoughness": {"baseColorTexture": {
            "index": 0, "extensions": {"KHR_texture_transform": {"scale": [2.0, 1.0]}}}, "metallicFactor": 0.0}},
        {"name": "glow", "emissiveFactor": [1.0, 0.5, 0.0],
         "extensions": {"KHR_materials_emissive_strength": {"emissiveStrength": 3.0}}},
    ]
    doc = {
        "asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0, 1]}],
        "nodes": [{"mesh": 0, "name": "body", "rotation": [0.0, np.sin(np.pi / 4), 0.0, np.cos(np.pi / 4)]},
                  {"mesh": 1, "name": "lamp", "translation": [0.5, 0.0, 0.0]}],
        "meshes": [{"primitives": [p0]}, {"primitives": [p1]}],
        "materials": materials, "textures": [{"sampler": 0, "source": 0}],
        "samplers": [{"magFilter": 9728}], "images": [{"bufferView": image_view, "mimeType": "image/png", "name": "tex"}],
        "extensionsUsed": ["KHR_texture_transform", "KHR_materials_emissive_strength"],
        "extensionsRequired": ["KHR_texture_transform"],
        "accessors": b.accessors, "bufferViews": b.views, "buffers": [{"byteLength": b.offset}],
    }
    path = tmp_path / "textured.glb"
    path.write_bytes(_glb_bytes(doc, b.data()))
    turned = n0 @ np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])  # R_y(90°) applied
    return {"path": path, "uv0": uv0, "col1": col1, "png": png, "f0": f0, "f1": f1, "n0": len(v0),
            "materials": materials, "normals0": turned / np.linalg.norm(turned, axis=1, keepdims=True)}


def test_look_on_the_loaded_rows(textured):
    mesh = load_mesh(textured["path"])
    n0, n = textured["n0"], len(mesh.vertices)
    look = gltf_look(mesh)
    assert look.primitives == [(0, len(textured["f0"]), 0), (len(textured["f0"]), len(textured["f1"]), 1)]
    assert set(look.uvs) == {0}
    np.testing.assert_array_equal(look.uvs[0][:n0], textured["uv0"].astype(np.float32))
    assert not look.uvs[0][n0:].any()  # the second piece has none
    np.testing.assert_array_equal(look.colors[n0:], textured["col1"].astype(np.float32))
    assert (look.colors[:n0] == 1).all() and look.colors.shape == (n, 4)
    # the first piece's normals turned with its node (90° about +Y) and made unit; none on the second
    np.testing.assert_allclose(look.normals[:n0], textured["normals0"], atol=1e-6)
    assert np.isnan(look.normals[n0:]).all()
    # the same file read Z-up: the normals follow the axes like the positions
    zup = gltf_look(load_mesh(textured["path"], up="+z", front="-y"))
    from sfpt_warp.mesh.io import axis_rotation

    np.testing.assert_allclose(zup.normals[:n0], textured["normals0"] @ axis_rotation("+z", "-y").T, atol=1e-6)
    assert look.images == [(textured["png"], "image/png", "tex")]
    assert look.materials == textured["materials"] and look.samplers == [{"magFilter": 9728}]
    assert look.extensions_used == ["KHR_materials_emissive_strength", "KHR_texture_transform"]
    assert look.extensions_required == ["KHR_texture_transform"]


def test_export_keeps_the_look(textured, tmp_path):
    """Two primitives with the file's materials over one set of attributes, the UVs, colours,
    image bytes and extensions as read; skinning unchanged; the Khronos validator (where found)
    reports nothing."""
    mesh = load_mesh(textured["path"])
    v, f = mesh.vertices, mesh.faces
    w = np.stack([v[:, 1] < 0.5, v[:, 1] >= 0.5], 1).astype(np.float64)
    c = np.array([v[w[:, 0] > 0].mean(0), v[w[:, 1] > 0].mean(0)])
    quats = np.zeros((2, 2, 4))
    quats[..., 3] = 1.0
    quats[1, 1] = (np.sin(0.3), 0.0, 0.0, np.cos(0.3))
    out = tmp_path / "out.glb"
    look = gltf_look(mesh)
    export_rigged_glb(out, v, f, w, c, quats, np.zeros((2, 2, 3)), look=look)
    doc = read_gltf(out)
    js = doc.json
    prims = js["meshes"][0]["primitives"]
    assert [p["material"] for p in prims] == [0, 1]
    assert prims[0]["attributes"] == prims[1]["attributes"]
    attrs = prims[0]["attributes"]
    np.testing.assert_array_equal(doc.accessor(attrs["TEXCOORD_0"]), look.uvs[0])
    np.testing.assert_array_equal(doc.accessor(attrs["COLOR_0"]), look.colors)
    written = doc.accessor(attrs["NORMAL"])
    np.testing.assert_allclose(written[:textured["n0"]], textured["normals0"], atol=1e-6)  # the file's
    from sfpt_warp.mesh.topology import vertex_normals

    np.testing.assert_allclose(written[textured["n0"]:], vertex_normals(v, f)[textured["n0"]:], atol=1e-6)  # computed
    assert js["materials"] == textured["materials"] and js["textures"] == [{"sampler": 0, "source": 0}]
    image = js["images"][0]
    view = js["bufferViews"][image["bufferView"]]
    assert doc.buffers[0][view["byteOffset"]:view["byteOffset"] + view["byteLength"]] == textured["png"]
    assert image["mimeType"] == "image/png" and js["extensionsRequired"] == ["KHR_texture_transform"]
    rig = load_rigged_glb(out)
    np.testing.assert_array_equal(rig.faces, f)
    plain = tmp_path / "plain.glb"
    export_rigged_glb(plain, v, f, w, c, quats, np.zeros((2, 2, 3)))
    np.testing.assert_allclose(skin_glb(rig), skin_glb(load_rigged_glb(plain)), atol=1e-6)
    assert "images" not in json.loads(json.dumps(read_gltf(plain).json))
    assert_valid_glb(out)  # where the Khronos validator is installed


def test_nothing_to_keep_and_broken_images(textured, tmp_path):
    from sfpt_warp.mesh.io import Mesh, save_mesh

    mesh = load_mesh(textured["path"])
    obj = tmp_path / "t.obj"
    save_mesh(obj, mesh.vertices, mesh.faces)
    assert gltf_look(load_mesh(obj)) is None  # not a glTF
    assert gltf_look(Mesh(mesh.vertices, mesh.faces)) is None  # no file
    torn = Mesh(mesh.vertices, mesh.faces, mesh.path, pieces=mesh.pieces[1:])  # pieces not tiling the rows
    assert gltf_look(torn) is None
    js = read_gltf(textured["path"])
    beside = json.loads(json.dumps(js.json))
    beside["images"] = [{"uri": "tex%20a.png"}]  # an image file beside the glTF, URI-escaped
    (tmp_path / "tex a.png").write_bytes(textured["png"])
    (tmp_path / "beside.glb").write_bytes(_glb_bytes(beside, js.buffers[0]))
    assert gltf_look(load_mesh(tmp_path / "beside.glb")).images == [(textured["png"], "image/png", None)]
    beside["images"] = [{"uri": "missing.png"}]
    bad = tmp_path / "bad.glb"
    bad.write_bytes(_glb_bytes(beside, js.buffers[0]))
    with pytest.raises(InputError, match="image 0: cannot read 'missing.png'"):
        gltf_look(load_mesh(bad))
    beside["images"] = [{"uri": "data:application/octet-stream;base64,d2hhdA=="}]  # b"what"
    bad.write_bytes(_glb_bytes(beside, js.buffers[0]))
    with pytest.raises(InputError, match="image 0: not a PNG, JPEG, WebP or KTX2 image"):
        gltf_look(load_mesh(bad))
    assert image_mime(b"\xff\xd8\xff\xe0") == "image/jpeg"
    with pytest.raises(ValueError):
        image_mime(b"what")


def test_transfer_result_keeps_the_target_look(textured, tmp_path):
    """PoseTransfer onto the textured GLB: the .glb result keeps its two materials and image;
    ``look=False`` writes the single matte material."""
    from _transfer_meshes import seeded_model
    from sfpt_warp.transfer import PoseTransfer

    src = load_mesh(textured["path"])
    posed = src.vertices + np.array([0.0, 0.0, 0.05]) * src.vertices[:, 1:2]
    model = seeded_model(1)
    res = PoseTransfer(model, "cpu").transfer(textured["path"], (posed, src.faces), textured["path"])
    res.save(tmp_path / "r.glb")
    js = read_gltf(tmp_path / "r.glb").json
    assert len(js["meshes"][0]["primitives"]) == 2 and len(js["images"]) == 1
    assert [m["name"] for m in js["materials"]] == ["skin", "glow"]
    res.save(tmp_path / "r_plain.glb", look=False)
    js = read_gltf(tmp_path / "r_plain.glb").json
    assert len(js["meshes"][0]["primitives"]) == 1 and "images" not in js
    assert [m["name"] for m in js["materials"]] == ["matte"]


def test_animation_keeps_the_target_look(textured, tmp_path):
    """``transfer_sequence`` onto the textured GLB: the animated .glb keeps its materials and
    image, and its skin reproduces the sequence's frames."""
    from _transfer_meshes import seeded_model
    from sfpt_warp.motion import transfer_sequence
    from sfpt_warp.transfer import PoseTransfer

    src = load_mesh(textured["path"])
    frames = [src.vertices + np.array([0.0, 0.0, a]) * src.vertices[:, 1:2] for a in (0.02, 0.05, 0.08)]
    seq = transfer_sequence(PoseTransfer(seeded_model(1), "cpu"), textured["path"], frames, textured["path"], fps=10.0)
    out = seq.save(tmp_path / "anim.glb")[0]
    js = read_gltf(out).json
    assert [p["material"] for p in js["meshes"][0]["primitives"]] == [0, 1] and len(js["images"]) == 1
    rig = load_rigged_glb(out)
    h = np.ptp(src.vertices[:, 1])
    assert np.abs(skin_glb(rig) - seq.vertices).max() < 0.01 * h  # top-4 skin within 1 % of the height


def test_cli_says_the_look_was_kept(textured, tmp_path, capsys):
    """``sfpt transfer --out X.glb`` onto a textured glTF says what it kept; onto an OBJ it does not."""
    from _transfer_meshes import save_weights, seeded_model
    from sfpt_warp.cli import main
    from sfpt_warp.mesh.io import save_mesh

    src = load_mesh(textured["path"])
    posed = tmp_path / "posed.obj"
    save_mesh(posed, src.vertices + np.array([0.0, 0.0, 0.05]) * src.vertices[:, 1:2], src.faces)
    weights = save_weights(seeded_model(1), tmp_path / "w.safetensors")
    base = ["transfer", "--source-rest", str(textured["path"]), "--source-posed", str(posed),
            "--weights", weights, "--device", "cpu"]
    assert main(base + ["--target", str(textured["path"]), "--out", str(tmp_path / "o.glb")]) == 0
    assert "the target's look kept: 2 materials, 1 image, 2 primitives" in capsys.readouterr().out
    obj = tmp_path / "t.obj"
    save_mesh(obj, src.vertices, src.faces)
    assert main(base + ["--target", str(obj), "--out", str(tmp_path / "o2.glb")]) == 0
    assert "look kept" not in capsys.readouterr().out
