"""Render retargeted mocap poses on varied and stylized anny bodies to docs/images/anny_poses.png.

Usage: python benchmarks/anny_poses_figure.py [--motion-dir DIR] [--out PATH]
(DIR defaults to $SFPT_SHARED_DIR/data/motion, else ../shared/data/motion beside the checkout).
Each column is one pose; the top row an ordinary body, the bottom row a stylized one, with each
body's rest pose drawn in grey at the left.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from sfpt_warp.data.anny_bodies import load_anny  # noqa: E402
from sfpt_warp.data.anny_pairs import AnnyPairSampler, PoseRef  # noqa: E402
from sfpt_warp.data.motion_bank import MotionBank  # noqa: E402

POSES = [("bandai-namco/dataset-1/dataset-1_bow_active_001", 60),
         ("bandai-namco/dataset-2/dataset-2_raise-up-left-hand_normal_001", 30),
         ("bandai-namco/dataset-2/dataset-2_walk_active_001", 12),
         ("cmu/01_01", 120),
         ("cmu/131_01", 150)]


def default_motion_dir() -> Path:
    env = os.environ.get("SFPT_SHARED_DIR")
    base = Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared"
    return base / "data" / "motion"


def draw(ax, verts, faces, labels, title, colour=None):
    """Mesh in network axes (+Y up, +Z front) drawn with matplotlib's Z up: (x, −z, y), a proper
    rotation (no mirror); the camera looks at the character's front-left."""
    x, y, z = verts[:, 0], -verts[:, 2], verts[:, 1]
    col = colour if colour is not None else plt.cm.tab20((labels % 20) / 20.0)[faces[:, 0]]
    tri = ax.plot_trisurf(x, y, z, triangles=faces, linewidth=0, antialiased=False, shade=True)
    tri.set_facecolor(col)
    ax.set_xlim(-0.5, 0.5), ax.set_ylim(-0.5, 0.5), ax.set_zlim(-0.5, 0.5)
    ax.set_box_aspect((1, 1, 1))
    ax.view_init(elev=10, azim=-65)   # camera in front (−y_plt = +Z), turned towards the left
    ax.set_axis_off()
    ax.set_title(title, fontsize=7)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--motion-dir", default=str(default_motion_dir()))
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "docs/images/anny_poses.png"))
    args = ap.parse_args()
    model = load_anny()
    bank = MotionBank.from_bvh(args.motion_dir, sorted({c for c, _ in POSES}), model, progress=False)
    rows = [("ordinary", AnnyPairSampler(bank, [11, 12], model=model, stylize=0.0)),
            ("stylized", AnnyPairSampler(bank, [3, 7], model=model, stylize=1.0))]
    fig = plt.figure(figsize=(2.6 * (len(POSES) + 1), 6.4), dpi=100)
    n_col = len(POSES) + 1
    for r, (kind, sampler) in enumerate(rows):
        body = sampler.bodies([sampler.body_seeds[0]])[0]
        poses = [PoseRef(c, f) for c, f in POSES]
        rest, posed, _ = sampler.meshes([body] * len(poses), poses)
        rest, posed = rest.cpu().numpy(), posed.cpu().numpy()
        draw(fig.add_subplot(2, n_col, r * n_col + 1, projection="3d"), rest[0], sampler.faces,
             sampler.labels, f"{kind} body {body.seed}: rest", colour=(0.7, 0.7, 0.7, 1.0))
        for k, (clip, frame) in enumerate(POSES):
            draw(fig.add_subplot(2, n_col, r * n_col + k + 2, projection="3d"), posed[k], sampler.faces,
                 sampler.labels, f"{Path(clip).name}\nframe {frame}")
    fig.tight_layout()
    fig.savefig(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
