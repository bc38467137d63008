"""On a GPU: where the CUDA-graph refinement departs from the eager loop (docs/refine.md).

    python benchmarks/device/refine_graph_check.py

Runs tests/test_refine.py's padded pair three ways: eager (Adam capturable=False, the default),
eager with a capturable Adam (what the graph path uses), and the graph; prints the largest
differences of the results, the steps and the per-step loss history, so that a mismatch can be
put on Adam's capturable arithmetic or on the capture itself.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))

import sfpt_warp.refine as refine  # noqa: E402
from test_refine import _padded_pair  # noqa: E402


def run(batch, counts, kw, graph: bool, capturable: bool | None = None):
    orig = torch.optim.Adam
    if capturable is not None:
        refine.torch.optim.Adam = lambda params, **o: orig(params, **{**o, "capturable": capturable})
    try:
        q, t, info = refine.refine_transforms(*batch, **counts, **kw, graph=graph)
    finally:
        refine.torch.optim.Adam = orig
    return q, t, info


def main() -> int:
    batch, counts, _, _ = _padded_pair("cuda")
    for kw in (dict(steps=60, tol=0.0, w_prior=0.1), dict(steps=60, tol=1e-4, patience=5, w_prior=0.1),
               dict(steps=40, tol=0.0, optimise_weights=True)):
        qe, te, ie = run(batch, counts, kw, graph=False)
        for name, (q, t, info) in (("eager + capturable Adam", run(batch, counts, kw, False, True)),
                                   ("graph", run(batch, counts, kw, True))):
            h = min(len(info.history), len(ie.history))
            dh = np.max(np.abs(np.subtract(info.history[:h], ie.history[:h]))) if h else 0.0
            print(f"{kw}: {name}: |dq| {float((q - qe).abs().max()):.2e} |dt| {float((t - te).abs().max()):.2e} "
                  f"steps {info.steps.tolist()} vs {ie.steps.tolist()} history len {len(info.history)} vs "
                  f"{len(ie.history)}, max |d| {dh:.2e}, first {info.history[:3]} vs {ie.history[:3]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
