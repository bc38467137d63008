"""Make a weights file from two: some parts of the network from one file, the rest from another.

    python benchmarks/splice_weights.py --base sfpt_warp/weights/sfpt_default.safetensors \
        --parts-from runs/full_cpu_srcfit/best.safetensors --parts skinning --out SPLICED.safetensors

``--parts`` names SFPT's top-level parts (``skinning``, ``encoder``, ``decoder``; comma-separated):
their tensors (parameters and BatchNorm statistics) come from ``--parts-from``, every other tensor
(the other parts and the inference settings: source fit, self-correction, upright) from
``--base``, as do the metadata. Both files are loaded into SFPT first (keys and shapes checked);
the result is written atomically. Used in session 8 to pair a fine-tuned skinning predictor
with the shipped encoder and decoder (docs/training.md); score the result with
``benchmarks/val_variants.py``.

``--alpha A`` (default 1) interpolates instead of replacing: each floating-point tensor of the
named parts becomes ``base + A · (donor − base)`` (A = 0.5: the mean of two fine-tunes of the same
start, "weight-space ensembling"); integer tensors (BatchNorm step counters) come from the donor.
"""

from __future__ import annotations

import argparse

from safetensors import safe_open

from sfpt_warp.train import FREEZABLE as PARTS  # SFPT's top-level parts, as training freezes them


def _mix(b, d, alpha: float):
    return b + alpha * (d - b) if d.is_floating_point() and alpha != 1.0 else d


def splice(base: dict, donor: dict, parts, alpha: float = 1.0) -> dict:
    """base, donor: SFPT state dicts; returns base with every tensor under ``part.`` taken from donor
    (alpha = 1) or interpolated towards it (floating tensors: base + alpha (donor - base))."""
    unknown = set(parts) - set(PARTS)
    if unknown:
        raise ValueError(f"unknown part(s) {sorted(unknown)}; choose from {', '.join(PARTS)}")
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must lie in [0, 1], got {alpha}")
    return {k: (_mix(v, donor[k], alpha) if k.split(".", 1)[0] in parts else v) for k, v in base.items()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--base", required=True)
    p.add_argument("--parts-from", required=True)
    p.add_argument("--parts", required=True, help="comma-separated: skinning, encoder, decoder")
    p.add_argument("--alpha", type=float, default=1.0, help="interpolation towards the donor (1: replace)")
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)

    from sfpt_warp.checkpoint import save_tensors
    from sfpt_warp.transfer import load_model

    parts = [s.strip() for s in a.parts.split(",") if s.strip()]
    with safe_open(a.base, "pt") as f:
        meta = f.metadata() or {}
    base = load_model(a.base, "cpu").state_dict()
    donor = load_model(a.parts_from, "cpu").state_dict()
    how = "from" if a.alpha == 1.0 else f"{a.alpha:g} of the way to"
    meta = {**meta, "spliced": f"{','.join(parts)} {how} {a.parts_from}"}
    save_tensors(a.out, splice(base, donor, parts, a.alpha), metadata=meta)
    print(f"{a.out}: {', '.join(parts)} {how} {a.parts_from}, the rest from {a.base}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
