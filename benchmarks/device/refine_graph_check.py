"""On a GPU: does the CUDA-graph refinement take the eager loop's steps? (docs/refine.md)

    python benchmarks/device/refine_graph_check.py

Runs tests/test_refine.py's padded pair eagerly and as a CUDA graph, twice each, for the three
settings of ``test_cuda_graph_matches_eager`` and the first of them with the default prior weight,
and prints the largest differences of the results,
the steps and the per-step loss history (graph vs eager, and each path against itself: run-to-run
noise of the CUDA reductions), so that a mismatch shows how large it is and where it starts.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))

from sfpt_warp.refine import refine_transforms  # noqa: E402
from test_refine import _padded_pair  # noqa: E402


def main() -> int:
    batch, counts, _, _ = _padded_pair("cuda")
    # the test's three settings, then the first with the default prior weight (same code path: a
    # mismatch there too is a bug, a match points at rounding amplified by the L1 prior's kink)
    for kw in (dict(steps=60, tol=0.0, w_prior=0.1), dict(steps=60, tol=1e-4, patience=5, w_prior=0.1),
               dict(steps=40, tol=0.0, optimise_weights=True), dict(steps=60, tol=0.0)):
        runs = {name: refine_transforms(*batch, **counts, **kw, graph=g)
                for name, g in (("eager", False), ("eager again", False), ("graph", True), ("graph again", True))}
        for a, b in (("graph", "eager"), ("eager again", "eager"), ("graph again", "graph")):
            (qa, ta, ia), (qb, tb, ib) = runs[a], runs[b]
            h = min(len(ia.history), len(ib.history))
            dh = np.abs(np.subtract(ia.history[:h], ib.history[:h]))
            first = int(np.argmax(dh > 1e-12)) if h and (dh > 1e-12).any() else None
            print(f"{kw} {a} vs {b}: |dq| {float((qa - qb).abs().max()):.2e} |dt| {float((ta - tb).abs().max()):.2e} "
                  f"steps {ia.steps.tolist()} vs {ib.steps.tolist()}, history {len(ia.history)} vs {len(ib.history)} "
                  f"steps, max |d| {dh.max() if h else 0.0:.2e}, first step differing {first}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
