"""PMD before / after test-time refinement (``sfpt_warp.refine``) on held-out anny pairs.

    python benchmarks/bench_refine.py --n 8                              # proxy (no trained model)
    python benchmarks/bench_refine.py --n 16 --weights run/best.safetensors --device cuda

Needs the shared folder (``--shared-dir`` or $SFPT_SHARED_DIR) for the test-split motion clips.

Without ``--weights`` the "prediction" is a realistic proxy: the target's ground-truth part
transforms (weighted Procrustes between target rest and ground-truth pose, on soft weights made
by smoothing the ground-truth labels over the mesh) corrupted with noise (``--rot-noise`` degrees
and ``--trans-noise`` % of height, Gaussian per part). The source part transforms ``T^s`` are
fitted the same way on the source. With ``--weights`` (an SFPT state dict in safetensors) the
network's own weights, centres, ``T^t`` and ``T^s`` are used.

Prints one markdown row per pair and a summary: PMD (% of height) before / after, relative change,
steps run, ms per target (refinement only; one target at a time, like the PoseTransfer API), device.
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np
import torch

from sfpt_warp.batch import collate_pairs
from sfpt_warp.evaluate.anny_example import anny_test_pairs
from sfpt_warp.evaluate.metrics import pmd
from sfpt_warp.mesh.topology import unique_edges
from sfpt_warp.model import SFPT, matrix_to_quaternion
from sfpt_warp.ops import lbs, weighted_procrustes
from sfpt_warp.refine import quat_mul, refine_transforms

NUM_PARTS = 40


def soft_label_weights(labels: np.ndarray, edges: np.ndarray, n_parts: int = NUM_PARTS, iters: int = 3) -> np.ndarray:
    """(N, K) soft weights: one-hot labels smoothed ``iters`` times over the 1-ring (row-normalised).

    A stand-in for the network's soft skinning: rigid inside parts, blended over ~``iters`` rings
    at part boundaries. Unlabelled vertices (-1) start uniform.
    """
    n = labels.shape[0]
    w = np.zeros((n, n_parts))
    ok = labels >= 0
    w[np.flatnonzero(ok), labels[ok]] = 1.0
    w[~ok] = 1.0 / n_parts
    for _ in range(iters):
        acc = w.copy()
        np.add.at(acc, edges[:, 0], w[edges[:, 1]])
        np.add.at(acc, edges[:, 1], w[edges[:, 0]])
        w = acc / acc.sum(1, keepdims=True)
    return w


def random_rotation_quats(n: int, sigma_deg: float, gen: torch.Generator) -> torch.Tensor:
    """(n, 4) xyzw rotations about random axes by N(0, sigma) degrees."""
    axis = torch.nn.functional.normalize(torch.randn(n, 3, generator=gen, dtype=torch.float64), dim=-1)
    ang = torch.randn(n, 1, generator=gen, dtype=torch.float64) * math.radians(sigma_deg)
    return torch.cat([axis * torch.sin(ang / 2), torch.cos(ang / 2)], -1)


def proxy_case(sample, rot_noise: float, trans_noise: float, seed: int, device: str):
    """Refinement inputs for one pair from ground truth + noise (see the module docstring)."""
    f = torch.float32
    tgt_edges = unique_edges(np.asarray(sample.tgt.faces))
    src_edges = unique_edges(np.asarray(sample.src.faces))
    wt = torch.as_tensor(soft_label_weights(sample.tgt.labels, tgt_edges), dtype=f, device=device)[None]
    ws = torch.as_tensor(soft_label_weights(sample.src.labels, src_edges), dtype=f, device=device)[None]
    rest = torch.as_tensor(sample.tgt.rest, dtype=f, device=device)[None]
    gt = torch.as_tensor(sample.tgt_posed, dtype=f, device=device)[None]
    R, t, c = weighted_procrustes(rest, gt, wt, return_centres=True)
    s_rest = torch.as_tensor(sample.src.rest, dtype=f, device=device)[None]
    s_posed = torch.as_tensor(sample.src_posed, dtype=f, device=device)[None]
    Rs, ts = weighted_procrustes(s_rest, s_posed, ws)
    gen = torch.Generator().manual_seed(seed)
    q_gt = matrix_to_quaternion(R)
    dq = random_rotation_quats(NUM_PARTS, rot_noise, gen).to(q_gt)[None]
    q = quat_mul(dq, q_gt)
    t_noisy = t + torch.randn(t.shape, generator=gen, dtype=torch.float64).to(t) * trans_noise / 100.0
    fit = lbs(rest, wt, c, q_gt, t)
    return dict(rest=rest, weights=wt, centres=c, quats=q, translations=t_noisy,
                edges=torch.as_tensor(tgt_edges, device=device)[None], source=(Rs, ts), fit=fit, gt=gt)


def model_case(model: SFPT, sample, device: str):
    """Refinement inputs for one pair from the network's prediction."""
    b = collate_pairs([sample], device)
    with torch.no_grad():
        out = model(b, cycle=False)
    return dict(rest=b.tgt_rest.verts, weights=out.tgt_weights, centres=out.tgt_centres, quats=out.tgt_quat,
                translations=out.tgt_trans, edges=b.tgt_rest.edges, n_verts=b.tgt_rest.n_verts,
                n_edges=b.tgt_rest.n_edges, source=(out.src_rot, out.src_trans), fit=None,
                gt=b.tgt_posed)  # fmt: skip


def run_case(case: dict, device: str, refine_kw: dict) -> dict:
    """PMD before / after, steps and time for one case."""
    rest, gt = case["rest"], case["gt"]
    n = int(case.get("n_verts", torch.tensor([rest.shape[1]]))[0])
    before = lbs(rest, case["weights"], case["centres"], case["quats"], case["translations"])
    q, t, info = refine_transforms(case["rest"], case["weights"], case["centres"], case["quats"],
                                   case["translations"], case["edges"], n_verts=case.get("n_verts"),
                                   n_edges=case.get("n_edges"), source=case["source"], **refine_kw)  # fmt: skip
    after = lbs(rest, case["weights"] if info.weights is None else info.weights, case["centres"], q, t)

    def score(x):
        return pmd(x[0, :n].detach().cpu().numpy(), gt[0, :n].cpu().numpy(), rest[0, :n].cpu().numpy())

    row = {"before": score(before), "after": score(after), "steps": int(info.steps[0]),
           "ms": info.ms_per_target, "fit": None if case["fit"] is None else score(case["fit"])}
    row["rel"] = (row["after"] - row["before"]) / row["before"]
    return row


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--n", type=int, default=8, help="number of anny test pairs")
    p.add_argument("--weights", default=None, help="SFPT weights (.safetensors); default: noisy-GT proxy")
    p.add_argument("--device", default="cpu")
    p.add_argument("--shared-dir", default=None)
    p.add_argument("--rot-noise", type=float, default=10.0, help="proxy: rotation noise, degrees")
    p.add_argument("--trans-noise", type=float, default=1.0, help="proxy: translation noise, %% of height")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--lr", type=float, default=3e-2)
    p.add_argument("--w-edge", type=float, default=None)
    p.add_argument("--w-prior", type=float, default=None)
    p.add_argument("--w-pseudo", type=float, default=None)
    p.add_argument("--no-source", action="store_true", help="no pseudo ground truth term")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    kw = {"steps": a.steps, "lr": a.lr}
    for name in ("w_edge", "w_prior", "w_pseudo"):
        if getattr(a, name) is not None:
            kw[name] = getattr(a, name)
    model = None
    if a.weights:
        from sfpt_warp.checkpoint import load_tensors

        model = SFPT().to(a.device).eval()
        model.load_state_dict(load_tensors(a.weights, a.device))
    pairs = anny_test_pairs(a.n, a.shared_dir, n_clips=4, seed=a.seed, progress=False)
    # warm-up (Warp module load / CUDA context) outside the timings
    warm = model_case(model, pairs[0], a.device) if model else proxy_case(pairs[0], a.rot_noise, a.trans_noise, 0, a.device)
    refine_transforms(warm["rest"], warm["weights"], warm["centres"], warm["quats"], warm["translations"],
                      warm["edges"], n_verts=warm.get("n_verts"), source=warm["source"], steps=3)  # fmt: skip
    rows = []
    print("| pair | PMD before | PMD after | change | steps | ms/target |" + (" GT fit |" if not model else ""))
    print("|---|---|---|---|---|---|" + ("---|" if not model else ""))
    for i, s in enumerate(pairs):
        case = model_case(model, s, a.device) if model else proxy_case(s, a.rot_noise, a.trans_noise, a.seed + i, a.device)
        if a.no_source:
            case["source"] = None
        r = run_case(case, a.device, kw)
        rows.append(r)
        fit = "" if r["fit"] is None else f" {r['fit']:.3f} |"
        print(f"| {s.meta['id']} | {r['before']:.3f} | {r['after']:.3f} | {100 * r['rel']:+.1f} % | {r['steps']} "
              f"| {r['ms']:.0f} |{fit}")  # fmt: skip
        sys.stdout.flush()
    b = np.mean([r["before"] for r in rows])
    af = np.mean([r["after"] for r in rows])
    ms = np.median([r["ms"] for r in rows])
    worse = sum(r["after"] > r["before"] for r in rows)
    print(f"\nmean PMD {b:.3f} -> {af:.3f} ({100 * (af - b) / b:+.1f} %), mean per-pair change "
          f"{100 * np.mean([r['rel'] for r in rows]):+.1f} %, worse on {worse}/{len(rows)}, median {ms:.0f} ms/target, "
          f"device {a.device} ({torch.cuda.get_device_name() if a.device.startswith('cuda') else 'cpu'}), "
          f"{'model ' + a.weights if model else f'proxy: GT + {a.rot_noise} deg / {a.trans_noise} % noise'}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
