"""How closely the rigged GLB's 4-joint skin lands on the transferred meshes, per refit mode.

Transfers BVH clips (posed on anny's reference body, ``sfpt_warp.bvh_source``) onto targets, writes
the GLB with ``refit`` = off / weights / motion (``sfpt_warp.export.export_rigged_glb``), skins each
written file back (``skin_glb``) and prints the largest and the mean vertex distance to the
transferred meshes over all frames, in % of the target's height, with the export's time.
Needs ``../shared`` (the clips, and characters for targets other than the bundled bodies) and anny.

    python3 benchmarks/glb_skin_accuracy.py --shared-dir ../shared \\
        --clip bandai-namco/dataset-2/dataset-2_run_normal_003.bvh:10 \\
        --target child --target heavy --target cartoon \\
        --target characters/kaykit_adventurers/adventurers/Knight.glb
"""

from __future__ import annotations

import argparse
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np


def _target(spec: str, shared: Path) -> Path:
    from sfpt_warp.demo import ASSETS_DIR

    bundled = ASSETS_DIR / f"target_{spec}.ply"
    return bundled if bundled.exists() else shared / "data" / spec


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shared-dir", type=Path, default=Path("../shared"))
    ap.add_argument("--clip", action="append", required=True,
                    help="CLIP[:FPS], a .bvh under data/motion (repeatable)")
    ap.add_argument("--target", action="append", required=True,
                    help="child / heavy / cartoon (bundled) or a path under data/ (repeatable)")
    ap.add_argument("--influences", type=int, default=4, choices=(4, 8))
    ap.add_argument("--modes", default="off,weights,motion")
    ap.add_argument("--weights", default=None, help="weights file (default: the shipped ones)")
    args = ap.parse_args(argv)

    from sfpt_warp.bvh_source import bvh_source
    from sfpt_warp.export import load_rigged_glb, skin_glb
    from sfpt_warp.mesh import to_project_frame
    from sfpt_warp.motion import transfer_sequence
    from sfpt_warp.transfer import PoseTransfer

    warnings.simplefilter("ignore")
    pt = PoseTransfer.from_pretrained(args.weights, device="cpu")  # None: the shipped weights
    modes = args.modes.split(",")
    print(f"| clip | target | vertices × frames | " + " | ".join(f"{m}: max / mean %, s" for m in modes) + " |")
    print("|---|---|---|" + "---|" * len(modes))
    with tempfile.TemporaryDirectory() as tmp:
        for clip in args.clip:
            name, _, fps = clip.partition(":")
            src = bvh_source(args.shared_dir / "data" / "motion" / name, fps=float(fps) if fps else None)
            for spec in args.target:
                seq = transfer_sequence(pt, src.rest_mesh, list(src.frames), _target(spec, args.shared_dir),
                                        fps=src.fps)
                want = to_project_frame(seq.vertices.reshape(-1, 3), seq.up, seq.front).reshape(seq.vertices.shape)
                h = float(np.ptp(to_project_frame(seq.rest_vertices, seq.up, seq.front)[:, 1]))
                cells = []
                for mode in modes:
                    out = Path(tmp) / f"{mode}.glb"
                    t0 = time.perf_counter()
                    seq.save(out, influences=args.influences, refit=mode)
                    dt = time.perf_counter() - t0
                    d = np.linalg.norm(skin_glb(load_rigged_glb(out)) - want, axis=-1) / h * 100
                    cells.append(f"{d.max():.2f} / {d.mean():.3f}, {dt:.1f}")
                print(f"| {Path(name).stem} @ {src.fps:g} fps | {Path(spec).stem} | {seq.vertices.shape[1]} × "
                      f"{len(seq)} | " + " | ".join(cells) + " |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
