"""On a GPU: does the CUDA-graph refinement take the eager loop's steps? (docs/refine.md)

    python benchmarks/device/refine_graph_check.py

Runs tests/test_refine.py's padded pair eagerly and as a CUDA graph, twice each, and eagerly from
a start nudged by 1e-15, for the three settings of ``test_cuda_graph_matches_eager``, and prints
the largest differences of the results, the steps and the per-step loss history (graph vs eager,
each path against itself: run-to-run noise of the CUDA reductions, and the nudge: how far a
rounding-sized change alone carries), so that a mismatch shows how large it is and where it starts.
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
    # "eager, start + 1e-15": the translations' start nudged by 1e-15, the size of a rounding
    # difference: on the CPU that alone moves the result by ~4e-3 from step 3 on (docs/refine.md)
    nudged = list(batch)
    nudged[4] = batch[4] + 1e-15
    for kw in (dict(steps=60, tol=0.0, w_prior=0.1), dict(steps=60, tol=1e-4, patience=5, w_prior=0.1),
               dict(steps=40, tol=0.0, optimise_weights=True)):
        runs = {name: refine_transforms(*args, **counts, **kw, graph=g)
                for name, args, g in (("eager", batch, False), ("eager again", batch, False), ("graph", batch, True),
                                      ("graph again", batch, True), ("eager, start + 1e-15", nudged, False))}
        for a, b in (("graph", "eager"), ("eager again", "eager"), ("graph again", "graph"),
                     ("eager, start + 1e-15", "eager")):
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
