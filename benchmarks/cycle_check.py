"""How well the cycle check (sfpt_warp.cycle) flags bad transfers: per case the forward PMD
against the ground truth and the cycle error (GT-free), on the validation split (where the
threshold was chosen) or the test split (reported).

    python benchmarks/cycle_check.py --shared-dir ../shared --bank .gpu/motion_bank.safetensors \
        --split val [--thresholds 1.5 2 2.5 3] [--bad 5] [--fusion]

Prints per set the mean PMD and cycle error and their correlation, then over all cases per
threshold: how many transfers with PMD above ``--bad`` (% of height) are flagged, how many
flagged ones are not that bad, and the mean PMD of the flagged and unflagged cases. The forward
prediction and the cycle error are computed with the product's functions (rest halves,
``predict_transforms``, ``cycle_errors``) on the samples' network-space meshes.

``--fusion`` (a diagnostic, not a product feature): also the rotation-field baseline per case,
and the PMD of the vertex blends ``(1 − α) sfpt + α rotfield`` with α = 0.5 everywhere, and with
α gated by the cycle error, ``α = 0.5 · clip((cycle − 2) / 0.5, 0, 1)`` (the gate's numbers were
chosen on the validation split). ``--cycle-correction`` (also a diagnostic): the forward part
transforms corrected by the round trip's error, the way the decoder's self-correction uses the
source decoded onto itself: ``t += α_t (t^s − t^s_back)``, ``q = nlerp(1, q^s ⊗ q^s_back*, α_r) ⊗ q``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch


CORRECTIONS = ((0.25, 0.25), (0.5, 0.5), (1.0, 1.0), (1.0, 0.0))  # (rotation, translation) strengths


def _score(model, sample, device, corrections=()):
    """(target posed (Nt, 3), cycle error, [target posed with each cycle correction])."""
    import torch.nn.functional as F

    from sfpt_warp.batch import collate_meshes
    from sfpt_warp.cycle import cycle_errors
    from sfpt_warp.model import correct_by_error, matrix_to_quaternion
    from sfpt_warp.halves import lbs_frames, mesh_half, pair_halves, predict_transforms

    sb = collate_meshes([(sample.src.rest, sample.src.faces)], device)
    tb = collate_meshes([(sample.tgt.rest, sample.tgt.faces)], device)
    corrected = []
    with torch.no_grad():
        hs, ht = mesh_half(model, sb), mesh_half(model, tb)
        h, back_h = pair_halves(hs, ht), pair_halves(ht, hs)
        frames = [np.asarray(sample.src_posed, np.float64)]
        pred = predict_transforms(model, sb, frames, sample.src.faces, tb, halves=h)
        posed = lbs_frames(tb.verts[0], pred.weights, pred.centres, pred.quats, pred.translations)[0]
        cyc = cycle_errors(model, sb, tb, sample.tgt.faces, back_h, pred, frames)[0]
        if corrections:  # the decoder's self-correction, with the round trip's error instead
            back = predict_transforms(model, tb, [posed.double().cpu().numpy()], sample.tgt.faces, sb,
                                      halves=back_h)
            q_s = F.normalize(matrix_to_quaternion(pred.src_rot.to(pred.quats)), dim=-1)
            for a_rot, a_trans in corrections:
                t, q = correct_by_error(pred.translations, pred.quats, pred.src_trans.to(pred.quats), q_s,
                                        back.translations, back.quats, a_rot, a_trans)
                corrected.append(lbs_frames(tb.verts[0], pred.weights, pred.centres, q, t)[0].double().cpu().numpy())
    return posed.double().cpu().numpy(), float(cyc), corrected


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--shared-dir", required=True)
    p.add_argument("--bank", default=None, help="motion bank (.safetensors) for the anny clips")
    p.add_argument("--split", choices=["val", "test"], default="val")
    p.add_argument("--weights", default=None, help="weights file (default: the shipped ones)")
    p.add_argument("--n-anny", type=int, default=24)
    p.add_argument("--n-char", type=int, default=32)
    p.add_argument("--thresholds", type=float, nargs="*", default=[1.5, 2.0, 2.5, 3.0])
    p.add_argument("--bad", type=float, default=5.0, help="a transfer with PMD above this (%% height) is 'bad'")
    p.add_argument("--fusion", action="store_true", help="also score blends with the rotation-field baseline")
    p.add_argument("--cycle-correction", action="store_true",
                   help="also score the forward transforms corrected by the round trip's error (a diagnostic)")
    a = p.parse_args(argv)

    from sfpt_warp.evaluate.datasets import (ANIMAL_TEST_GROUPS, HUMANOID_TEST_GROUPS, anny_split_pairs,
                                             character_pairs)
    from sfpt_warp.evaluate.metrics import pmd
    from sfpt_warp.transfer import load_model
    from sfpt_warp.weights import DEFAULT_WEIGHTS

    t0 = time.time()
    anny = dict(shared_dir=a.shared_dir, bank=a.bank)
    if a.split == "val":
        sets = {
            "anny-val": anny_split_pairs(a.n_anny, "val", "ordinary", **anny),
            "anny-val-stylized": anny_split_pairs(a.n_anny, "val", "stylized", **anny),
            "val-cyberpunk": character_pairs(("quaternius/cyberpunk",), a.n_char, a.shared_dir, progress=False),
            "val-fox": character_pairs(("mesh2motion/fox",), a.n_char // 2, a.shared_dir, progress=False),
        }
    else:
        sets = {
            "anny-test": anny_split_pairs(a.n_anny, "test", "ordinary", **anny),
            "anny-test-stylized": anny_split_pairs(a.n_anny, "test", "stylized", **anny),
            "test-humanoids": character_pairs(HUMANOID_TEST_GROUPS, a.n_char, a.shared_dir, progress=False),
            "test-animals": character_pairs(ANIMAL_TEST_GROUPS, a.n_char, a.shared_dir, progress=False),
        }
    model = load_model(a.weights or DEFAULT_WEIGHTS, "cpu")
    print(f"## Cycle check on the {a.split} split ({a.weights or 'shipped weights'})\n")
    print("| set | cases | PMD mean | cycle error mean (median, max) | correlation |")
    print("|---|---:|---:|---:|---:|")
    all_p, all_c, fused, corr = [], [], {}, {}
    if a.fusion:
        from sfpt_warp.evaluate.baselines import RotationFieldTransfer
        rotfield = RotationFieldTransfer()
    for name, data in sets.items():
        ps, cs, fu, co = [], [], [], []
        for s in data:
            posed, c, fixed = _score(model, s, "cpu", CORRECTIONS if a.cycle_correction else ())
            co.append([pmd(f, s.tgt_posed, s.tgt.rest) for f in fixed])
            ps.append(pmd(posed, s.tgt_posed, s.tgt.rest))
            cs.append(c)
            if a.fusion:
                r = rotfield.predict(s).verts
                gate = 0.5 * np.clip((c - 2.0) / 0.5, 0.0, 1.0)
                fu.append([pmd(r, s.tgt_posed, s.tgt.rest), pmd(0.5 * (posed + r), s.tgt_posed, s.tgt.rest),
                           pmd((1 - gate) * posed + gate * r, s.tgt_posed, s.tgt.rest)])
        if a.fusion:
            fused[name] = (np.mean(ps), *np.mean(fu, axis=0))
        if a.cycle_correction:
            corr[name] = (np.mean(ps), *np.mean(co, axis=0))
        ps, cs = np.array(ps), np.array(cs)
        all_p.append(ps)
        all_c.append(cs)
        print(f"| {name} | {len(ps)} | {ps.mean():.2f} | {cs.mean():.2f} ({np.median(cs):.2f}, {cs.max():.2f}) | "
              f"{np.corrcoef(ps, cs)[0, 1]:.2f} |")
    P, C = np.concatenate(all_p), np.concatenate(all_c)
    rank = np.corrcoef(np.argsort(np.argsort(P)), np.argsort(np.argsort(C)))[0, 1]
    bad = P > a.bad
    print(f"\nAll {len(P)} cases: correlation {np.corrcoef(P, C)[0, 1]:.2f}, rank correlation {rank:.2f}; "
          f"{int(bad.sum())} with PMD > {a.bad:g}.\n")
    print(f"| flag above (cycle, % height) | flagged | PMD > {a.bad:g} flagged | flagged with PMD ≤ {a.bad:g} | "
          "PMD mean flagged / not |")
    print("|---:|---:|---:|---:|---:|")
    for t in a.thresholds:
        f = C > t
        hi = P[f].mean() if f.any() else float("nan")
        lo = P[~f].mean() if (~f).any() else float("nan")
        print(f"| {t:g} | {int(f.sum())} | {int((f & bad).sum())} of {int(bad.sum())} | {int((f & ~bad).sum())} | "
              f"{hi:.2f} / {lo:.2f} |")
    if a.fusion:
        print("\n| set | sfpt | rotfield | blend α = 0.5 | blend gated by the cycle error |")
        print("|---|---:|---:|---:|---:|")
        for name, v in fused.items():
            print(f"| {name} | " + " | ".join(f"{x:.2f}" for x in v) + " |")
    if a.cycle_correction:
        print("\n| set | sfpt | " + " | ".join(f"cycle correction ({r:g}, {t:g})" for r, t in CORRECTIONS) + " |")
        print("|---|---:|" + "---:|" * len(CORRECTIONS))
        for name, v in corr.items():
            print(f"| {name} | " + " | ".join(f"{x:.2f}" for x in v) + " |")
    print(f"\n({time.time() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
