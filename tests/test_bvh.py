"""BVH reader and forward kinematics: a hand-made file with hand-computed FK, errors, real files."""

from __future__ import annotations

import numpy as np
import pytest

from sfpt_warp.errors import InputError
from sfpt_warp.rig.bvh import forward_kinematics, parse_bvh, read_bvh, rest_positions

TINY = """HIERARCHY
ROOT Root
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Arm
  {
    OFFSET 1 0 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 2 0
    }
  }
}
MOTION
Frames: 3
Frame Time: 0.5
0 0 0 0 0 0 0 0 0
1 2 3 90 0 0 0 0 0
0 0 0 0 0 0 90 90 0
"""


def test_tiny_hierarchy_and_header():
    clip = parse_bvh(TINY)
    assert clip.names == ["Root", "Arm", "Arm_End"]
    assert clip.parents.tolist() == [-1, 0, 1]
    assert clip.channels[1] == ["Zrotation", "Xrotation", "Yrotation"]
    assert clip.channels[2] == []
    assert clip.n_frames == 3 and clip.frame_time == 0.5 and clip.fps == 2.0
    np.testing.assert_allclose(clip.offsets[2], [0, 2, 0])
    np.testing.assert_allclose(rest_positions(clip), [[0, 0, 0], [1, 0, 0], [1, 2, 0]])


def test_tiny_forward_kinematics_by_hand():
    pos, rot = forward_kinematics(parse_bvh(TINY))
    # frame 0: zero pose
    np.testing.assert_allclose(pos[0], [[0, 0, 0], [1, 0, 0], [1, 2, 0]], atol=1e-12)
    # frame 1: root at (1,2,3), turned 90° about Z: local x → y, local y → −x
    np.testing.assert_allclose(pos[1], [[1, 2, 3], [1, 3, 3], [-1, 3, 3]], atol=1e-12)
    np.testing.assert_allclose(rot[1, 0], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    # frame 2: Arm R = Rz(90) @ Rx(90) (listed order): (0,2,0) → Rx → (0,0,2) → Rz → (0,0,2).
    # (The reverse order would give (−2,0,0).)
    np.testing.assert_allclose(pos[2, 2], [1, 0, 2], atol=1e-12)
    for R in rot.reshape(-1, 3, 3):
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


def test_errors_name_the_problem(tmp_path):
    with pytest.raises(InputError, match="MOTION"):
        parse_bvh("HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\n}\n")
    with pytest.raises(InputError, match="truncated"):
        parse_bvh(TINY.replace("0 0 0 0 0 0 90 90 0\n", "0 0 0\n"))
    with pytest.raises(InputError, match="unknown channel"):
        parse_bvh(TINY.replace("Zrotation Xrotation Yrotation", "Zrotation Xrotation Wrotation"))
    bad = tmp_path / "missing.bvh"
    with pytest.raises(InputError, match="missing.bvh"):
        read_bvh(bad)


@pytest.mark.shared
@pytest.mark.parametrize("rel, fps, n_joints", [
    ("cmu/01_01.bvh", 120, 31),
    ("cmu/131_01.bvh", 120, 31),
    ("bandai-namco/dataset-1/dataset-1_bow_active_001.bvh", 30, 22),
])
def test_real_files_parse_and_bones_are_rigid(shared_dir, rel, fps, n_joints):
    path = shared_dir / "data" / "motion" / rel
    clip = read_bvh(path)
    header_frames = int([ln for ln in path.read_text().splitlines() if ln.startswith("Frames")][0].split(":")[1])
    assert clip.n_frames == header_frames
    assert abs(clip.fps - fps) < 0.01
    assert sum(not n.endswith("_End") for n in clip.names) == n_joints
    pos, _ = forward_kinematics(clip.frames(0, None, 7))
    assert np.isfinite(pos).all()
    # every bone keeps its length over the clip (rigid FK): |p_j − p_parent| = |offset_j|
    # (Bandai Namco: position channels repeat the offsets, so lengths stay constant too)
    checked = 0
    for j, p in enumerate(clip.parents):
        if p < 0 or clip.parents[p] < 0:   # the root and the joints it translates
            continue
        lengths = np.linalg.norm(pos[:, j] - pos[:, p], axis=-1)
        if any(c.endswith("position") for c in clip.channels[j]):
            np.testing.assert_allclose(lengths, lengths[0], rtol=1e-3, atol=1e-4)
        else:
            np.testing.assert_allclose(lengths, np.linalg.norm(clip.offsets[j]), rtol=1e-9, atol=1e-9)
        checked += 1
    assert checked >= n_joints - 3
    # +Y up: the head is above the hips in the first frame
    assert pos[0, clip.index("Head"), 1] > pos[0, clip.index("Hips"), 1]
