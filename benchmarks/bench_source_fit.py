"""Time the joint LBS fit of the source's part transforms: the Warp version against the torch reference.

    python benchmarks/bench_source_fit.py [--device cpu|cuda] [--reps 9]

``sfpt_warp.source_fit.fit_lbs_transforms`` (Warp kernels, ~12 launches a step) and
``sfpt_warp.reference.source_fit.fit_lbs_transforms`` (plain torch, ~100 ops a step), side by side
in one run on the same inputs: one source of a transfer (B = 1, N = 2,500 network vertices,
K = 40) and a chunk of 8 frames of a sequence, 10 Gauss-Newton steps without early stop (the
early stop's host read left out), the prior on. Medians of ``--reps`` timings (synchronised on
CUDA) and the launches of one fit: torch ops that are not views, plus Warp launches. The two
results are compared (largest rotation entry difference).
"""

from __future__ import annotations

import argparse
import collections
import platform

import torch
import warp as wp
from torch.utils._python_dispatch import TorchDispatchMode

from _timing import median_ms  # benchmarks/_timing.py, beside this script
from sfpt_warp import ops
from sfpt_warp.reference import lbs
from sfpt_warp.reference import source_fit as torch_fit
from sfpt_warp.source_fit import fit_lbs_transforms

K = 40


class _Launches(TorchDispatchMode):
    """Counts torch ops that are not views (each can launch a kernel) and Warp launches."""

    def __init__(self):
        super().__init__()
        self.count = collections.Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if not func.is_view:
            self.count["torch"] += 1
        return func(*args, **(kwargs or {}))

    def __enter__(self):
        self._saved = wp.launch

        def counting(*a, **k):
            self.count["warp"] += 1
            return self._saved(*a, **k)

        wp.launch = counting
        return super().__enter__()

    def __exit__(self, *exc):
        wp.launch = self._saved
        return super().__exit__(*exc)


def make_case(B: int, N: int, device: str, seed: int = 0):
    """A posed mesh made by LBS from random part motions plus noise (not exactly representable)."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(B, N, 3, generator=g) * 0.3
    W = torch.softmax(torch.randn(B, N, K, generator=g) * 3.0, -1)
    C = ops.part_centroids(x, W)
    q = torch.randn(B, K, 4, generator=g) * torch.tensor([0.3, 0.3, 0.3, 1.0])
    R_true = ops.quat_to_matrix(torch.nn.functional.normalize(q, dim=-1))
    p = lbs(x, W, C, R_true, 0.05 * torch.randn(B, K, 3, generator=g)) + 0.01 * torch.randn(B, N, 3, generator=g)
    R0, t0 = ops.weighted_procrustes(x, p, W)
    return [v.to(device) for v in (x, p, W, C, R0, t0)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--reps", type=int, default=9)
    a = ap.parse_args(argv)
    name = torch.cuda.get_device_name() if a.device.startswith("cuda") else f"{platform.machine()} CPU"
    print(f"## Joint LBS fit, 10 steps, K = {K}, on {name} ({torch.get_num_threads()} torch threads)\n")
    print("| case | torch reference ms | Warp ms | ratio | launches torch ref. | launches Warp | max |ΔR| |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for label, B, N in (("one source (B 1, N 2,500)", 1, 2500), ("8 frames (B 8, N 2,500)", 8, 2500)):
        x, p, W, C, R0, t0 = make_case(B, N, a.device)
        kw = {"iters": 10, "mu": 0.1, "tol": 0.0}
        rows = {}
        for impl, fit in (("ref", torch_fit.fit_lbs_transforms), ("warp", fit_lbs_transforms)):
            fit(x, p, W, C, R0, t0, **kw)  # warm-up (kernel load)
            with _Launches() as counter:
                R, *_ = fit(x, p, W, C, R0, t0, **kw)
            ms = median_ms(lambda fit=fit: fit(x, p, W, C, R0, t0, **kw), a.device, a.reps)
            rows[impl] = (ms, counter.count["torch"] + counter.count["warp"], R)
        diff = (rows["ref"][2] - rows["warp"][2]).abs().max().item()
        print(f"| {label} | {rows['ref'][0]:.2f} | {rows['warp'][0]:.2f} | {rows['ref'][0] / rows['warp'][0]:.2f}× "
              f"| {rows['ref'][1]} | {rows['warp'][1]} | {diff:.1e} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
