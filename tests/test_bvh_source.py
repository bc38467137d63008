"""A BVH clip as the source (sfpt_warp.bvh_source, `sfpt transfer --source-posed clip.bvh`): anny's
reference body posed with a hand-written Bandai-Namco-style walk, then transferred."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import trimesh

from sfpt_warp.cli import main
from sfpt_warp.demo import ASSETS_DIR
from sfpt_warp.mesh import load_mesh

# (name, parent, offset (m, +Y up, +X the character's left, +Z front)); "<x>_End" = End Site
JOINTS = [
    ("Hips", None, (0.0, 0.95, 0.0)), ("Spine", "Hips", (0.0, 0.10, 0.0)), ("Chest", "Spine", (0.0, 0.20, 0.0)),
    ("Neck", "Chest", (0.0, 0.25, 0.0)), ("Head", "Neck", (0.0, 0.10, 0.0)), ("Head_End", "Head", (0.0, 0.15, 0.0)),
]
for side, x in (("L", 1.0), ("R", -1.0)):
    arm, leg = f"UpperArm_{side}", f"UpperLeg_{side}"
    JOINTS += [
        (f"Shoulder_{side}", "Chest", (0.05 * x, 0.20, 0.0)), (arm, f"Shoulder_{side}", (0.12 * x, 0.0, 0.0)),
        (f"LowerArm_{side}", arm, (0.28 * x, 0.0, 0.0)), (f"Hand_{side}", f"LowerArm_{side}", (0.25 * x, 0.0, 0.0)),
        (f"Hand_{side}_End", f"Hand_{side}", (0.08 * x, 0.0, 0.0)),
        (leg, "Hips", (0.09 * x, -0.05, 0.0)), (f"LowerLeg_{side}", leg, (0.0, -0.42, 0.0)),
        (f"Foot_{side}", f"LowerLeg_{side}", (0.0, -0.42, 0.0)), (f"Toes_{side}", f"Foot_{side}", (0.0, -0.06, 0.12)),
        (f"Toes_{side}_End", f"Toes_{side}", (0.0, 0.0, 0.05)),
    ]
ROOT_CHANNELS = "6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"

# The same body as a Mixamo rig (three spine joints, HeadTop_End and LeftToe_End as joints, no
# fingers), in centimetres, every name under the "mixamorig:" namespace; MIXAMO_ROLES names the
# joints walk_bvh moves.
MIXAMO_JOINTS = [
    ("Hips", None, (0.0, 95.0, 0.0)), ("Spine", "Hips", (0.0, 10.0, 0.0)), ("Spine1", "Spine", (0.0, 10.0, 0.0)),
    ("Spine2", "Spine1", (0.0, 10.0, 0.0)), ("Neck", "Spine2", (0.0, 25.0, 0.0)), ("Head", "Neck", (0.0, 10.0, 0.0)),
    ("HeadTop_End", "Head", (0.0, 15.0, 0.0)), ("HeadTop_End_End", "HeadTop_End", (0.0, 1.0, 0.0)),
]
for side, x in (("Left", 1.0), ("Right", -1.0)):
    MIXAMO_JOINTS += [
        (f"{side}Shoulder", "Spine2", (5 * x, 20.0, 0.0)), (f"{side}Arm", f"{side}Shoulder", (12 * x, 0.0, 0.0)),
        (f"{side}ForeArm", f"{side}Arm", (28 * x, 0.0, 0.0)), (f"{side}Hand", f"{side}ForeArm", (25 * x, 0.0, 0.0)),
        (f"{side}Hand_End", f"{side}Hand", (8 * x, 0.0, 0.0)),
        (f"{side}UpLeg", "Hips", (9 * x, -5.0, 0.0)), (f"{side}Leg", f"{side}UpLeg", (0.0, -42.0, 0.0)),
        (f"{side}Foot", f"{side}Leg", (0.0, -42.0, 0.0)), (f"{side}ToeBase", f"{side}Foot", (0.0, -6.0, 12.0)),
        (f"{side}Toe_End", f"{side}ToeBase", (0.0, 0.0, 5.0)), (f"{side}Toe_End_End", f"{side}Toe_End", (0.0, 0.0, 1.0)),
    ]
MIXAMO_JOINTS = [(f"mixamorig:{n}", None if p is None else f"mixamorig:{p}", o) for n, p, o in MIXAMO_JOINTS]
MIXAMO_ROLES = {"Hips": "mixamorig:Hips", "UpperLeg_L": "mixamorig:LeftUpLeg", "UpperLeg_R": "mixamorig:RightUpLeg",
                "LowerLeg_L": "mixamorig:LeftLeg", "LowerLeg_R": "mixamorig:RightLeg",
                "UpperArm_L": "mixamorig:LeftArm", "UpperArm_R": "mixamorig:RightArm"}


def walk_bvh(n_frames: int = 24, fps: float = 30.0, speed: float = 1.2, joints=JOINTS, roles=None,
             unit: float = 1.0) -> str:
    """A BVH text: the hips travel +Z at ``speed`` m/s, thighs swing ±25°, knees bend, arms down.
    ``joints``: (name, parent, offset) in file units (``unit`` metres each); ``roles``: the file's
    names of the moved joints (default the Bandai names of JOINTS)."""
    roles = roles or {n: n for n in ("Hips", "UpperLeg_L", "UpperLeg_R", "LowerLeg_L", "LowerLeg_R",
                                     "UpperArm_L", "UpperArm_R")}
    kids: dict = {}
    for name, parent, _ in joints:
        kids.setdefault(parent, []).append(name)
    offsets = {n: o for n, _, o in joints}
    order: list[str] = []
    lines = ["HIERARCHY"]

    def emit(name: str, depth: int) -> None:
        pad = "  " * depth
        if name not in kids:  # a leaf: an End Site
            offset = " ".join(map(str, offsets[name]))
            lines.extend([f"{pad}End Site", f"{pad}{{", f"{pad}  OFFSET {offset}", f"{pad}}}"])
            return
        lines.append(f"{pad}{'ROOT' if depth == 0 else 'JOINT'} {name}")
        lines.extend([f"{pad}{{", f"{pad}  OFFSET {' '.join(map(str, offsets[name]))}"])
        chans = ROOT_CHANNELS if depth == 0 else "3 Zrotation Xrotation Yrotation"
        lines.append(f"{pad}  CHANNELS {chans}")
        order.append(name)
        for k in kids.get(name, []):
            emit(k, depth + 1)
        lines.append(f"{pad}}}")

    emit(roles["Hips"], 0)
    lines += ["MOTION", f"Frames: {n_frames}", f"Frame Time: {1.0 / fps:.8f}"]
    for f in range(n_frames):
        ph = 2 * math.pi * f / 16
        rot = {n: [0.0, 0.0, 0.0] for n in order}  # Z, X, Y degrees
        rot[roles["UpperLeg_L"]][1], rot[roles["UpperLeg_R"]][1] = -25 * math.sin(ph), 25 * math.sin(ph)
        rot[roles["LowerLeg_L"]][1] = 30 * max(0.0, math.sin(ph))
        rot[roles["LowerLeg_R"]][1] = 30 * max(0.0, -math.sin(ph))
        rot[roles["UpperArm_L"]][0], rot[roles["UpperArm_R"]][0] = -70.0, 70.0  # T-pose arms down by the sides
        vals = [0.0, 0.95 / unit, speed * f / fps / unit] + rot[roles["Hips"]]
        for n in order[1:]:
            vals += rot[n]
        lines.append(" ".join(f"{v:.6f}" for v in vals))
    return "\n".join(lines) + "\n"


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    p = tmp_path_factory.mktemp("bvh") / "walk.bvh"
    p.write_text(walk_bvh())
    return p


@pytest.fixture
def anny():
    return pytest.importorskip("anny")


def test_without_anny_a_bvh_source_says_what_to_install(walk, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(__import__("sys").modules, "anny", None)  # import anny -> ImportError
    argv = ["transfer", "--source-posed", str(walk), "--target", str(ASSETS_DIR / "target_child.ply"),
            "--out", str(tmp_path / "o.obj"), "--device", "cpu"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("sfpt: error: ") and "pip install -e '.[data]'" in err, err


def test_the_clip_poses_anny_and_keeps_its_travel(walk, anny):
    from sfpt_warp.bvh_source import bvh_source

    src = bvh_source(walk)
    assert src.skeleton == "bandai" and src.fps == 30.0 and src.frames.shape == (24, len(src.rest), 3)
    assert abs(src.rest[:, 1].min()) < 1e-9 and 1.4 < np.ptp(src.rest[:, 1]) < 2.0  # standing on y = 0, metres
    # the clip's travel in anny's leg lengths: forward (+Z after facing frame 0 to the front)
    path = src.frames.mean(1) - src.rest.mean(0)
    assert path[-1, 2] - path[0, 2] > 0.5 and abs(path[-1, 0] - path[0, 0]) < 0.05
    # the legs swing: each frame is a real pose, not the rest moved
    spread = np.linalg.norm(src.frames - src.frames.mean(1, keepdims=True) - (src.rest - src.rest.mean(0)), axis=2)
    assert spread.max() > 0.05
    half = bvh_source(walk, fps=15.0)
    assert half.fps == 15.0 and len(half.frames) == 12
    np.testing.assert_allclose(half.frames[1], src.frames[2], atol=1e-9)


def test_a_mixamo_clip_is_read(tmp_path, anny):
    """The same walk on a Mixamo rig ("mixamorig:" names, centimetres, three spine joints, no
    fingers: the hands point at their End Sites): read as a Mixamo skeleton, it poses anny exactly
    as the Bandai-named walk does (same bone directions, same travel in leg lengths)."""
    from sfpt_warp.bvh_source import bvh_source

    bandai, mixamo = tmp_path / "bandai.bvh", tmp_path / "mixamo.bvh"
    bandai.write_text(walk_bvh())
    mixamo.write_text(walk_bvh(joints=MIXAMO_JOINTS, roles=MIXAMO_ROLES, unit=0.01))
    a, b = bvh_source(bandai), bvh_source(mixamo)
    assert b.skeleton == "mixamo" and b.frames.shape == a.frames.shape
    h = np.ptp(a.rest[:, 1])
    assert np.linalg.norm(b.frames - a.frames, axis=-1).max() < 1e-6 * h


def test_cli_transfers_the_walk_and_refuses_what_does_not_fit(walk, anny, tmp_path, capsys):
    """`sfpt transfer --source-posed walk.bvh`: one mesh per frame, the target walking forward by
    the clip's travel (scaled by the hip heights); --source-rest / --clip with a BVH, no
    --source-rest without one, an unknown skeleton: exit 2 with the file and the fix."""
    tgt = load_mesh(ASSETS_DIR / "target_child.ply")
    out = tmp_path / "walk.obj"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["transfer", "--source-posed", str(walk), "--target", str(ASSETS_DIR / "target_child.ply"),
                     "--out", str(out), "--device", "cpu"]) == 0
    said = capsys.readouterr().out
    assert "24 frames of" in said and "bandai skeleton" in said
    first, last = (load_mesh(tmp_path / f"walk_{i:04d}.obj").vertices for i in (0, 23))
    assert last.shape == tgt.vertices.shape
    assert (last.mean(0) - first.mean(0))[2] > 0.3 * np.ptp(tgt.vertices[:, 1])

    # a Z-up target (--up +z applies to the target; the BVH body keeps its own +Y up): the same
    # result, in the target file's axes
    from sfpt_warp.mesh import save_mesh

    zup = tmp_path / "child_zup.obj"
    save_mesh(zup, tgt.vertices, tgt.faces, up="+z", front="-y")  # written in Z-up axes (Blender's)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["transfer", "--source-posed", str(walk), "--target", str(zup), "--up", "+z", "--front=-y",
                     "--out", str(tmp_path / "z.obj"), "--device", "cpu"]) == 0
    capsys.readouterr()
    z_last = load_mesh(tmp_path / "z_0023.obj", up="+z", front="-y").vertices  # back in the project frame
    np.testing.assert_allclose(z_last, last, atol=1e-4 * np.ptp(tgt.vertices[:, 1]))

    bad = tmp_path / "pelvis.bvh"
    bad.write_text("HIERARCHY\nROOT Pelvis\n{\nOFFSET 0 0 0\nCHANNELS 3 Xposition Yposition Zposition\n}\n"
                   "MOTION\nFrames: 1\nFrame Time: 0.1\n0 0 0\n")
    static = tmp_path / "static.glb"  # a glTF without animation: one posed mesh, which needs its rest
    m = load_mesh(ASSETS_DIR / "source_wave.ply")
    trimesh.Trimesh(m.vertices, m.faces, process=False).export(static)
    base = ["transfer", "--target", str(ASSETS_DIR / "target_child.ply"), "--out", str(tmp_path / "o.obj"),
            "--device", "cpu"]
    for extra, msg in (
            (["--source-posed", str(static)], f"{static}: holds no animation, so as --source-posed it is one posed mesh"),
            (["--source-posed", str(walk), "--source-rest", str(ASSETS_DIR / "source_rest.ply")], "drop --source-rest"),
            (["--source-posed", str(walk), "--clip", "Run"], "drop --clip"),
            (["--source-posed", str(ASSETS_DIR / "source_wave.ply")], "--source-rest is needed"),
            (["--source-posed", str(bad)], "unknown skeleton")):
        assert main(base + extra) == 2, extra
        err = capsys.readouterr().err.strip().splitlines()
        assert err[-1].startswith("sfpt: error: ") and msg in err[-1] and "Traceback" not in "\n".join(err), err
