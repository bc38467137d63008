"""Score network variants on the *validation* split (never the test split): anny val bodies x val
clips (ordinary and stylized), and the val character groups (quaternius/cyberpunk, mesh2motion/fox):
mean PMD (% of height) per set, and the semantic consistency of the predicted parts on the anny
sets (Pred→GT / GT→Pred over the distinct val bodies, as the evaluation harness scores it).

Used to choose between inference / architecture variants before anything touches the test split.

    python benchmarks/val_variants.py --shared-dir ../shared [--weights W ...] [--anchor both]
        [--correction 0,0 1,1 0.5,1] [--source-fit 0,0 3,0 3,1] [--fit-whole off 0.03] [--upright 0,0 40,80]
        [--mirror both] [--heading both --turn 0,0 10,10 15,-15] [--travel both --root-motion]
        [--piece-smoothing both] [--skinning both] [--beyond-top 4]
"""

from __future__ import annotations

import argparse
import itertools
import time

import numpy as np

from _args import number_pair  # benchmarks/_args.py, beside this script


def turned(sample, src_deg: float, tgt_deg: float):
    """A PairSample with its source (rest and posed) turned about +Y by ``src_deg`` and its target
    (rest and ground truth) by ``tgt_deg`` (+Z towards +X), about the network origin."""
    from dataclasses import replace

    from sfpt_warp.heading import rotation_about_y

    Rs, Rt = (rotation_about_y(d).astype(np.float32) for d in (src_deg, tgt_deg))
    tgt_posed = None if sample.tgt_posed is None else sample.tgt_posed @ Rt.T
    return replace(sample, src=replace(sample.src, rest=sample.src.rest @ Rs.T), src_posed=sample.src_posed @ Rs.T,
                   tgt=replace(sample.tgt, rest=sample.tgt.rest @ Rt.T), tgt_posed=tgt_posed)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--shared-dir", required=True)
    p.add_argument("--bank", default=None, help="motion bank (.safetensors) for the anny clips")
    p.add_argument("--weights", nargs="*", default=[None], help="weights files (default: the shipped ones)")
    p.add_argument("--anchor", choices=["off", "on", "both"], default="both",
                   help="decoder zero-motion anchor (TransformationDecoder.anchor)")
    p.add_argument("--correction", nargs="*", default=None, metavar="A_ROT,A_TRANS",
                   type=number_pair(float, float, "A_ROT,A_TRANS"),
                   help="decoder self-correction strengths to score (TransformationDecoder.correction); "
                        "default: the weights' own")
    p.add_argument("--source-fit", nargs="*", default=None, metavar="STEPS,MU",
                   type=number_pair(int, float, "STEPS,MU"),
                   help="joint LBS fit of the source transforms to score (SFPT.source_fit_setting); "
                        "default: the weights' own")
    p.add_argument("--fit-whole", nargs="*", default=None, metavar="MU|off",
                   type=lambda v: None if v == "off" else float(v),
                   help="the source fit's μ for sources in one main piece (SFPT.source_fit_whole; off = "
                        "the same μ for all); default: the weights' own")
    p.add_argument("--upright", nargs="*", default=None, metavar="START,FULL",
                   type=number_pair(float, float, "START,FULL"),
                   help="undo the source's global motion from START to FULL degrees (SFPT.upright_setting; "
                        "0,0 = off); default: the weights' own")
    p.add_argument("--mirror", choices=["off", "on", "both"], default="off",
                   help="test-time mirror average (sfpt_warp.mirror; SFPTMethod(mirror=True))")
    p.add_argument("--heading", choices=["off", "on", "both"], default="off",
                   help="test-time heading correction (sfpt_warp.heading; SFPTMethod(heading=True))")
    p.add_argument("--travel", choices=["off", "on", "both"], default="off",
                   help="the source's travel taken out and put back on the target (sfpt_warp.travel; "
                        "SFPTMethod(travel=True))")
    p.add_argument("--root-motion", action="store_true",
                   help="also score the two anny sets with the clips' horizontal root motion kept (-rm)")
    p.add_argument("--skinning", choices=["linear", "rotation", "both"], default="linear",
                   help="the target posed by LBS (the default) or by the rotation blend (sfpt_warp.rotation_skinning)")
    p.add_argument("--piece-smoothing", choices=["off", "on", "both"], default="on",
                   help="the weights of meshes in many pieces smoothed (sfpt_warp.piece_smoothing; the default)")
    p.add_argument("--precision", choices=["float32", "bfloat16", "both"], default="float32",
                   help="the network's message precision (SFPTMethod(precision=); PoseTransfer's default on AMX "
                        "CPUs is bfloat16)")
    p.add_argument("--turn", nargs="*", default=None, metavar="SRC,TGT", type=number_pair(float, float, "SRC,TGT"),
                   help="every pair turned about +Y: the source (rest and posed) by SRC degrees, the target "
                        "(rest and ground truth) by TGT; one table row per value")
    p.add_argument("--n-anny", type=int, default=48)
    p.add_argument("--n-char", type=int, default=24)
    p.add_argument("--rest-self", action="store_true", help="also score each val character at rest onto itself")
    p.add_argument("--centred", action="store_true",
                   help="score centred PMD (each mesh's vertex mean subtracted: the pose, not where it stands)")
    p.add_argument("--digits", type=int, default=2, help="decimals of the PMD columns (4 to break ties)")
    p.add_argument("--beyond-top", type=int, default=0, metavar="M",
                   help="also print, per set, the mean skinning weight a target vertex holds beyond its M "
                        "largest parts (what a rigged GLB with M joints per vertex cannot hold; 0: off)")
    a = p.parse_args(argv)

    from eval_test import rest_self_pairs  # benchmarks/eval_test.py, beside this script
    from sfpt_warp.evaluate.datasets import anny_split_pairs, character_pairs
    from sfpt_warp.evaluate.harness import labelled_consistency, note_labels
    from sfpt_warp.evaluate.metrics import pmd
    from sfpt_warp.evaluate.network import SFPTMethod

    sets = {
        "anny-val": anny_split_pairs(a.n_anny, "val", "ordinary", shared_dir=a.shared_dir, bank=a.bank),
        "anny-val-stylized": anny_split_pairs(a.n_anny, "val", "stylized", shared_dir=a.shared_dir, bank=a.bank),
        **({"anny-val-rm": anny_split_pairs(a.n_anny, "val", "ordinary", shared_dir=a.shared_dir, bank=a.bank,
                                            root_motion=True),
            "anny-val-stylized-rm": anny_split_pairs(a.n_anny, "val", "stylized", shared_dir=a.shared_dir,
                                                     bank=a.bank, root_motion=True)} if a.root_motion else {}),
        "val-cyberpunk": character_pairs(("quaternius/cyberpunk",), a.n_char, a.shared_dir),
        "val-fox": character_pairs(("mesh2motion/fox",), min(a.n_char, 12), a.shared_dir),
    }
    if a.rest_self:
        chars = sets["val-cyberpunk"] + sets["val-fox"]
        sets["val-chars-rest-self"] = rest_self_pairs(chars, len(chars))
    switch = {"off": [False], "on": [True], "both": [False, True]}  # --anchor / --mirror values
    anchors, mirrors, headings, travels = switch[a.anchor], switch[a.mirror], switch[a.heading], switch[a.travel]
    smoothings = switch[a.piece_smoothing]
    skinnings = ["linear", "rotation"] if a.skinning == "both" else [a.skinning]
    precisions = ["float32", "bfloat16"] if a.precision == "both" else [a.precision]
    turns = [(0.0, 0.0)] if a.turn is None else [tuple(map(float, v)) for v in a.turn]
    corrections, fits, uprights = ([None] if v is None else v for v in (a.correction, a.source_fit, a.upright))
    wholes = ["own"] if a.fit_whole is None else a.fit_whole  # "own": leave the weights' setting
    labelled_sets = [n for n in sets if n.startswith("anny") and not n.endswith("-rm")]
    beyond = [f" | {n} beyond top {a.beyond_top}" for n in sets] if a.beyond_top > 0 else []
    print("| weights | anchor | self-correction | source fit | fit whole | upright | mirror | heading | travel | precision | "
          "piece smoothing | skinning | turn | "
          + " | ".join(sets) + "".join(f" | {n} P→G / G→P" for n in labelled_sets) + "".join(beyond) + " |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|" + "---|" * (len(sets) + len(labelled_sets) + len(beyond)))
    for w in a.weights:
        m = SFPTMethod(weights=w, device="cpu")
        for anchor, corr, fit, whole, up, mirror, heading, travel, precision, smooth, skin, turn in itertools.product(
                anchors, corrections, fits, wholes, uprights, mirrors, headings, travels, precisions, smoothings,
                skinnings, turns):
            m.mirror, m.heading, m.travel, m.skinning = mirror, heading, travel, skin
            m.model.skinning.piece_smoothing = smooth
            m.model.set_message_precision(precision)
            if whole != "own":
                m.model.source_fit_whole = whole
            m.model.decoder.anchor = anchor
            if corr is not None:
                m.model.decoder.correction = corr
            if fit is not None:
                m.model.source_fit_setting = fit
            if up is not None:
                m.model.upright_setting = up
            t0 = time.time()
            row, sem, spread = [], [], []
            for name, data in sets.items():
                data = [turned(s, *turn) for s in data] if turn != (0.0, 0.0) else data
                preds = m.predict_batch(data)
                row.append(f"{np.mean([pmd(pr.verts, s.tgt_posed, s.tgt.rest, centred=a.centred) for s, pr in zip(data, preds)]):.{a.digits}f}")
                if name in labelled_sets:  # each distinct body once (its first prediction), as the harness does
                    first = {}
                    for s, pr in zip(data, preds):
                        note_labels(first, s, pr.weights)
                    c = labelled_consistency(first)
                    sem.append(f"{c['pred_to_gt']:.3f} / {c['gt_to_pred']:.3f}")
                if a.beyond_top > 0:  # each case's mean over its vertices, then over the cases
                    spread.append(f"{np.mean([1 - np.sort(pr.weights, 1)[:, -a.beyond_top:].sum(1).mean() for pr in preds]):.3f}")
            print(f"| {w or 'shipped'} | {anchor} | {m.model.decoder.correction} | {m.model.source_fit_setting} | "
                  f"{m.model.source_fit_whole} | "
                  f"{m.model.upright_setting} | {'on' if mirror else 'off'} | {'on' if heading else 'off'} | "
                  f"{'on' if travel else 'off'} | {precision} | {'on' if smooth else 'off'} | {skin} | "
                  f"{turn[0]:g}, {turn[1]:g} | "
                  + " | ".join(row + sem + spread) + f" |  ({time.time() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
