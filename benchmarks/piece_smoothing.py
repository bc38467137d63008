"""What the piece smoothing (``sfpt_warp.piece_smoothing``) does to kitbashed characters: the
bundled source's poses onto rigged characters of the shared folder, with and without it; prints
per character its pieces at the network's resolution, the network mesh's edges stretched more
than 5× (spikes), the largest edge growth (% of the height) and the mean edge-length change, and
renders the first character's first pose side by side (``--picture``).

    python3 benchmarks/piece_smoothing.py --shared-dir ../shared --picture docs/images/piece_smoothing.png
"""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

import numpy as np

CHARACTERS = ("characters/mesh2motion/human/human-sintel.glb", "characters/mesh2motion/human/human-male.glb",
              "characters/kaykit_adventurers/adventurers/Knight.glb",
              "characters/quaternius/cyberpunk/Cyberpunk_Character.glb", "characters/singles/RobotExpressive.glb")
POSES = ("wave", "arms_up", "lunge")


def edge_stats(res) -> tuple[int, float, float]:
    """(edges stretched > 5×, the largest growth in % of the height, the mean |Δ length| in %)."""
    v0, v1, f = res.network_vertices, res.network_posed, res.network_faces
    from sfpt_warp.mesh.topology import unique_edges

    e = unique_edges(f, len(v0))
    l0, l1 = (np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1) for x in (v0, v1))
    return int((l1 > 5 * l0).sum()), float((l1 - l0).max() * 100), float((np.abs(l1 - l0) / l0).mean() * 100)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shared-dir", type=Path, default=Path("../shared"))
    ap.add_argument("--picture", type=Path, default=None)
    args = ap.parse_args(argv)

    from sfpt_warp.batch import largest_piece_fraction, piece_labels
    from sfpt_warp.demo import ASSETS_DIR
    from sfpt_warp.render import part_colors, render_views
    from sfpt_warp.transfer import PoseTransfer

    warnings.simplefilter("ignore")
    pt = PoseTransfer.from_pretrained(device="cpu", precision="float32")
    print("| character | pieces (largest %) | spikes > 5×: raw → smoothed | largest growth % h | mean edge Δ % |")
    print("|---|---|---|---|---|")
    shown = None
    for spec in CHARACTERS:
        path = args.shared_dir / "data" / spec
        mb = pt._batch(pt.prepare(path))
        n_pieces = len(np.unique(piece_labels(mb)[0]))
        rows = {}
        for smooth in (False, True):
            pt.model.skinning.piece_smoothing = smooth
            pt.clear_cache()
            res = [pt.transfer(ASSETS_DIR / "source_rest.ply", ASSETS_DIR / f"source_{p}.ply", path) for p in POSES]
            rows[smooth] = np.array([edge_stats(r) for r in res])
            if shown is None or shown[0] == spec:
                shown = (spec, {**(shown[1] if shown else {}), smooth: res[0]})
        a, b = rows[False].mean(0), rows[True].mean(0)
        print(f"| {Path(spec).stem} | {n_pieces} ({100 * largest_piece_fraction(mb)[0]:.0f} %) | {a[0]:.0f} → {b[0]:.0f} | "
              f"{a[1]:.1f} → {b[1]:.1f} | {a[2]:.1f} → {b[2]:.1f} |", flush=True)
    pt.model.skinning.piece_smoothing = True
    if args.picture:
        spec, res = shown
        render_views([(res[True].rest_vertices, res[True].faces, part_colors(res[True].weights), "target at rest"),
                      (res[False].vertices, res[False].faces, part_colors(res[False].weights), "as predicted"),
                      (res[True].vertices, res[True].faces, part_colors(res[True].weights), "piece smoothing (default)")],
                     args.picture)
        print(f"wrote {args.picture} ({Path(spec).stem}, the bundled wave)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
