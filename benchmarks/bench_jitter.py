"""Jitter of transferred motion, per frame and with temporal smoothing (sfpt_warp.motion).

    python benchmarks/bench_jitter.py --shared-dir ../shared [--bank .gpu/motion_bank.safetensors]
        [--frames 60] [--start 100] [--sigmas 0 1 2 4] [--source-fit 10,0.1 0,0]

Two held-out anny bodies of the test split (the first two seeds of its ordinary pool: source and
target), consecutive frames of the test split's first CMU clip and first Bandai-Namco clip; the
ground truth is the same frames on the target body. Each sequence goes through
``sfpt_warp.motion.transfer_sequence`` (the shipped weights, CPU) with Gaussian smoothing of the
part transforms at each ``sigma`` (frames; 0 = per frame), and is scored with
``sfpt_warp.evaluate.metrics.jitter`` (acceleration error against the ground truth's, the
prediction's and the motion's own acceleration, % of the target's height per frame²) and the mean
vertex distance to the ground truth (PMD, % of height). Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from _args import number_pair  # benchmarks/_args.py, beside this script


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--shared-dir", required=True)
    p.add_argument("--bank", default=None, help="motion bank (.safetensors); default: retarget the BVH files")
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--start", type=int, default=100)
    p.add_argument("--sigmas", type=float, nargs="*", default=[0.0, 1.0, 2.0, 4.0])
    p.add_argument("--source-fit", nargs="*", default=[None], metavar="STEPS,MU",
                   type=number_pair(int, float, "STEPS,MU"),
                   help="SFPT.source_fit_setting values to compare (default: the weights' own)")
    a = p.parse_args(argv)

    import trimesh

    from sfpt_warp.data.anny_pairs import AnnyPairSampler, PoseRef
    from sfpt_warp.data.splits import get_split
    from sfpt_warp.evaluate.datasets import load_bank
    from sfpt_warp.evaluate.metrics import jitter, pmd
    from sfpt_warp.motion import transfer_sequence
    from sfpt_warp.transfer import PoseTransfer

    sp = get_split("test", shared_dir=a.shared_dir)
    clips = sorted(sp.motion_clips)
    picked = [next(c for c in clips if c.startswith("cmu")), next(c for c in clips if not c.startswith("cmu"))]
    bank = load_bank(picked, a.bank, a.shared_dir)
    seeds = list(sp.body_seed_range("ordinary"))[:2]
    sampler = AnnyPairSampler(bank, seeds, stylize=0.0, seed=0)
    pt = PoseTransfer.from_pretrained(device="cpu")
    print("| clip | source fit | sigma (frames) | acc_error | acc_pred | acc_gt | PMD, % h | s |")
    print("|---|---|---|---|---|---|---|---|")
    for clip in picked:
        n = bank.clip(clip).n_frames
        start = min(a.start, max(0, n - a.frames))
        poses = [PoseRef(clip, f) for f in range(start, min(n, start + a.frames))]
        pairs = sampler.generate([seeds[0]] * len(poses), [seeds[1]] * len(poses), poses)
        s0 = pairs[0]
        src = trimesh.Trimesh(s0.src.rest, s0.src.faces, process=False)
        tgt = trimesh.Trimesh(s0.tgt.rest, s0.tgt.faces, process=False)
        frames = [pr.src_posed for pr in pairs]
        gt = np.stack([pr.tgt_posed for pr in pairs])
        for fit in a.source_fit:
            if fit is not None:
                pt.model.source_fit_setting = fit
            for sigma in a.sigmas:
                t0 = time.time()
                seq = transfer_sequence(pt, src, frames, tgt, smooth=sigma)
                dt = time.time() - t0
                j = jitter(seq.vertices, gt, s0.tgt.rest)
                err = float(np.mean([pmd(v, g, s0.tgt.rest) for v, g in zip(seq.vertices, gt)]))
                print(f"| {clip} ({len(poses)} frames from {start}) | {pt.model.source_fit_setting} | {sigma:g} | "
                      f"{j['acc_error']:.3f} | {j['acc_pred']:.3f} | {j['acc_gt']:.3f} | {err:.2f} | {dt:.1f} |",
                      flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
