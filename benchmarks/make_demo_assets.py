"""Make the bundled demo characters in sfpt_warp/assets/ (anny bodies, poses written in code).

Usage: python benchmarks/make_demo_assets.py [--out sfpt_warp/assets] [--check]

Everything comes from the anny body model (CC0 assets, Apache-2.0 code) at the network
topology (``notoes_collapse10pc``: 1,229 vertices, 2,454 triangles, ``cmu_mb`` rig); nothing
is read from the shared data folder, no mocap is used. The result is deterministic: running it
again rewrites the same files (``--check`` compares instead of writing, exit code 1 on a change).

Written (project frame: +Y up, +Z front, +X the character's left, metres; each body's rest
feet on y = 0, its rest bounding box centred on x = z = 0; posed frames share their rest
body's offset):

- ``source_rest.ply``: the source body (an ordinary adult) in anny's A-pose;
- ``source_<pose>.ply``: the source in each pose of ``POSES`` (same vertex order);
- ``target_<name>.ply``: each target of ``TARGETS`` at its own rest (A- to T-pose);
- ``ground_truth.safetensors``: ``"<target>/<pose>"`` -> (1229, 3) float32, each target posed
  with the same joint rotations as the source (the project's anny ground truth: same local-ref
  rotations from the A-pose, root height in leg lengths), for tests and the demo's PMD;
- ``characters.json``: body parameters, pose definitions, vertex / face counts, provenance.

PLY files are binary little-endian float32 (any mesh viewer opens them).

A pose is a few bone directions in the project frame; every other bone follows its parent
(``pose_rotations``): bone by bone from the root down, the smallest rotation turning the bone's
A-pose direction (after its parent's rotation) onto the target direction.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from sfpt_warp.atomic import write_atomic
from sfpt_warp.data import anny_bodies as ab
from sfpt_warp.data.anny_pairs import pose_parameters
from sfpt_warp.rig.retarget import min_rotation

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "sfpt_warp" / "assets"

# Bodies: phenotype = gender, age (-1/3 newborn, 0 baby, 1/3 child, 2/3 young, 1 old), muscle,
# weight, height, proportions; plus this project's stylisation and rest pose (anny_bodies).
SOURCE = dict(phenotype=[0.75, 0.62, 0.5, 0.45, 0.55, 0.5])
TARGETS = {
    "child": dict(phenotype=[0.3, 0.28, 0.45, 0.45, 0.5, 0.5], arm_raise=1.0, elbow_straighten=1.0,
                  leg_spread=np.deg2rad(4.0)),
    "heavy": dict(phenotype=[0.15, 0.8, 0.2, 1.0, 0.35, 0.4], arm_raise=0.25,
                  leg_spread=np.deg2rad(6.0)),
    "cartoon": dict(phenotype=[0.6, 0.6, 0.6, 0.5, 0.5, 0.5], stylized=True, head_scale=2.1,
                    leg_length=0.62, arm_length=0.85, torso_length=0.9, limb_thickness=1.35,
                    arm_raise=0.65, elbow_straighten=0.6),
}

# Poses: bone -> target direction (head -> tail) in the project frame (x left, y up, z front);
# "root_height": hip height change in leg lengths (thigh + shin), as the motion bank stores it.
POSES = {
    "arms_up": {
        "description": "both arms raised above the head",
        "bones": {"LeftArm": (0.35, 1.0, 0.1), "LeftForeArm": (0.2, 1.0, 0.15),
                  "RightArm": (-0.35, 1.0, 0.1), "RightForeArm": (-0.2, 1.0, 0.15),
                  "Head": (0.0, 1.0, 0.25)},
        "root_height": 0.0,
    },
    "lunge": {
        "description": "a long step forward on the left leg, arms swinging",
        "bones": {"LeftUpLeg": (0.1, -0.6, 0.8), "LeftLeg": (0.02, -1.0, -0.05),
                  "LeftFoot": (0.0, -0.35, 1.0),
                  "RightUpLeg": (-0.1, -0.85, -0.5), "RightLeg": (-0.02, -0.65, -0.75),
                  "RightFoot": (0.0, -0.85, 0.4),
                  "Spine1": (0.0, 1.0, 0.2),
                  "LeftArm": (0.3, -0.8, -0.5), "LeftForeArm": (0.2, -0.5, -0.2),
                  "RightArm": (-0.3, -0.7, 0.6), "RightForeArm": (-0.1, 0.1, 1.0)},
        "root_height": -0.21,
    },
    "wave": {
        "description": "waving with the right hand, head tilted, weight on the left leg",
        "bones": {"RightArm": (-1.0, 0.2, 0.15), "RightForeArm": (-0.25, 1.0, 0.2),
                  "RightHand": (-0.35, 1.0, 0.1),
                  "LeftArm": (0.25, -1.0, 0.05), "LeftForeArm": (0.2, -1.0, 0.4),
                  "Head": (-0.2, 1.0, 0.1),
                  "RightUpLeg": (-0.3, -1.0, 0.05), "RightLeg": (-0.15, -1.0, 0.0)},
        "root_height": -0.01,
    },
}


def make_body(spec: dict, n_local: int) -> ab.BodyParams:
    """``BodyParams`` from a ``SOURCE`` / ``TARGETS`` entry (no local changes)."""
    kw = {k: v for k, v in spec.items() if k != "phenotype"}
    return ab.BodyParams(seed=0, phenotype=np.asarray(spec["phenotype"], dtype=np.float64),
                         local_changes=np.zeros(n_local), **kw)


def pose_rotations(bone_dirs: dict, heads: np.ndarray, tails: np.ndarray, names, parents
                   ) -> np.ndarray:
    """(J, 3, 3) anny local-ref rotations putting the named bones along the given directions.

    Args:
        bone_dirs: bone name -> (3,) direction in the project frame (+Y up, +Z front).
        heads, tails: (J, 3) A-pose bone heads / tails of a body, anny world (Z up, -Y front).
        names, parents: the rig's bone names and parent indices (parents before children).
    Returns:
        D (J, 3, 3) with ``A_c = A_parent D_c`` (A = world rotation from the A-pose, anny axes);
        unnamed bones get D = I (they follow their parent rigidly).
    """
    unknown = set(bone_dirs) - set(names)
    if unknown:
        raise ValueError(f"unknown bones {sorted(unknown)}")
    J = len(names)
    A = np.repeat(np.eye(3)[None], J, 0)
    D = A.copy()
    for c in range(J):
        Ap = np.eye(3) if parents[c] < 0 else A[parents[c]]
        A[c] = Ap
        if names[c] in bone_dirs:
            u = tails[c] - heads[c]
            w = ab.ANNY_TO_NETWORK.T @ np.asarray(bone_dirs[names[c]], dtype=np.float64)
            A[c] = min_rotation(Ap @ u, w) @ Ap
        D[c] = Ap.T @ A[c]
    return D


@torch.no_grad()
def build(model) -> dict:
    """All meshes: {"faces", "source_rest", "source": {pose: v}, "targets": {name: v},
    "ground_truth": {(name, pose): v}} (float64 (N, 3), project frame, metres)."""
    n_local = len(model.local_change_labels)
    names, parents = list(model.bone_labels), [int(p) for p in model.bone_parents]
    bodies = [make_body(SOURCE, n_local)] + [make_body(s, n_local) for s in TARGETS.values()]
    B, P = len(bodies), len(POSES)
    dt, dev = model.dtype, model.device
    rest = ab.rest_models(bodies, model)
    heads, tails = rest["rest_bone_heads"], rest["rest_bone_tails"]
    h0, t0 = heads[0].double().cpu().numpy(), tails[0].double().cpu().numpy()
    # one set of rotations per pose (from the source's A-pose directions), shared by every body
    D = np.stack([pose_rotations(p["bones"], h0, t0, names, parents) for p in POSES.values()])
    rest_rot = ab.rest_pose_rotations(bodies, heads, tails, model)
    p_rest = pose_parameters(bodies, rest_rot, None, rest, model)
    rot = torch.as_tensor(D, dtype=dt, device=dev).repeat_interleave(B, 0)   # pose-major
    root = torch.zeros(P * B, 4, dtype=dt, device=dev)
    root[:, 0] = torch.as_tensor([p["root_height"] for p in POSES.values()],
                                 dtype=dt, device=dev).repeat_interleave(B)
    idx = torch.arange(B, device=dev)
    p_pose = pose_parameters(bodies * P, rot, root, {k: v[idx.repeat(P)] for k, v in rest.items()},
                             model)
    verts, _ = ab.skin(model, rest, torch.cat([p_rest, p_pose]), torch.cat([idx, idx.repeat(P)]))
    v = ab.anny_to_network(verts.double().cpu().numpy())
    v_rest, v_pose = v[:B], v[B:].reshape(P, B, -1, 3)
    lo, hi = v_rest.min(1), v_rest.max(1)
    offset = -np.stack([(lo[:, 0] + hi[:, 0]) / 2, lo[:, 1], (lo[:, 2] + hi[:, 2]) / 2], -1)
    v_rest = v_rest + offset[:, None]
    v_pose = v_pose + offset[None, :, None]
    pose_names, tgt_names = list(POSES), list(TARGETS)
    return {
        "faces": model.faces.cpu().numpy().astype(np.int64),
        "source_rest": v_rest[0],
        "source": {p: v_pose[i, 0] for i, p in enumerate(pose_names)},
        "targets": {t: v_rest[1 + j] for j, t in enumerate(tgt_names)},
        "ground_truth": {(t, p): v_pose[i, 1 + j] for i, p in enumerate(pose_names)
                         for j, t in enumerate(tgt_names)},
        "bodies": bodies,
    }


def ply_bytes(vertices: np.ndarray, faces: np.ndarray) -> bytes:
    """Binary little-endian PLY: float32 x y z, uchar-int faces."""
    head = ("ply\nformat binary_little_endian 1.0\ncomment sfpt-warp demo character (anny body, "
            "CC0)\ncomment +Y up, +Z front, metres\n"
            f"element vertex {len(vertices)}\nproperty float x\nproperty float y\nproperty float z\n"
            f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n")
    rec = np.zeros(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    rec["n"], rec["i"] = 3, faces
    return head.encode() + np.asarray(vertices, "<f4").tobytes() + rec.tobytes()


def outputs(meshes: dict) -> dict[str, bytes]:
    """File name -> contents of every bundled file."""
    from safetensors.numpy import save

    f = meshes["faces"]
    files = {"source_rest.ply": ply_bytes(meshes["source_rest"], f)}
    files.update({f"source_{p}.ply": ply_bytes(v, f) for p, v in meshes["source"].items()})
    files.update({f"target_{t}.ply": ply_bytes(v, f) for t, v in meshes["targets"].items()})
    gt = {f"{t}/{p}": np.ascontiguousarray(v, dtype=np.float32)
          for (t, p), v in meshes["ground_truth"].items()}
    files["ground_truth.safetensors"] = save(gt, metadata={
        "what": "each target posed with the source's joint rotations (anny); project frame, metres",
        "vertices": "the target_<name>.ply vertex order"})
    info = {
        "made_by": "benchmarks/make_demo_assets.py (anny 0.6, rig cmu_mb, topology "
                   "notoes_collapse10pc, local_changes default)",
        "license": "anny body model: CC0 assets, Apache-2.0 code; these files: CC0",
        "frame": "+Y up, +Z front, +X the character's left, metres; rest feet on y = 0",
        "n_vertices": int(len(meshes["source_rest"])), "n_faces": int(len(f)),
        "source": {"file": "source_rest.ply", "body": meshes["bodies"][0].as_dict()},
        "targets": {t: {"file": f"target_{t}.ply", "body": b.as_dict()}
                    for t, b in zip(TARGETS, meshes["bodies"][1:])},
        "poses": {p: {"file": f"source_{p}.ply", **{k: (v if k != "bones" else
                                                         {b: list(d) for b, d in v.items()})
                                                      for k, v in spec.items()}}
                  for p, spec in POSES.items()},
        "ground_truth": "ground_truth.safetensors: '<target>/<pose>' -> (N, 3) float32",
    }
    files["characters.json"] = (json.dumps(info, indent=1, default=float) + "\n").encode()
    return files


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=str(DEFAULT_OUT), help="output folder (default: sfpt_warp/assets)")
    ap.add_argument("--check", action="store_true", help="compare with the files there, write nothing")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)  # same reduction order every run: byte-identical files
    model = ab.load_anny("cpu", dtype=torch.float64, skinning="lbs")
    files = outputs(build(model))
    out = Path(args.out)
    if args.check:
        changed = [n for n, b in files.items() if not (out / n).is_file() or (out / n).read_bytes() != b]
        print("unchanged" if not changed else f"differ: {', '.join(changed)}")
        return 1 if changed else 0
    out.mkdir(parents=True, exist_ok=True)
    for name, data in files.items():
        write_atomic(out / name, data)
        print(f"wrote {out / name} ({len(data) / 1024:.0f} KB)")
    print(f"total {sum(map(len, files.values())) / 1024:.0f} KB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
