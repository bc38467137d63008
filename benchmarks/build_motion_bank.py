"""Build the retargeted motion bank (and optionally a compact anny cache) for offline training.

    python benchmarks/build_motion_bank.py --out motion_bank.safetensors \\
        [--motion-dir DIR] [--clips clips.txt] [--fps 30] [--dtype float16] [--anny-cache-out DIR]
        [--benchmark]

DIR defaults to $SFPT_SHARED_DIR/data/motion, else ../shared/data/motion beside the checkout.
``--clips`` is a text file with one clip name a line (paths relative to DIR without .bvh, as
``sfpt_warp.data.motion_bank.list_clips`` gives them); default every clip. ``--anny-cache-out``
copies only the ``build_compact_model_data_*`` file of the project's anny configuration into DIR:
point ``ANNY_CACHE_DIR`` at it on the training machine. ``--benchmark`` times pair generation.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import torch

from sfpt_warp.data.anny_bodies import export_compact_cache, load_anny
from sfpt_warp.data.motion_bank import MotionBank, list_clips


def default_motion_dir() -> Path:
    env = os.environ.get("SFPT_SHARED_DIR")
    base = Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared"
    return base / "data" / "motion"


def benchmark(bank: MotionBank, device: str, batch: int = 64, repeats: int = 3) -> float:
    """Meshes per second of AnnyPairSampler.sample (4 meshes a pair: 2 rest + 2 posed)."""
    from sfpt_warp.data.anny_pairs import AnnyPairSampler

    sampler = AnnyPairSampler(bank, range(1000), stylize=0.5, device=device)
    sampler.sample(4)  # warm-up (Warp kernel load)
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        sampler.sample(batch)
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        best = min(best, time.perf_counter() - t)
    return 4 * batch / best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--motion-dir", default=str(default_motion_dir()))
    ap.add_argument("--clips", default=None)
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--dtype", choices=["float16", "float32"], default="float16")
    ap.add_argument("--anny-cache-out", default=None)
    ap.add_argument("--benchmark", action="store_true")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()

    names = None
    if args.clips:
        names = [ln.strip() for ln in Path(args.clips).read_text().splitlines() if ln.strip()]
    else:
        names = list_clips(args.motion_dir)
    t = time.perf_counter()
    bank = MotionBank.from_bvh(args.motion_dir, names, load_anny(), fps=args.fps)
    size = bank.save(args.out, dtype=getattr(torch, args.dtype))
    print(f"{len(bank)} clips, {bank.n_frames} frames at <= {args.fps:g} fps -> {args.out}: "
          f"{size / 2**20:.1f} MiB ({time.perf_counter() - t:.0f} s)")
    if args.anny_cache_out:
        n = export_compact_cache(args.anny_cache_out)
        print(f"compact anny cache -> {args.anny_cache_out}: {n / 2**20:.1f} MiB")
    if args.benchmark:
        rate = benchmark(bank, args.device)
        print(f"pair generation on {args.device}: {rate:.0f} meshes/s (batches of 64 pairs)")


if __name__ == "__main__":
    main()
