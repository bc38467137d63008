"""Time the heading estimate (``sfpt_warp.heading.estimate_heading``) on each device, side by side.

    python benchmarks/bench_heading.py [--reps 20]

The meshes are those of ``bench_transfer.py`` as the network sees them: the bundled source body
(1,229 vertices) and the bundled heavy body subdivided once and decimated to <= 5,000 faces, each
also turned 10 deg about +Y. ``cpu`` = the KD-tree search, ``cuda`` = the brute-force torch search
(one host read per cost evaluation: 4 an estimate). A transfer estimates both meshes of the pair (once per mesh:
``PoseTransfer`` keeps the turn with the mesh's preparation). Prints the median ms per estimate and
the estimates themselves (degrees, symmetry score), which the devices must agree on.
"""

from __future__ import annotations

import argparse
import platform
import warnings

import numpy as np
import torch
import trimesh

from _timing import median_ms  # benchmarks/_timing.py, beside this script
from sfpt_warp.demo import ASSETS_DIR
from sfpt_warp.heading import estimate_heading, rotation_about_y
from sfpt_warp.mesh.prepare import prepare_for_network


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reps", type=int, default=20)
    a = ap.parse_args(argv)
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    warp_device = "cuda" if torch.cuda.is_available() else None  # the closest-point maps of the preparation
    warnings.filterwarnings("ignore", message=".*decimated to")
    src = trimesh.load(ASSETS_DIR / "source_rest.ply", process=False)
    tgt = trimesh.load(ASSETS_DIR / "target_heavy.ply", process=False).subdivide()
    meshes = {}
    for name, m in (("source body", src), ("heavy body, subdivided", tgt)):
        v = prepare_for_network((np.asarray(m.vertices), np.asarray(m.faces)), device=warp_device).vertices
        meshes[f"{name} ({len(v)} vertices)"] = np.asarray(v, dtype=np.float64)
        meshes[f"{name}, turned 10 deg"] = meshes[f"{name} ({len(v)} vertices)"] @ rotation_about_y(10.0).T
    host = platform.processor() or platform.machine()
    card = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    print(f"## Heading estimate, median of {a.reps} ({host}{', ' + card if card else ''})\n")
    print("| mesh | " + " | ".join(f"{d} ms" for d in devices) + " | " + " | ".join(f"{d} (deg, score)" for d in devices) + " |")
    print("|---|" + "---:|" * len(devices) + "---|" * len(devices))
    for name, v in meshes.items():
        ms = [median_ms(lambda d=d: estimate_heading(v, d), d, a.reps) for d in devices]  # after a warm-up call
        est = [estimate_heading(v, d) for d in devices]
        print(f"| {name} | " + " | ".join(f"{t:.2f}" for t in ms) + " | "
              + " | ".join(f"{deg:+.3f}, {score:.3f}" for deg, score in est) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
