"""Does a network's decoder expect the encoder's features normalised per batch (as in training
mode) or with the running statistics (as at inference)? (The decoder has no BatchNorm of its own.)

    python benchmarks/bn_mismatch.py --weights W.safetensors [W2 ...] [--n 48] [--seed 8]

Scores anny val pairs (the trainer's validation source, batches of 8) two ways: everything in
eval mode (inference), and the encoder's BatchNorms on batch statistics (the skinning predictor
stays in eval mode, running statistics left untouched). A decoder trained with the encoder in training mode scores better
with batch statistics than at inference: the train / inference mismatch that ``norm_eval`` (or
freezing the encoder) avoids. Mean PMD, % of height. Needs the data environment of the trainer.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from sfpt_warp.model import MaskedBatchNorm
from sfpt_warp.train import build_val_sets, sample_pmds
from sfpt_warp.transfer import load_model


def _batch_stats(part) -> None:
    """Batch statistics in the BatchNorms of ``part``, running statistics left as they are."""
    for mod in part.modules():
        if isinstance(mod, MaskedBatchNorm):
            mod.train()
            mod.momentum = 0.0  # running = (1 - 0) * running + 0 * batch: unchanged


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--weights", nargs="+", required=True)
    p.add_argument("--n", type=int, default=48)
    p.add_argument("--seed", type=int, default=8)
    a = p.parse_args(argv)
    spec = {"anny": {"kind": "anny", "stylize": 0.0, "stylized_fraction": 0.0}}
    samples = build_val_sets(spec, a.seed, a.n, torch.device("cpu"))["anny"]
    print(f"{len(samples)} anny val pairs (seed {a.seed})\n")
    print("| weights | inference (eval) | encoder on batch statistics |")
    print("|---|---:|---:|")
    for w in a.weights:
        model = load_model(w).eval()
        row = [np.mean(sample_pmds(model, samples, "cpu"))]
        _batch_stats(model.encoder)
        row.append(np.mean(sample_pmds(model, samples, "cpu")))
        print(f"| {w} | " + " | ".join(f"{v:.2f}" for v in row) + " |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
