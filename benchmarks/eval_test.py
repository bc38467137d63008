"""The quality table: the trained network and every baseline on the test split (docs/results.md).

    python benchmarks/eval_test.py [--shared-dir DIR] [--bank motion_bank.safetensors] \\
        [--weights W.safetensors] [--out out/eval_test] [--images docs/images] \\
        [--n-anny 64] [--n-stylized 64] [--n-humanoid 48] [--n-animal 48] [--n-diag 32]

Datasets (fixed seed): anny test bodies (ordinary / stylized pool) x all test clips; rigged test
characters with ground truth, humanoid (kaykit_adventurers, mesh2motion/human) and non-humanoid
(quaternius/animals); diagnostics: anny val and anny *train* bodies x clips (same sampler
settings as the test set), to tell under-training (train ~ test) from poor generalisation
(train << test). Methods: rest, nn_disp, rotfield, sfpt.

Writes into ``--out`` the harness report (results.md/json, PNGs) plus ``targets.md`` /
``targets.json`` (each project target: value, threshold, met / missed) and ``breakdown.md``
(per body kind / clip source / character pair). The case pictures are copied to
``<images>/results_<dataset>.png``. Also self-transfer diagnostics: ``diag-self-*`` (targets
posed onto themselves, :func:`self_pairs`) and ``diag-rest-self-*`` (targets at rest onto
themselves, :func:`rest_self_pairs`).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from sfpt_warp.evaluate import NNDisplacement, RestBaseline, RotationFieldTransfer, evaluate
from sfpt_warp.evaluate.datasets import ANIMAL_TEST_GROUPS, HUMANOID_TEST_GROUPS, anny_split_pairs, character_pairs
from sfpt_warp.evaluate.network import SFPTMethod
from sfpt_warp.evaluate.report import markdown_tables

BASELINES = ("rest", "nn_disp", "rotfield")
HUMANOID_SETS = ("anny-test", "anny-test-stylized", "test-humanoids")


# --------------------------------------------------------------------------- targets
def _summary(res, dataset: str, method: str) -> dict:
    for s in res.summary:
        if s["dataset"] == dataset and s["method"] == method:
            return s
    raise KeyError((dataset, method))


def check_targets(res) -> list[dict]:
    """Each project target as {target, value, threshold, met}; PMD in % of height."""
    out = []

    def add(name, value, op, thr):
        met = bool(value <= thr) if op == "<=" else bool(value >= thr)
        out.append({"target": name, "value": float(value), "op": op, "threshold": float(thr), "met": met})

    def pmd(d, m="sfpt"):
        return _summary(res, d, m)["pmd_mean"]

    have = set(res.datasets)
    if "anny-test" in have:
        add("anny test PMD", pmd("anny-test"), "<=", 1.5)
    if "anny-test-stylized" in have:
        add("stylized anny test PMD", pmd("anny-test-stylized"), "<=", 2.5)
    if "test-humanoids" in have:
        add("humanoid characters PMD", pmd("test-humanoids"), "<=", 3.0)
        add("humanoid characters PMD / nn_disp PMD", pmd("test-humanoids") / pmd("test-humanoids", "nn_disp"), "<=", 0.5)
    if "test-animals" in have:
        add("animals PMD / nn_disp PMD", pmd("test-animals") / pmd("test-animals", "nn_disp"), "<=", 0.7)
    for d in HUMANOID_SETS:
        if d in have:
            for b in BASELINES:
                add(f"{d}: {b} PMD / sfpt PMD", pmd(d, b) / pmd(d), ">=", 1.5)
    if "anny-test" in have:
        s = _summary(res, "anny-test", "sfpt")
        add(f"semantic consistency Pred→GT (anny test, {s['sem_characters']} bodies)", s["sem_pred_to_gt"], ">=", 0.95)
        add(f"semantic consistency GT→Pred (anny test, {s['sem_characters']} bodies)", s["sem_gt_to_pred"], ">=", 0.90)
    return out


def targets_markdown(rows: list[dict]) -> str:
    lines = ["| target | value | goal | |", "|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['target']} | {r['value']:.3f} | {r['op']} {r['threshold']:g} | "
                     f"{'met' if r['met'] else '**missed**'} |")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- breakdowns
def _groups_anny(s) -> dict[str, str]:
    """Breakdown keys of an anny case: body kind, rest-pose difference, clip source."""
    src, tgt = s.meta["src_body"], s.meta["tgt_body"]
    d_arm = abs(src["arm_raise"] - tgt["arm_raise"])
    clip = s.meta["clip"]
    source = "cmu" if clip.startswith("cmu/") else "/".join(clip.split("/")[:2])
    age = tgt["phenotype"][1]
    return {
        "|Δ rest arm raise| src vs tgt": "< 0.25" if d_arm < 0.25 else ("0.25–0.5" if d_arm < 0.5 else ">= 0.5"),
        "target rest arms": "A-pose-like (raise < 0.5)" if tgt["arm_raise"] < 0.5 else "T-pose-like (raise >= 0.5)",
        "target age (anny phenotype)": "child (< 0.25)" if age < 0.25 else "adult",
        "clip source": source,
    }


def _groups_character(s) -> dict[str, str]:
    a, b = (p.rsplit("/", 1)[-1].rsplit(".", 1)[0] for p in s.meta["pair"])
    return {"group": s.meta["group"], "directed pair": f"{a} → {b}", "match": s.meta["match"]}


def _motion_bin(rest_pmd: float) -> str:
    for hi, label in ((10, "a: < 10"), (20, "b: 10–20"), (40, "c: 20–40")):
        if rest_pmd < hi:
            return label
    return "d: >= 40"


def breakdown(res, samples: dict[str, list], methods: list[str]) -> str:
    """Mean PMD per breakdown key (rows) x method (columns), one table per dataset and key."""
    by_id = {d: {str(s.meta["id"]): s for s in ss} for d, ss in samples.items()}
    lines = []
    for d, ss in samples.items():
        if not ss:
            continue
        key_fn = _groups_anny if "src_body" in ss[0].meta else _groups_character
        cells: dict[str, dict[str, dict[str, list]]] = defaultdict(lambda: defaultdict(lambda: defaultdict(list)))
        rest_pmd = {r["case"]: r["pmd"] for r in res.rows if r["dataset"] == d and r["method"] == "rest"}
        for r in res.rows:
            if r["dataset"] != d:
                continue
            keys = key_fn(by_id[d][r["case"]])
            if r["case"] in rest_pmd:
                keys["motion from rest (rest-baseline PMD)"] = _motion_bin(rest_pmd[r["case"]])
            for key, val in keys.items():
                cells[key][val][r["method"]].append(r["pmd"])
        for key, vals in cells.items():
            lines += [f"#### {d}: by {key}", "", "| " + key + " | n | " + " | ".join(methods) + " |",
                      "|---|---|" + "---|" * len(methods)]
            for val in sorted(vals):
                n = len(vals[val][methods[0]])
                lines.append(f"| {val} | {n} | " + " | ".join(f"{np.mean(vals[val][m]):.2f}" for m in methods) + " |")
            lines.append("")
    return "\n".join(lines)


# --------------------------------------------------------------------------- self-transfer
def self_pairs(samples: list, n: int) -> list:
    """The targets of the first ``n`` cases transferred onto themselves (source = target, same
    pose). Every correspondence baseline is exact here (nn_disp = 0); the network's error
    measures how well it reads and re-poses *that kind of mesh*, without any shape transfer."""
    from sfpt_warp.data.sample import PairSample

    out = []
    for s in samples[:n]:
        out.append(PairSample(s.tgt, s.tgt_posed, s.tgt, s.tgt_posed, {**s.meta, "id": f"self:{s.meta['id']}"}))
    return out


def rest_self_pairs(samples: list, n: int) -> list:
    """The distinct targets of ``samples`` (at most ``n``), at rest, transferred onto themselves:
    no pose change at all, so the ideal output (and the rest baseline) is exact."""
    from sfpt_warp.data.sample import PairSample

    out, seen = [], set()
    for s in samples:
        if s.tgt.name in seen or len(out) >= n:
            continue
        seen.add(s.tgt.name)
        out.append(PairSample(s.tgt, s.tgt.rest, s.tgt, s.tgt.rest, {"id": f"rest-self:{s.tgt.name}"}))
    return out


# --------------------------------------------------------------------------- main
def build_datasets(a) -> dict[str, list]:
    from sfpt_warp.data.anny_bodies import load_anny

    model = load_anny("cpu")
    common = dict(shared_dir=a.shared_dir, bank=a.bank, seed=a.seed, model=model, progress=None)
    sets: dict[str, list] = {}
    t0 = time.perf_counter()
    if a.n_anny:
        sets["anny-test"] = anny_split_pairs(a.n_anny, "test", "ordinary", **common)
    if a.n_stylized:
        sets["anny-test-stylized"] = anny_split_pairs(a.n_stylized, "test", "stylized", **common)
    if a.n_humanoid:
        sets["test-humanoids"] = character_pairs(HUMANOID_TEST_GROUPS, a.n_humanoid, a.shared_dir, a.seed)
    if a.n_animal:
        sets["test-animals"] = character_pairs(ANIMAL_TEST_GROUPS, a.n_animal, a.shared_dir, a.seed)
    if a.n_self:
        for d, name in (("anny-test", "diag-self-anny"), ("test-humanoids", "diag-self-humanoids")):
            if d in sets:
                sets[name] = self_pairs(sets[d], a.n_self)
        for d, name in (("anny-test", "diag-rest-self-anny"), ("test-humanoids", "diag-rest-self-humanoids")):
            if d in sets:
                sets[name] = rest_self_pairs(sets[d], a.n_self)
    if a.n_diag:
        sets["diag-anny-val"] = anny_split_pairs(a.n_diag, "val", "ordinary", **common)
        sets["diag-anny-train"] = anny_split_pairs(a.n_diag, "train", "ordinary", **common)
    print(f"datasets built in {time.perf_counter() - t0:.0f} s: " + ", ".join(f"{k} {len(v)}" for k, v in sets.items()))
    return sets


def copy_images(out: Path, images: Path, datasets) -> list[Path]:
    """Copy the harness's case pictures of the test sets and self-transfer diagnostics to
    ``images/results_<dataset>.png``, reduced to a 64-colour palette (~45 KB each)."""
    from PIL import Image

    from sfpt_warp.evaluate.report import _safe

    images.mkdir(parents=True, exist_ok=True)
    done = []
    for d in datasets:
        src = out / f"case_{_safe(d)}.png"
        if src.is_file() and (not d.startswith("diag-") or d.startswith("diag-self")):  # not rest-self: nothing moves
            dst = images / f"results_{_safe(d)}.png"
            with Image.open(src) as im:
                im.convert("RGB").quantize(colors=64, method=Image.Quantize.MEDIANCUT).save(dst, optimize=True)
            done.append(dst)
    return done


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--shared-dir", default=os.environ.get("SFPT_SHARED_DIR"),
                   help="the shared data folder (default $SFPT_SHARED_DIR)")
    p.add_argument("--bank", default=os.environ.get("SFPT_MOTION_BANK"),
                   help="motion bank .safetensors (default $SFPT_MOTION_BANK; else the BVH files are retargeted)")
    p.add_argument("--weights", default=None, help="SFPT weights (default: the shipped ones)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", default="out/eval_test")
    p.add_argument("--images", default=None, help="copy the case pictures here as results_<dataset>.png")
    p.add_argument("--n-anny", type=int, default=64)
    p.add_argument("--n-stylized", type=int, default=64)
    p.add_argument("--n-humanoid", type=int, default=48)
    p.add_argument("--n-animal", type=int, default=48)
    p.add_argument("--n-diag", type=int, default=32, help="anny val and train cases each (0 = none)")
    p.add_argument("--n-self", type=int, default=16,
                   help="self-transfer cases of anny-test and test-humanoids targets each (0 = none)")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--refine", action="store_true", help="also score sfpt_refine (network + test-time refinement)")
    p.add_argument("--heading", action="store_true",
                   help="also score sfpt_heading (the network with the heading correction, sfpt_warp.heading)")
    p.add_argument("--mirror", action="store_true",
                   help="also score sfpt_mirror (the network averaged with its run on the mirrored pair)")
    p.add_argument("--bf16", action="store_true",
                   help="also score sfpt_bf16 (the network with bfloat16 messages: PoseTransfer's default on AMX CPUs)")
    p.add_argument("--travel", action="store_true",
                   help="also score sfpt_travel (the source's travel taken out and put back, sfpt_warp.travel)")
    p.add_argument("--unsmoothed", action="store_true",
                   help="also score sfpt_unsmoothed (the weights of meshes in many pieces left as predicted, "
                        "without sfpt_warp.piece_smoothing)")
    p.add_argument("--refine-w-edge", type=float, default=None, help="with --refine: the edge weight (default: refine's)")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    if a.shared_dir is None:
        p.error("no shared folder: pass --shared-dir or set SFPT_SHARED_DIR")
    out = Path(a.out)
    t_start = time.perf_counter()
    sets = build_datasets(a)
    net = SFPTMethod(a.weights, device=a.device, batch_size=a.batch_size)
    methods = [RestBaseline(), NNDisplacement(), RotationFieldTransfer(), net]
    if a.refine:
        opts = {} if a.refine_w_edge is None else {"w_edge": a.refine_w_edge}
        methods.append(SFPTMethod(a.weights, device=a.device, batch_size=a.batch_size, name="sfpt_refine", refine=True,
                                  refine_options=opts))
    if a.mirror:
        methods.append(SFPTMethod(a.weights, device=a.device, batch_size=a.batch_size, name="sfpt_mirror", mirror=True))
    if a.heading:
        methods.append(SFPTMethod(a.weights, device=a.device, batch_size=a.batch_size, name="sfpt_heading", heading=True))
    if a.bf16:
        methods.append(SFPTMethod(a.weights, device=a.device, batch_size=a.batch_size, name="sfpt_bf16",
                                  precision="bfloat16"))
    if a.travel:
        methods.append(SFPTMethod(a.weights, device=a.device, batch_size=a.batch_size, name="sfpt_travel", travel=True))
    if a.unsmoothed:
        methods.append(SFPTMethod(a.weights, device=a.device, batch_size=a.batch_size, name="sfpt_unsmoothed"))
        methods[-1].model.skinning.piece_smoothing = False
    res = evaluate(methods, sets, out, batch_size=a.batch_size)
    targets = check_targets(res)
    names = [m.name for m in methods]
    (out / "targets.json").write_text(json.dumps(targets, indent=1))
    (out / "targets.md").write_text(targets_markdown(targets))
    # self-transfer cases keep their original case's meta: not broken down
    (out / "breakdown.md").write_text(breakdown(res, {k: v for k, v in sets.items() if "self" not in k}, names))
    if a.images:
        for f in copy_images(out, Path(a.images), res.datasets):
            print("picture:", f)
    print(markdown_tables(res))
    print(targets_markdown(targets))
    secs = {s["dataset"]: s["seconds_mean"] for s in res.summary if s["method"] == "sfpt"}
    print("sfpt s/case:", {k: round(v, 3) for k, v in secs.items()})
    print(f"total {time.perf_counter() - t_start:.0f} s; report in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
