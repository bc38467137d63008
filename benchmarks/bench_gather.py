"""EdgeConv's message gather, advanced indexing vs ``index_select``, in one process (A/B).

    python benchmarks/bench_gather.py [--reps 8]

Times the network's rest halves (skinning + rest encoding of the bundled source and of the
5k-vertex benchmark target's ~2.5k-vertex network mesh: 4 of a transfer's 5 EdgeConv stacks)
with the gather written ``own[idx] + nbr[idx]`` (before session 6) and as shipped
(``index_select``), alternated, and checks that both give the same numbers bitwise.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time
import warnings

import torch
import torch.nn.functional as F
import trimesh

from sfpt_warp import model as M
from sfpt_warp.demo import ASSETS_DIR
from sfpt_warp.halves import rest_halves
from sfpt_warp.transfer import PoseTransfer


def _indexed_forward(self, x, mesh):
    """EdgeConv.forward in inference with the gather as advanced indexing (the old code)."""
    B, N, C = x.shape
    flat = x.reshape(B * N, C)
    first = self.mlp.linears[0]
    w_i, w_d = first.weight[:, :C], first.weight[:, C:]
    own, nbr = F.linear(flat, w_i - w_d, first.bias), F.linear(flat, w_d)
    msg = self.mlp.norms[0](F.relu(own[mesh.nbr_dst] + nbr[mesh.nbr_src]))
    return self._max_then_last_layer(msg, mesh, B, N)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reps", type=int, default=8)
    a = ap.parse_args(argv)
    warnings.filterwarnings("ignore", message=".*decimated to")
    pt = PoseTransfer.from_pretrained(device="cpu")
    src = pt.prepare(trimesh.load(ASSETS_DIR / "source_rest.ply", process=False), "source rest")
    tgt = pt.prepare(trimesh.load(ASSETS_DIR / "target_heavy.ply", process=False).subdivide())
    sb, tb = pt._batch(src), pt._batch(tgt)
    shipped = M.EdgeConv.forward
    variants = {"advanced indexing (before)": _indexed_forward, "index_select (shipped)": shipped}
    times, outs = {k: [] for k in variants}, {}
    try:
        with torch.no_grad():
            for _ in range(a.reps + 1):  # the first round warms up
                for name, fwd in variants.items():
                    M.EdgeConv.forward = fwd
                    t0 = time.perf_counter()
                    outs[name] = rest_halves(pt.model, sb, tb)
                    times[name].append(time.perf_counter() - t0)
    finally:
        M.EdgeConv.forward = shipped
    a_, b_ = outs.values()
    diff = max(float((getattr(a_, k) - getattr(b_, k)).abs().max()) for k in ("Ws", "Wt", "z_rest", "z_tgt"))
    med = {k: 1e3 * statistics.median(v[1:]) for k, v in times.items()}
    print(f"## EdgeConv gather A/B, rest halves, {platform.machine()} CPU ({torch.get_num_threads()} threads)\n")
    print("| gather | ms (median of %d) |\n|---|---:|" % a.reps)
    for k, v in med.items():
        print(f"| {k} | {v:.0f} |")
    before, after = med.values()
    print(f"\nratio {before / after:.2f}x; largest difference of the outputs {diff:.1e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
