"""An OBJ target's look (its MTL materials' colours) read on the triangles of its loaded mesh and
kept by the rigged GLB export, on hand-made files: material runs, colours, alpha, and the notes on
what cannot be kept (a missing library, an undefined material, texture maps)."""

from __future__ import annotations

import numpy as np
import pytest

from sfpt_warp.mesh import load_mesh
from sfpt_warp.mesh.gltf_file import read_gltf
from sfpt_warp.mesh.obj_look import obj_look
from test_export import assert_valid_glb
from test_gltf_look import _png

pytestmark = pytest.mark.filterwarnings("ignore::sfpt_warp.transfer.TransferWarning")

MTL = """# two colours, one half transparent, one textured
newmtl red
Kd 0.8 0.1 0.05
d 1.0
newmtl glass blue
Kd 0.1 0.2 0.9
d 0.5
newmtl printed
Kd 0.9 0.9 0.9
map_Kd printed.png
"""


def _quads(nx=4, ny=7):
    """(nx·ny, 3) vertices of an upright grid (1 unit tall), its (nx−1)(ny−1) quads row by row."""
    x, y = np.meshgrid(np.linspace(-0.2, 0.2, nx), np.linspace(0.0, 1.0, ny))
    v = np.stack([x.ravel(), y.ravel(), 0.05 * np.sin(3 * y.ravel())], 1)
    i = np.arange(nx * ny).reshape(ny, nx)
    quads = np.stack([i[:-1, :-1], i[:-1, 1:], i[1:, 1:], i[1:, :-1]], -1).reshape(-1, 4)
    return v, quads


def _write(path, v, polys, blocks, mtllib="look.mtl", mtl=MTL, uv=None):
    """An OBJ of ``v`` and the polygons, ``blocks`` = [(usemtl name or None, number of polygons)];
    ``uv``: (N, 2) one ``vt`` per vertex (corner j/j), else the corners name vt lines that do not exist."""
    lines = [f"mtllib {mtllib}"] if mtllib else []
    lines += [f"v {a!r} {b!r} {c!r}" for a, b, c in v.tolist()]
    lines += [f"vt {a!r} {b!r}" for a, b in ([] if uv is None else np.asarray(uv).tolist())]
    k = 0
    for name, count in blocks:
        if name is not None:
            lines.append(f"usemtl {name}")
        lines += ["f " + " ".join(f"{int(j) + 1}/{int(j) + 1}" for j in p) for p in polys[k:k + count]]
        k += count
    path.write_text("\n".join(lines) + "\n")
    if mtl is not None and mtllib:
        (path.parent / mtllib).write_text(mtl)
    return path


def test_materials_on_the_loaded_triangles(tmp_path):
    """Quads (two triangles each) in blocks: no material, red, half-transparent blue, red again;
    the runs cover the loaded faces in order, one glTF material per MTL material used."""
    v, quads = _quads()
    path = _write(tmp_path / "t.obj", v, quads, [(None, 2), ("red", 5), ("glass blue", 6), ("red", 5)])
    mesh = load_mesh(path)
    look, notes = obj_look(mesh)
    assert notes == [] and len(mesh.faces) == 2 * len(quads)
    assert look.primitives == [(0, 4, None), (4, 10, 0), (14, 12, 1), (26, 10, 0)]
    assert sum(c for _, c, _ in look.primitives) == len(mesh.faces)
    red, blue = look.materials
    assert red["name"] == "red" and red["pbrMetallicRoughness"]["baseColorFactor"] == [0.8, 0.1, 0.05, 1.0]
    assert "alphaMode" not in red
    assert blue["name"] == "glass blue" and blue["pbrMetallicRoughness"]["baseColorFactor"] == [0.1, 0.2, 0.9, 0.5]
    assert blue["alphaMode"] == "BLEND" and blue["pbrMetallicRoughness"]["metallicFactor"] == 0.0
    assert look.uvs == {} and look.images == [] and look.textures == []


def test_pentagons_fan_like_the_loader(tmp_path):
    """A pentagon is three triangles for the loader and for the material runs."""
    ring = [[np.cos(a), 1 + np.sin(a), 0.0] for a in np.linspace(0, 2 * np.pi, 6)[:-1]]
    v = np.array(ring + [[3, 0, 0], [3, 1, 0], [4, 0, 0]])
    path = _write(tmp_path / "p.obj", v, [[0, 1, 2, 3, 4], [5, 6, 7]], [("red", 1), ("glass blue", 1)])
    look, _ = obj_look(load_mesh(path))
    assert look.primitives == [(0, 3, 0), (3, 1, 1)]


def test_notes_and_nothing_to_keep(tmp_path):
    v, quads = _quads()
    # texture maps: the colour is kept, the map is not, and the note says so
    look, notes = obj_look(load_mesh(_write(tmp_path / "a.obj", v, quads, [("printed", len(quads))])))
    assert look.materials[0]["pbrMetallicRoughness"]["baseColorFactor"] == [0.9, 0.9, 0.9, 1.0]
    assert len(notes) == 1 and "texture maps of 1 material are not carried" in notes[0] and "a.obj" in notes[0]
    # a material the library does not define: white, named in the note
    look, notes = obj_look(load_mesh(_write(tmp_path / "b.obj", v, quads, [("red", 3), ("chrome", len(quads) - 3)])))
    assert look.materials[1] == {"name": "chrome", "pbrMetallicRoughness": {
        "baseColorFactor": [1.0, 1.0, 1.0, 1.0], "metallicFactor": 0.0, "roughnessFactor": 1.0}}
    assert len(notes) == 1 and "chrome is not defined" in notes[0]
    # the library missing: every material white, one note naming it
    look, notes = obj_look(load_mesh(_write(tmp_path / "c.obj", v, quads, [("red", len(quads))],
                                            mtllib="gone.mtl", mtl=None)))
    assert look.materials[0]["pbrMetallicRoughness"]["baseColorFactor"] == [1.0, 1.0, 1.0, 1.0]
    assert len(notes) == 1 and "gone.mtl was not found" in notes[0]
    # nothing to keep: no usemtl; another format; a file changed since it was loaded
    assert obj_look(load_mesh(_write(tmp_path / "d.obj", v, quads, [(None, len(quads))]))) == (None, [])
    from sfpt_warp.mesh.io import save_mesh

    save_mesh(tmp_path / "e.ply", v, load_mesh(tmp_path / "d.obj").faces)
    assert obj_look(load_mesh(tmp_path / "e.ply")) == (None, [])
    changed = load_mesh(tmp_path / "a.obj")
    _write(tmp_path / "a.obj", v, quads[:-1], [("printed", len(quads) - 1)])
    assert obj_look(changed) == (None, [])


def test_a_texture_is_kept_where_every_vertex_has_one_uv(tmp_path):
    """One vt per vertex (vertices split at seams, as glTF tools write OBJ): the map's image is
    embedded, the coordinates go per vertex with v flipped, the factor is white (the map replaces
    Kd). A vertex with two different vt, no vt at all, or a missing image: colour only, a note."""
    v, quads = _quads()
    uv = np.random.default_rng(0).uniform(0, 1, (len(v), 2))
    png = _png((200, 30, 10))
    (tmp_path / "printed.png").write_bytes(png)
    blocks = [("red", 6), ("printed", len(quads) - 6)]
    look, notes = obj_look(load_mesh(_write(tmp_path / "t.obj", v, quads, blocks, uv=uv)))
    assert notes == [] and look.images == [(png, "image/png", "printed.png")]
    assert look.textures == [{"sampler": 0, "source": 0}] and len(look.samplers) == 1
    np.testing.assert_allclose(look.uvs[0], np.stack([uv[:, 0], 1 - uv[:, 1]], 1), atol=1e-7)
    red, printed = look.materials
    assert "baseColorTexture" not in red["pbrMetallicRoughness"]
    assert printed["pbrMetallicRoughness"]["baseColorTexture"] == {"index": 0}
    assert printed["pbrMetallicRoughness"]["baseColorFactor"] == [1.0, 1.0, 1.0, 1.0]
    # a seam on a shared vertex: the last face names another vt for vertex 1
    text = (tmp_path / "t.obj").read_text() + "vt 0.5 0.5\nf 1/1 2/-1 6/6\n"
    (tmp_path / "seam.obj").write_text(text)
    look, notes = obj_look(load_mesh(tmp_path / "seam.obj"))
    assert look.images == [] and look.uvs == {}
    assert len(notes) == 1 and "shared across UV seams" in notes[0]
    assert look.materials[1]["pbrMetallicRoughness"]["baseColorFactor"] == [0.9, 0.9, 0.9, 1.0]
    # no texture coordinates at all
    _, notes = obj_look(load_mesh(_write(tmp_path / "none.obj", v, quads, blocks)))
    assert len(notes) == 1 and "have no texture coordinates" in notes[0]
    # the image missing
    (tmp_path / "printed.png").unlink()
    look, notes = obj_look(load_mesh(_write(tmp_path / "t.obj", v, quads, blocks, uv=uv)))
    assert look.images == [] and look.materials[1]["pbrMetallicRoughness"]["baseColorFactor"] == [0.9, 0.9, 0.9, 1.0]
    assert len(notes) == 1 and "texture image of material printed is missing" in notes[0]


def test_transfer_result_keeps_the_obj_colours(tmp_path, capsys):
    """A transfer onto the OBJ, saved as .glb: one primitive per material run, the MTL colours, the
    skin on the file's vertices; the CLI says the look was kept and warns about texture maps."""
    from _transfer_meshes import save_weights, seeded_model
    from sfpt_warp.cli import main
    from sfpt_warp.export import load_rigged_glb
    from sfpt_warp.mesh.io import save_mesh
    from sfpt_warp.transfer import PoseTransfer, TransferWarning

    v, quads = _quads(6, 12)
    target = _write(tmp_path / "t.obj", v, quads, [("red", 20), ("glass blue", 20), ("printed", len(quads) - 40)])
    posed = v + np.array([0.0, 0.0, 0.1]) * v[:, 1:2]
    faces = load_mesh(target).faces
    with pytest.warns(TransferWarning, match="texture maps of 1 material"):
        res = PoseTransfer(seeded_model(1), "cpu").transfer((v, faces), (posed, faces), target)
        res.save(tmp_path / "r.glb")
    js = read_gltf(tmp_path / "r.glb").json
    assert [p.get("material") for p in js["meshes"][0]["primitives"]] == [0, 1, 2]
    assert [m["name"] for m in js["materials"]] == ["red", "glass blue", "printed"]
    assert js["materials"][1]["pbrMetallicRoughness"]["baseColorFactor"] == [0.1, 0.2, 0.9, 0.5]
    assert load_rigged_glb(tmp_path / "r.glb").vertices.shape == v.shape  # the file's vertices, no more
    assert_valid_glb(tmp_path / "r.glb")  # where the Khronos validator is installed
    res.save(tmp_path / "plain.glb", look=False)
    assert [m["name"] for m in read_gltf(tmp_path / "plain.glb").json["materials"]] == ["matte"]
    rest, pose = tmp_path / "rest.obj", tmp_path / "pose.obj"
    save_mesh(rest, v, faces)
    save_mesh(pose, posed, faces)
    weights = save_weights(seeded_model(1), tmp_path / "w.safetensors")
    assert main(["transfer", "--source-rest", str(rest), "--source-posed", str(pose), "--target", str(target),
                 "--out", str(tmp_path / "o.glb"), "--weights", weights, "--device", "cpu"]) == 0
    cap = capsys.readouterr()
    assert "the target's look kept: 3 materials, 0 images, 3 primitives" in cap.out
    assert "texture maps of 1 material are not carried" in cap.err


def test_transfer_result_keeps_the_obj_texture(tmp_path):
    """The same onto a textured OBJ with one vt per vertex: the GLB embeds the image and carries
    TEXCOORD_0 on the file's vertices (and passes the Khronos validator where it is installed)."""
    from _transfer_meshes import seeded_model
    from sfpt_warp.export import load_rigged_glb
    from sfpt_warp.transfer import PoseTransfer

    v, quads = _quads(6, 12)
    uv = np.random.default_rng(1).uniform(0, 1, (len(v), 2))
    png = _png((10, 200, 30))
    (tmp_path / "printed.png").write_bytes(png)
    target = _write(tmp_path / "t.obj", v, quads, [("red", 20), ("printed", len(quads) - 20)], uv=uv)
    faces = load_mesh(target).faces
    posed = v + np.array([0.0, 0.0, 0.1]) * v[:, 1:2]
    res = PoseTransfer(seeded_model(1), "cpu").transfer((v, faces), (posed, faces), target)
    res.save(tmp_path / "r.glb")
    doc = read_gltf(tmp_path / "r.glb")
    js = doc.json
    assert len(js["images"]) == 1 and js["textures"] == [{"sampler": 0, "source": 0}]
    prims = js["meshes"][0]["primitives"]
    assert [p["material"] for p in prims] == [0, 1]
    np.testing.assert_allclose(doc.accessor(prims[0]["attributes"]["TEXCOORD_0"]),
                               np.stack([uv[:, 0], 1 - uv[:, 1]], 1), atol=1e-6)
    assert load_rigged_glb(tmp_path / "r.glb").vertices.shape == v.shape
    assert_valid_glb(tmp_path / "r.glb")  # where the Khronos validator is installed


def test_posed_obj_keeps_the_target_file(tmp_path):
    """A transfer onto an OBJ written to .obj in another folder: a copy of the target file with the
    posed positions (vertex colours after them kept), its materials (mtllib re-pointed so it still
    resolves), texture coordinates, groups and quads kept, normals dropped; read back, exactly the
    result's vertices and the target's faces. ``look=False``, or a target file changed since:
    the plain writer."""
    from sfpt_warp.motion import transfer_sequence
    from sfpt_warp.mesh.obj_posed import save_posed_obj
    from sfpt_warp.transfer import PoseTransfer, TransferWarning
    from _transfer_meshes import seeded_model

    v, quads = _quads(6, 12)
    uv = np.random.default_rng(2).uniform(0, 1, (len(v), 2))
    lines = ["# a target", "mtllib look.mtl", "o body"] + [f"v {a!r} {b!r} {c!r} 0.5 0.25 1" for a, b, c in v.tolist()]
    lines += [f"vt {a!r} {b!r}" for a, b in uv.tolist()] + ["vn 0 0 1"]
    lines += ["usemtl red"] + [f"f {' '.join(f'{j + 1}/{j + 1}/1' for j in q)}" for q in quads[:20]]
    lines += ["g rest", "usemtl glass blue"] + [f"f {' '.join(f'{j + 1}//1' for j in q)}" for q in quads[20:]]
    target = tmp_path / "in" / "t.obj"
    target.parent.mkdir()
    target.write_text("\n".join(lines) + "\n")
    (target.parent / "look.mtl").write_text(MTL)
    tgt = load_mesh(target)
    posed = v + np.array([0.0, 0.0, 0.1]) * v[:, 1:2]
    pt = PoseTransfer(seeded_model(1), "cpu")
    res = pt.transfer((v, tgt.faces), (posed, tgt.faces), target)
    out = tmp_path / "out" / "r.obj"
    out.parent.mkdir()
    res.save(out)
    text = out.read_text().splitlines()
    assert "mtllib r.mtl" in text  # the materials copied beside it; their texture missing: re-pointed
    assert "map_Kd ../in/printed.png" in (out.parent / "r.mtl").read_text().splitlines()
    assert "newmtl glass blue" in (out.parent / "r.mtl").read_text()
    png = _png((1, 2, 3))
    (target.parent / "printed.png").write_bytes(png)  # present: copied beside the copy, named there
    res.save(out)
    assert "map_Kd printed.png" in (out.parent / "r.mtl").read_text().splitlines()
    assert (out.parent / "printed.png").read_bytes() == png
    assert [t for t in text if t.split()[:1] in (["usemtl"], ["o"], ["g"], ["vt"])] == \
        [t for t in lines if t.split()[:1] in (["usemtl"], ["o"], ["g"], ["vt"])]
    assert not any(t.startswith("vn") for t in text)
    faces = [t for t in text if t.startswith("f ")]
    assert faces[0] == "f " + " ".join(f"{j + 1}/{j + 1}" for j in quads[0]) and faces[-1] == "f " + " ".join(
        str(j + 1) for j in quads[-1])
    assert all(t.endswith(" 0.5 0.25 1") for t in text if t.startswith("v "))
    back = load_mesh(out)
    np.testing.assert_array_equal(back.vertices, res.vertices)
    np.testing.assert_array_equal(back.faces, tgt.faces)
    look, notes = obj_look(back)  # the copy's materials read like the original's
    assert notes == [] and [m["name"] for m in look.materials] == ["red", "glass blue"]
    # an animation: one posed copy per frame
    seq = transfer_sequence(pt, (v, tgt.faces), [posed, posed * 1.01], target)
    files = seq.save(tmp_path / "out" / "anim.obj")
    assert [f.name for f in files] == ["anim_0000.obj", "anim_0001.obj"]
    assert all("usemtl red" in f.read_text() and "mtllib anim.mtl" in f.read_text() for f in files)
    assert (tmp_path / "out" / "anim.mtl").is_file()
    # in the target's own folder the library line stays as it is, and no copy is made
    res.save(target.parent / "posed.obj")
    assert "mtllib look.mtl" in (target.parent / "posed.obj").read_text().splitlines()
    assert not (target.parent / "posed.mtl").exists()
    np.testing.assert_array_equal(load_mesh(files[1]).vertices, seq.vertices[1])
    # look=False: the plain writer
    res.save(tmp_path / "out" / "plain.obj", look=False)
    assert "usemtl" not in (tmp_path / "out" / "plain.obj").read_text()
    # the target changed since it was read: plain, with a warning; the writer itself refuses
    assert not save_posed_obj(tmp_path / "x.obj", target, v[:-1])
    target.write_text("\n".join(lines[:3] + lines[4:]) + "\n")
    with pytest.warns(TransferWarning, match="changed since it was read"):
        res.save(tmp_path / "out" / "changed.obj")
    assert "usemtl" not in (tmp_path / "out" / "changed.obj").read_text()
