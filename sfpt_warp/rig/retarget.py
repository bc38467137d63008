"""Retarget BVH motion onto anny's ``cmu_mb`` rig by bone directions.

Output parameterisation (what anny calls ``local-ref``, with the root's rotation in world axes):
``rotations[f, c]`` is the 3×3 rotation ``D_c = A_parent(c)^T A_c``, where ``A_c`` is bone c's world
rotation *from the anny A-pose rest* to the posed frame, all in anny's world (Z up, −Y front, +X the
character's left). For the root, ``D_0 = A_0``. anny's forward kinematics in ``local-ref`` with these
deltas reproduces the ``A_c`` exactly (``A_c = A_parent D_c``), so a posed bone's direction is
``A_c u_c`` with ``u_c`` its A-pose rest direction (head → tail).

How ``A_c`` is chosen, bone by bone from the root down (numpy, float64, vectorised over frames):
- root (``Hips``): the frame of the hip line (primary, exact) and the trunk's up vector (secondary);
- bones with a mapped source bone: the smallest rotation taking the parent-rotated rest direction
  ``A_parent u_c`` onto the source direction ``v_c`` (the twist follows the parent), then
  - trunk bones (``LowerBack``, ``Spine``, ``Spine1``): a twist about ``v_c`` that lines a secondary
    vector up (a blend of hip and shoulder lines, all shoulder line at the chest);
  - upper arms and thighs: a twist that puts the elbow / knee bend in the source's bend plane
    (blended in from 6° to 24° of source bend; a straight limb keeps the parent's twist);
- unmapped bones (fingers for Bandai Namco, hands for a Mixamo rig without fingers):
  ``A_c = A_parent`` (they follow rigidly).

Skeletons read: CMU (two converters' names), Bandai Namco, Mixamo (``skeleton``).
Known gaps: head and wrist twists (yaw of the head, palm roll) are not transferred, only directions.

Root position: ``root_height[f]`` is the source's hip height above its floor minus its standing hip
height, and ``root_offset[f]`` the hips' horizontal displacement from frame 0, both in units of the
source's leg length (thigh + shin), so that a body scales them by its own leg length.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sfpt_warp.errors import InputError
from sfpt_warp.rig.bvh import BvhClip, forward_kinematics

# The cmu_mb rig of anny, parents before children (as anny orders it).
ANNY_CMU_BONES = [
    "Hips", "LHipJoint", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase", "LowerBack", "Spine",
    "Spine1", "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand", "LThumb", "LeftFingerBase",
    "LeftHandFinger1", "Neck", "Neck1", "Head", "RightShoulder", "RightArm", "RightForeArm",
    "RightHand", "RThumb", "RightFingerBase", "RightHandFinger1", "RHipJoint", "RightUpLeg",
    "RightLeg", "RightFoot", "RightToeBase",
]

# Source bone (joint a → joint b) giving each anny bone's direction; "<a>_End" is a's End Site.
CMU_MAP = {
    "LHipJoint": ("LHipJoint", "LeftUpLeg"), "LeftUpLeg": ("LeftUpLeg", "LeftLeg"),
    "LeftLeg": ("LeftLeg", "LeftFoot"), "LeftFoot": ("LeftFoot", "LeftToeBase"),
    "LeftToeBase": ("LeftToeBase", "LeftToeBase_End"),
    "RHipJoint": ("RHipJoint", "RightUpLeg"), "RightUpLeg": ("RightUpLeg", "RightLeg"),
    "RightLeg": ("RightLeg", "RightFoot"), "RightFoot": ("RightFoot", "RightToeBase"),
    "RightToeBase": ("RightToeBase", "RightToeBase_End"),
    "LowerBack": ("LowerBack", "Spine"), "Spine": ("Spine", "Spine1"), "Spine1": ("Spine1", "Neck1"),
    "Neck": ("Neck", "Neck1"), "Neck1": ("Neck1", "Head"), "Head": ("Head", "Head_End"),
    "LeftShoulder": ("LeftShoulder", "LeftArm"), "LeftArm": ("LeftArm", "LeftForeArm"),
    "LeftForeArm": ("LeftForeArm", "LeftHand"), "LeftHand": ("LeftHand", "LFingers"),
    "LeftFingerBase": ("LeftFingerBase", "LFingers"), "LeftHandFinger1": ("LFingers", "LFingers_End"),
    "LThumb": ("LThumb", "LThumb_End"),
    "RightShoulder": ("RightShoulder", "RightArm"), "RightArm": ("RightArm", "RightForeArm"),
    "RightForeArm": ("RightForeArm", "RightHand"), "RightHand": ("RightHand", "RFingers"),
    "RightFingerBase": ("RightFingerBase", "RFingers"), "RightHandFinger1": ("RFingers", "RFingers_End"),
    "RThumb": ("RThumb", "RThumb_End"),
}
CMU_LANDMARKS = {
    "hip_line": ("RightUpLeg", "LeftUpLeg"), "shoulder_line": ("RightArm", "LeftArm"),
    "up": ("Hips", "Spine1"),
    "leg_l": ("LeftUpLeg", "LeftLeg", "LeftFoot"), "leg_r": ("RightUpLeg", "RightLeg", "RightFoot"),
}

# CMU 131_xx files use another converter's names (the shoulder joint is "LeftShoulder" there).
CMU131_MAP = {
    "LHipJoint": ("LHipJoint", "LeftHip"), "LeftUpLeg": ("LeftHip", "LeftKnee"),
    "LeftLeg": ("LeftKnee", "LeftAnkle"), "LeftFoot": ("LeftAnkle", "LeftToe"),
    "LeftToeBase": ("LeftToe", "LeftToe_End"),
    "RHipJoint": ("RHipJoint", "RightHip"), "RightUpLeg": ("RightHip", "RightKnee"),
    "RightLeg": ("RightKnee", "RightAnkle"), "RightFoot": ("RightAnkle", "RightToe"),
    "RightToeBase": ("RightToe", "RightToe_End"),
    "LowerBack": ("lowerback", "Chest"), "Spine": ("Chest", "Chest2"), "Spine1": ("Chest2", "Neck"),
    "Neck": ("lowerneck", "Neck"), "Neck1": ("Neck", "Head"), "Head": ("Head", "Head_End"),
    "LeftShoulder": ("LeftCollar", "LeftShoulder"), "LeftArm": ("LeftShoulder", "LeftElbow"),
    "LeftForeArm": ("LeftElbow", "LeftWrist"), "LeftHand": ("LeftWrist", "LFingers"),
    "LeftFingerBase": ("lhand", "LFingers"), "LeftHandFinger1": ("LFingers", "LFingers_End"),
    "LThumb": ("LThumb", "LThumb_End"),
    "RightShoulder": ("RightCollar", "RightShoulder"), "RightArm": ("RightShoulder", "RightElbow"),
    "RightForeArm": ("RightElbow", "RightWrist"), "RightHand": ("RightWrist", "RFingers"),
    "RightFingerBase": ("rhand", "RFingers"), "RightHandFinger1": ("RFingers", "RFingers_End"),
    "RThumb": ("RThumb", "RThumb_End"),
}
CMU131_LANDMARKS = {
    "hip_line": ("RightHip", "LeftHip"), "shoulder_line": ("RightShoulder", "LeftShoulder"),
    "up": ("Hips", "Chest2"),
    "leg_l": ("LeftHip", "LeftKnee", "LeftAnkle"), "leg_r": ("RightHip", "RightKnee", "RightAnkle"),
}

BANDAI_MAP = {
    "LHipJoint": ("Hips", "UpperLeg_L"), "LeftUpLeg": ("UpperLeg_L", "LowerLeg_L"),
    "LeftLeg": ("LowerLeg_L", "Foot_L"), "LeftFoot": ("Foot_L", "Toes_L"),
    "LeftToeBase": ("Toes_L", "Toes_L_End"),
    "RHipJoint": ("Hips", "UpperLeg_R"), "RightUpLeg": ("UpperLeg_R", "LowerLeg_R"),
    "RightLeg": ("LowerLeg_R", "Foot_R"), "RightFoot": ("Foot_R", "Toes_R"),
    "RightToeBase": ("Toes_R", "Toes_R_End"),
    "LowerBack": ("Hips", "Spine"), "Spine": ("Spine", "Chest"), "Spine1": ("Chest", "Neck"),
    "Neck": ("Neck", "Head"), "Neck1": ("Neck", "Head"), "Head": ("Head", "Head_End"),
    "LeftShoulder": ("Shoulder_L", "UpperArm_L"), "LeftArm": ("UpperArm_L", "LowerArm_L"),
    "LeftForeArm": ("LowerArm_L", "Hand_L"), "LeftHand": ("Hand_L", "Hand_L_End"),
    "RightShoulder": ("Shoulder_R", "UpperArm_R"), "RightArm": ("UpperArm_R", "LowerArm_R"),
    "RightForeArm": ("LowerArm_R", "Hand_R"), "RightHand": ("Hand_R", "Hand_R_End"),
}
BANDAI_LANDMARKS = {
    "hip_line": ("UpperLeg_R", "UpperLeg_L"), "shoulder_line": ("UpperArm_R", "UpperArm_L"),
    "up": ("Hips", "Chest"),
    "leg_l": ("UpperLeg_L", "LowerLeg_L", "Foot_L"), "leg_r": ("UpperLeg_R", "LowerLeg_R", "Foot_R"),
}
# Mixamo's rig (Adobe's auto-rigger, the names of most BVH exported from its FBX files; the
# "mixamorig:" namespace is dropped on reading, see ``skeleton``). Its three spine joints stand for
# anny's three trunk bones; its hands carry the middle finger and the thumb when it has fingers
# (MIXAMO_OPTIONAL: a rig without them points the hands at their End Sites, or they follow the
# forearms).
MIXAMO_MAP = {
    "LHipJoint": ("Hips", "LeftUpLeg"), "LeftUpLeg": ("LeftUpLeg", "LeftLeg"),
    "LeftLeg": ("LeftLeg", "LeftFoot"), "LeftFoot": ("LeftFoot", "LeftToeBase"),
    "LeftToeBase": ("LeftToeBase", "LeftToe_End"),
    "RHipJoint": ("Hips", "RightUpLeg"), "RightUpLeg": ("RightUpLeg", "RightLeg"),
    "RightLeg": ("RightLeg", "RightFoot"), "RightFoot": ("RightFoot", "RightToeBase"),
    "RightToeBase": ("RightToeBase", "RightToe_End"),
    "LowerBack": ("Spine", "Spine1"), "Spine": ("Spine1", "Spine2"), "Spine1": ("Spine2", "Neck"),
    "Neck": ("Neck", "Head"), "Neck1": ("Neck", "Head"), "Head": ("Head", "HeadTop_End"),
    "LeftShoulder": ("LeftShoulder", "LeftArm"), "LeftArm": ("LeftArm", "LeftForeArm"),
    "LeftForeArm": ("LeftForeArm", "LeftHand"), "LeftHand": ("LeftHand", "LeftHandMiddle1"),
    "LeftFingerBase": ("LeftHandMiddle1", "LeftHandMiddle2"),
    "LeftHandFinger1": ("LeftHandMiddle2", "LeftHandMiddle3"), "LThumb": ("LeftHandThumb1", "LeftHandThumb2"),
    "RightShoulder": ("RightShoulder", "RightArm"), "RightArm": ("RightArm", "RightForeArm"),
    "RightForeArm": ("RightForeArm", "RightHand"), "RightHand": ("RightHand", "RightHandMiddle1"),
    "RightFingerBase": ("RightHandMiddle1", "RightHandMiddle2"),
    "RightHandFinger1": ("RightHandMiddle2", "RightHandMiddle3"), "RThumb": ("RightHandThumb1", "RightHandThumb2"),
}
# Bones a Mixamo rig may lack the joints of: their stand-in (an End Site; None: the bone follows
# its parent) where the joints named in MIXAMO_MAP are missing.
MIXAMO_OPTIONAL = {
    "LeftHand": ("LeftHand", "LeftHand_End"), "RightHand": ("RightHand", "RightHand_End"),
    "LeftToeBase": ("LeftToeBase", "LeftToeBase_End"), "RightToeBase": ("RightToeBase", "RightToeBase_End"),
    "Head": ("Head", "Head_End"), "LeftFingerBase": None, "LeftHandFinger1": None, "LThumb": None,
    "RightFingerBase": None, "RightHandFinger1": None, "RThumb": None,
}
MIXAMO_LANDMARKS = {
    "hip_line": ("RightUpLeg", "LeftUpLeg"), "shoulder_line": ("RightArm", "LeftArm"),
    "up": ("Hips", "Spine2"),
    "leg_l": ("LeftUpLeg", "LeftLeg", "LeftFoot"), "leg_r": ("RightUpLeg", "RightLeg", "RightFoot"),
}
# Skeleton kinds, tried in this order: the joints that identify them, their bone map, landmarks
# and optional bones (stand-ins where the file lacks a mapped joint; Mixamo before CMU: its names
# include CMU's identifying ones, not the other way round).
SKELETONS = {
    "mixamo": ({"Hips", "Spine2", "LeftUpLeg", "LeftForeArm", "RightForeArm", "Neck"}, MIXAMO_MAP, MIXAMO_LANDMARKS,
               MIXAMO_OPTIONAL),
    "cmu": ({"Hips", "LeftUpLeg", "RightUpLeg", "LeftArm", "Spine1"}, CMU_MAP, CMU_LANDMARKS, {}),
    "cmu131": ({"Hips", "LeftHip", "LeftKnee", "LeftCollar", "Chest2"}, CMU131_MAP, CMU131_LANDMARKS, {}),
    "bandai": ({"Hips", "UpperLeg_L", "UpperLeg_R", "UpperArm_L", "Chest"}, BANDAI_MAP, BANDAI_LANDMARKS, {}),
}
# The same landmarks on anny (bone heads).
ANNY_LANDMARKS = {
    "hip_line": ("RightUpLeg", "LeftUpLeg"), "shoulder_line": ("RightArm", "LeftArm"),
    "up": ("Hips", "Spine1"),
}
# Trunk bones: weight of the shoulder line (vs the hip line) in their secondary vector.
TRUNK_TWIST = {"LowerBack": 1 / 3, "Spine": 2 / 3, "Spine1": 1.0}
# Limb bones whose twist comes from the bend plane with their child.
BEND_CHILD = {"LeftArm": "LeftForeArm", "RightArm": "RightForeArm",
              "LeftUpLeg": "LeftLeg", "RightUpLeg": "RightLeg"}

# Source files are +Y up: this rotation maps them to anny's Z up (+Z_src → −Y = anny's front).
Y_UP_TO_ANNY = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])


@dataclass
class Retargeted:
    """A clip retargeted onto anny's cmu_mb rig (see the module docstring for the parameterisation).

    Attributes:
        bone_names: J anny bone names (``ANNY_CMU_BONES``).
        rotations: (F, J, 3, 3) float64 local-ref rotations ``D_c`` (root: world rotation).
        root_height: (F,) hip height relative to standing, in source leg lengths.
        root_offset: (F, 3) horizontal hip displacement from frame 0 (anny world), in leg lengths.
        fps: frames per second.
        source: the BVH path.
    """

    bone_names: list[str]
    rotations: np.ndarray
    root_height: np.ndarray
    root_offset: np.ndarray
    fps: float
    source: str | None = None


# ---------------------------------------------------------------------------------------------
# small vectorised rotation helpers (float64, (..., 3) vectors, (..., 3, 3) matrices)

def _unit(v: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), eps)


def axis_angle_matrix(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotation by ``angle`` (radians, (...)) about unit ``axis`` (..., 3) → (..., 3, 3) (Rodrigues)."""
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    zero = np.zeros_like(x)
    K = np.stack([np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1),
                  np.stack([-y, x, zero], -1)], -2)
    s, c = np.sin(angle)[..., None, None], np.cos(angle)[..., None, None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def min_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation taking unit vectors a onto b, (..., 3) → (..., 3, 3); antiparallel: 180° about ⊥."""
    a, b = np.broadcast_arrays(_unit(a), _unit(b))
    axis = np.cross(a, b)
    s = np.linalg.norm(axis, axis=-1)
    c = np.sum(a * b, axis=-1)
    # antiparallel: any axis perpendicular to a
    perp = np.cross(a, np.array([1.0, 0, 0]))
    perp = np.where(np.linalg.norm(perp, axis=-1, keepdims=True) < 1e-6, np.cross(a, np.array([0, 1.0, 0])), perp)
    axis = np.where(s[..., None] > 1e-9, axis, perp)
    return axis_angle_matrix(_unit(axis), np.arctan2(s, c))


def twist_to_align(v: np.ndarray, x_now: np.ndarray, x_goal: np.ndarray) -> np.ndarray:
    """Signed angle (radians) about unit axis v taking x_now's part ⊥ v onto x_goal's part ⊥ v."""
    p = _unit(x_now - np.sum(x_now * v, -1, keepdims=True) * v)
    q = _unit(x_goal - np.sum(x_goal * v, -1, keepdims=True) * v)
    return np.arctan2(np.sum(np.cross(p, q) * v, -1), np.sum(p * q, -1))


def frame_from(primary: np.ndarray, secondary: np.ndarray) -> np.ndarray:
    """Orthonormal frames (..., 3, 3), columns [p, s⊥, p × s⊥], from two non-parallel vectors."""
    p = _unit(primary)
    s = _unit(secondary - np.sum(secondary * p, -1, keepdims=True) * p)
    return np.stack([p, s, np.cross(p, s)], -1)


# ---------------------------------------------------------------------------------------------

def skeleton(clip: BvhClip) -> tuple[str, BvhClip, dict, dict]:
    """The clip's skeleton kind ('mixamo', 'cmu', 'cmu131' or 'bandai'), the clip with its joint
    names' namespace dropped ("mixamorig:LeftArm" → "LeftArm"), and the kind's bone map (only the
    optional bones the file has) and landmarks. InputError for joint names of no known kind."""
    plain = [n.rsplit(":", 1)[-1] for n in clip.names]
    if plain != list(clip.names):
        clip = BvhClip(plain, clip.parents, clip.offsets, clip.channels, clip.channel_start, clip.motion,
                       clip.frame_time, clip.path)
    names = set(clip.names)
    for kind, (required, mapping, landmarks, optional) in SKELETONS.items():
        if required <= names:
            mapping = dict(mapping)
            for bone, stand_in in optional.items():  # joints the file lacks: the stand-in, or none
                if not set(mapping[bone]) <= names:
                    if stand_in is not None and set(stand_in) <= names:
                        mapping[bone] = stand_in
                    else:
                        del mapping[bone]
            return kind, clip, mapping, landmarks
    raise InputError(
        "unknown skeleton: expected Mixamo (Hips, Spine2, LeftForeArm, ...; any 'mixamorig:' prefix), "
        "CMU (Hips, LeftUpLeg, ... or LeftHip, LeftKnee, ...) or Bandai Namco (UpperLeg_L, ...) joint names",
        clip.path)


def skeleton_kind(clip: BvhClip) -> str:
    """'mixamo', 'cmu', 'cmu131' or 'bandai' from the joint names; InputError otherwise."""
    return skeleton(clip)[0]


def source_directions(clip: BvhClip, pos: np.ndarray, rot: np.ndarray, a: str, b: str) -> np.ndarray:
    """(F, 3) unit direction of source bone a → b (file axes).

    When b is an End Site with a zero offset (Bandai Namco's hands, head, toes), the bone continues
    a's incoming bone in a's own frame: ``G_rot(a) @ unit(offset(a))``.
    """
    ia, ib = clip.index(a), clip.index(b)
    if np.linalg.norm(clip.offsets[ib]) > 1e-6 or not clip.names[ib].endswith("_End"):
        d = pos[:, ib] - pos[:, ia]
        if np.linalg.norm(d[0]) < 1e-9:
            raise InputError(f"source bone {a} -> {b} has zero length: bad bone map", clip.path)
        return _unit(d)
    return _unit(np.einsum("fab,b->fa", rot[:, ia], _unit(clip.offsets[ia])))


def leg_length(points: np.ndarray, names: tuple[str, str, str], index) -> np.ndarray:
    """Thigh + shin length (...) from positions (..., J, 3) of hip, knee, ankle joints."""
    h, k, a = (points[..., index(n), :] for n in names)
    return np.linalg.norm(k - h, axis=-1) + np.linalg.norm(a - k, axis=-1)


def anny_rest_directions(rest_heads: np.ndarray, rest_tails: np.ndarray) -> np.ndarray:
    """(J, 3) unit rest bone directions head → tail of anny's cmu_mb rig (A-pose)."""
    return _unit(np.asarray(rest_tails, np.float64) - np.asarray(rest_heads, np.float64))


def retarget(
    clip: BvhClip,
    rest_heads: np.ndarray,
    rest_tails: np.ndarray,
    parents: list[int] | np.ndarray,
    bone_names: list[str] = ANNY_CMU_BONES,
    heading: str = "first",
) -> Retargeted:
    """Retarget a CMU, Bandai Namco or Mixamo clip onto anny's cmu_mb rig.

    Args:
        clip: a parsed BVH (``sfpt_warp.rig.bvh.read_bvh``), +Y up.
        rest_heads, rest_tails: (J, 3) anny A-pose bone heads / tails (anny world, metres), e.g.
            ``model(return_bone_ends=True)["rest_bone_heads"][0]`` of a reference body.
        parents: (J,) anny bone parents (root -1, parents before children).
        bone_names: the anny bone names in that order.
        heading: "first" turns the clip about the vertical so that frame 0 faces anny's front (−Y);
            "keep" keeps the file's heading.
    Returns:
        ``Retargeted`` (float64).
    """
    _, clip, mapping, landmarks = skeleton(clip)
    pos_file, rot_file = forward_kinematics(clip)
    F = clip.n_frames
    pos = pos_file @ Y_UP_TO_ANNY.T                    # (F, Js, 3) anny axes, file units

    def src_vec(a: str, b: str) -> np.ndarray:
        return pos[:, clip.index(b)] - pos[:, clip.index(a)]

    # heading: rotate about Z so that frame 0's front (hip line × up) is −Y
    yaw = np.eye(3)
    if heading == "first":
        front = np.cross(src_vec(*landmarks["hip_line"])[0], src_vec(*landmarks["up"])[0])
        ang = np.arctan2(front[0], -front[1])           # angle from −Y to front, about +Z
        yaw = axis_angle_matrix(np.array([0, 0, 1.0]), np.array(-ang))
    elif heading != "keep":
        raise InputError(f"heading must be 'first' or 'keep', got {heading!r}")
    pos = pos @ yaw.T

    index = {n: i for i, n in enumerate(bone_names)}
    heads = np.asarray(rest_heads, np.float64)
    u = anny_rest_directions(heads, rest_tails)

    def anny_vec(a: str, b: str) -> np.ndarray:
        return heads[index[b]] - heads[index[a]]

    def src_dir(bone: str) -> np.ndarray:
        a, b = mapping[bone]
        d = source_directions(clip, pos_file, rot_file, a, b)
        return d @ (yaw @ Y_UP_TO_ANNY).T

    J = len(bone_names)
    A = np.empty((F, J, 3, 3))
    dirs = {b: src_dir(b) for b in mapping if b in index}
    for c, name in enumerate(bone_names):
        p = int(parents[c])
        if p < 0:  # root: hip line exact, trunk up secondary
            F_src = frame_from(src_vec(*landmarks["hip_line"]), src_vec(*landmarks["up"]))
            F_rest = frame_from(anny_vec(*ANNY_LANDMARKS["hip_line"]), anny_vec(*ANNY_LANDMARKS["up"]))
            A[:, c] = F_src @ F_rest.T
            continue
        A_p = A[:, p]
        if name not in dirs:
            A[:, c] = A_p
            continue
        v = dirs[name]
        A_c = min_rotation(np.einsum("fab,b->fa", A_p, u[c]), v) @ A_p
        if name in TRUNK_TWIST:
            w = TRUNK_TWIST[name]
            sec_src = (1 - w) * _unit(src_vec(*landmarks["hip_line"])) + w * _unit(src_vec(*landmarks["shoulder_line"]))
            sec_rest = (1 - w) * _unit(anny_vec(*ANNY_LANDMARKS["hip_line"])) + w * _unit(anny_vec(*ANNY_LANDMARKS["shoulder_line"]))
            theta = twist_to_align(v, np.einsum("fab,b->fa", A_c, sec_rest), sec_src)
            A_c = axis_angle_matrix(v, theta) @ A_c
        elif name in BEND_CHILD and BEND_CHILD[name] in dirs:
            d = index[BEND_CHILD[name]]
            v_child = dirs[BEND_CHILD[name]]
            theta = twist_to_align(v, np.einsum("fab,b->fa", A_c, u[d]), v_child)
            bend = np.linalg.norm(np.cross(v, v_child), axis=-1)       # sin of the source bend
            weight = np.clip((bend - 0.1) / 0.3, 0.0, 1.0)             # 6° → 0, 24° → 1
            A_c = axis_angle_matrix(v, weight * theta) @ A_c
        A[:, c] = A_c

    D = np.empty_like(A)
    for c in range(J):
        p = int(parents[c])
        D[:, c] = A[:, c] if p < 0 else np.swapaxes(A[:, p], -1, -2) @ A[:, c]

    # root position in leg lengths
    src_index = clip.index
    L = 0.5 * (leg_length(pos[0], landmarks["leg_l"], src_index) + leg_length(pos[0], landmarks["leg_r"], src_index))
    hips = pos[:, clip.index("Hips")]
    floor = pos[..., 2].min()
    ankles = np.minimum(pos[:, clip.index(landmarks["leg_l"][2]), 2], pos[:, clip.index(landmarks["leg_r"][2]), 2])
    standing = L + np.median(ankles - floor)
    root_height = ((hips[:, 2] - floor) - standing) / L
    root_offset = (hips - hips[:1]) / L
    root_offset[:, 2] = 0.0
    return Retargeted(list(bone_names), D, root_height, root_offset, clip.fps, clip.path)


def world_rotations(rotations: np.ndarray, parents) -> np.ndarray:
    """(…, J, 3, 3) local-ref rotations D → world rest-to-posed rotations A (A_c = A_parent D_c)."""
    A = np.empty_like(rotations)
    for c, p in enumerate(parents):
        A[..., c, :, :] = rotations[..., c, :, :] if p < 0 else A[..., int(p), :, :] @ rotations[..., c, :, :]
    return A


def mapped_source_directions(clip: BvhClip, bone_names: list[str] = ANNY_CMU_BONES,
                             heading: str = "first") -> dict[str, np.ndarray]:
    """The source directions (F, 3) per mapped anny bone, in anny world after ``heading`` — the
    targets ``retarget`` aligns the bones to (for tests and diagnostics)."""
    _, clip, mapping, landmarks = skeleton(clip)
    pos_file, rot_file = forward_kinematics(clip)
    M = Y_UP_TO_ANNY
    if heading == "first":
        p = pos_file[0] @ M.T
        hip = p[clip.index(landmarks["hip_line"][1])] - p[clip.index(landmarks["hip_line"][0])]
        up = p[clip.index(landmarks["up"][1])] - p[clip.index(landmarks["up"][0])]
        front = np.cross(hip, up)
        M = axis_angle_matrix(np.array([0, 0, 1.0]), np.array(-np.arctan2(front[0], -front[1]))) @ M
    return {b: source_directions(clip, pos_file, rot_file, *mapping[b]) @ M.T
            for b in bone_names if b in mapping}
