"""Where linear blend skinning collapses a transferred pose, and the rotation blend beside it.

Transfers a clip of an animated glTF source (default: RobotExpressive's Dance, a robot that spins
its head round) onto a target (default: Quaternius' Platformer character), prints per frame the
share of the target's network vertices that LBS shrinks below 0.5 / 0.3 of their size
(``sfpt_warp.rotation_skinning.lbs_shrink``) and how far the rotation blend lands from LBS, and
renders the source, LBS and the rotation blend at the worst frame and a frame beside it.
Needs ``../shared``.

    python3 benchmarks/rotation_skinning.py --shared-dir ../shared --out docs/images/rotation_skinning.png
"""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shared-dir", type=Path, default=Path("../shared"))
    ap.add_argument("--source", default="characters/singles/RobotExpressive.glb")
    ap.add_argument("--clip", default="Dance")
    ap.add_argument("--fps", type=float, default=10.0)
    ap.add_argument("--target", default="characters/quaternius/misc/Platformer_Character.glb")
    ap.add_argument("--out", type=Path, default=None, help="PNG: source | LBS | rotation blend")
    a = ap.parse_args(argv)

    import torch

    from sfpt_warp.inputs import clip_frames
    from sfpt_warp.render import render_views
    from sfpt_warp.halves import lbs_frames
    from sfpt_warp.rotation_skinning import lbs_shrink, rotation_blend_frames
    from sfpt_warp.transfer import PoseTransfer

    warnings.simplefilter("ignore")
    src_path, tgt_path = a.shared_dir / "data" / a.source, a.shared_dir / "data" / a.target
    frames, fps, name = clip_frames(src_path, a.fps, a.clip)
    pt = PoseTransfer.from_pretrained(device="cpu", precision="float32")
    src, tgt, proj, pred, _ = pt.run(src_path, frames, tgt_path)
    verts = torch.as_tensor(tgt.net.vertices, dtype=pred.quats.dtype)
    shrink = lbs_shrink(pred.weights, pred.quats).numpy()
    lbs = lbs_frames(verts, pred.weights, pred.centres, pred.quats, pred.translations).numpy()
    rot = rotation_blend_frames(verts, pred.weights, pred.centres, pred.quats, pred.translations).numpy()
    h = float(np.ptp(tgt.net.vertices[:, 1]))
    gap = np.linalg.norm(rot - lbs, axis=-1) / h * 100
    print(f"{name} ({len(frames)} frames at {fps:g} fps) onto {tgt_path.name}: {len(verts)} network vertices")
    print("| frame | LBS shrink < 0.5 | < 0.3 | rotation blend − LBS: mean / max % of height |")
    print("|---:|---:|---:|---|")
    for i in range(len(frames)):
        print(f"| {i} | {np.mean(shrink[i] < 0.5) * 100:.1f} % | {np.mean(shrink[i] < 0.3) * 100:.1f} % | "
              f"{gap[i].mean():.2f} / {gap[i].max():.2f} |")
    if a.out is not None:
        worst = int(np.mean(shrink < 0.3, axis=1).argmax())
        beside = max(worst - 2, 0)
        faces = tgt.net.faces
        meshes = []
        for i in (beside, worst):
            meshes += [(proj[i], src.mesh.faces, None, f"source, frame {i}"),
                       (lbs[i], faces, None, f"linear (LBS), frame {i}"),
                       (rot[i], faces, None, f"rotation blend, frame {i}")]
        a.out.parent.mkdir(parents=True, exist_ok=True)
        render_views(meshes, a.out, views=("front", "side"), size=240, same_scale=False)
        print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
