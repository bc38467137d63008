"""Count the torch ops and the matrix-product FLOPs of one warm new-target transfer, per part.

    python benchmarks/count_ops.py [--device cpu|cuda] [--max-faces 5000]

On a GPU every op is at least one kernel launch (~5–10 µs of host time each), so the op counts bound
the launch-limited time of a transfer; on a CPU the matrix products dominate, so their FLOPs over
the machine's measured GEMM rate bound the arithmetic-limited time (docs/benchmarks.md). Counted
with a ``TorchDispatchMode`` (aten ops, views included; FLOPs of mm / addmm / bmm / baddbmm by
torch's own ``flop_counter`` formulas; "not views" = the ops that can launch a kernel; Warp launches
counted apart) around one ``PoseTransfer.transfer`` of the 5k-vertex
benchmark target (the bundled heavy body subdivided once) with empty caches, split by which module
was running. The GEMM rate is the median of 9 ``(17,500 × 256) · (256 × 256)`` ``F.linear`` calls,
the largest product of a transfer, on the same device and threads.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import functools
import statistics
import time
import warnings

import torch
import trimesh
import warp as wp
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import flop_registry

from sfpt_warp.demo import ASSETS_DIR
from sfpt_warp.transfer import PoseTransfer


class _Count(TorchDispatchMode):
    """Counts aten ops and matrix-product FLOPs per ``phase[0]``."""

    def __init__(self, counts: collections.Counter, flops: collections.Counter, phase: list,
                 launching: collections.Counter):
        super().__init__()
        self.counts, self.flops, self.phase, self.launching = counts, flops, phase, launching

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        self.counts[self.phase[0]] += 1
        if not func.is_view:  # views (view, permute, expand, select, ...) launch no kernel
            self.launching[self.phase[0]] += 1
        out = func(*args, **kwargs)
        if func._overloadpacket in _MATMULS:
            self.flops[self.phase[0]] += flop_registry[func._overloadpacket](*args, out_val=out, **kwargs)
        return out


_MATMULS = {torch.ops.aten.mm, torch.ops.aten.addmm, torch.ops.aten.bmm, torch.ops.aten.baddbmm}


def gemm_rate(device: str) -> float:
    """FLOP/s of the transfer's largest product shape, (17,500 × 256) · (256 × 256) + bias."""
    x = torch.randn(17500, 256, device=device)
    w, b = torch.randn(256, 256, device=device), torch.randn(256, device=device)
    times = []
    for _ in range(12):
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        torch.nn.functional.linear(x, w, b)
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return 2 * 17500 * 256 * 256 / statistics.median(times[3:])


def _label(obj, name: str, label: str, phase: list) -> None:
    """Make ``obj.name`` set ``phase[0] = label`` while it runs (nested calls restore the outer one)."""
    f = getattr(obj, name)

    @functools.wraps(f)
    def g(*a, **k):
        old, phase[0] = phase[0], label
        try:
            return f(*a, **k)
        finally:
            phase[0] = old

    setattr(obj, name, g)


@contextlib.contextmanager
def _counting_warp_launches(counter: collections.Counter, phase: list):
    """Count ``wp.launch`` / ``wp.launch_tiled`` calls per ``phase[0]`` (the Warp kernels' launches,
    which the dispatch mode does not see)."""
    saved = wp.launch, wp.launch_tiled

    def wrap(f):
        @functools.wraps(f)
        def g(*a, **k):
            counter[phase[0]] += 1
            return f(*a, **k)

        return g

    wp.launch, wp.launch_tiled = map(wrap, saved)
    try:
        yield
    finally:
        wp.launch, wp.launch_tiled = saved


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--max-faces", type=int, default=5000,
                    help="the network's face budget (PoseTransfer's max_faces; the target is decimated to it)")
    a = ap.parse_args(argv)
    warnings.filterwarnings("ignore", message=".*decimated to")
    s0 = trimesh.load(ASSETS_DIR / "source_rest.ply", process=False)
    s1 = trimesh.load(ASSETS_DIR / "source_arms_up.ply", process=False)
    tgt = trimesh.load(ASSETS_DIR / "target_heavy.ply", process=False).subdivide()
    pt = PoseTransfer.from_pretrained(device=a.device, max_faces=a.max_faces)
    counts, flops, launching = collections.Counter(), collections.Counter(), collections.Counter()
    phase = ["other (preparation glue, LBS, map back)"]
    m = pt.model
    _label(m.skinning, "forward", "skinning predictor", phase)
    _label(m.encoder, "forward", "mesh encoder", phase)
    _label(m.decoder, "forward", "transformation decoder", phase)
    _label(m, "source_transforms", "source transforms (Procrustes + joint fit)", phase)
    pt.transfer(s0, s1, tgt)  # warm-up: kernels loaded
    pt.clear_cache()
    warp_launches = collections.Counter()
    with _Count(counts, flops, phase, launching), _counting_warp_launches(warp_launches, phase):
        pt.transfer(s0, s1, tgt)
    total, total_flops = sum(counts.values()), sum(flops.values())
    rate = gemm_rate(a.device)
    print(f"## Torch ops and matrix-product FLOPs of one warm new-target transfer ({len(tgt.vertices)} vertices, "
          f"network mesh <= {a.max_faces} faces, {a.device}, {torch.get_num_threads()} threads)\n")
    total_launching = sum(launching.values())
    print("| part | aten ops | share | not views | share | Warp launches | GFLOP (matrix products) | share |\n"
          "|---|---:|---:|---:|---:|---:|---:|---:|")
    for k, v in counts.most_common():
        print(f"| {k} | {v} | {100 * v / total:.0f} % | {launching[k]} | {100 * launching[k] / total_launching:.0f} % "
              f"| {warp_launches[k]} | {flops[k] / 1e9:.2f} | {100 * flops[k] / max(total_flops, 1):.0f} % |")
    print(f"| **total** | **{total}** | | **{total_launching}** | | **{sum(warp_launches.values())}** "
          f"| **{total_flops / 1e9:.2f}** | |")
    print(f"\nGEMM rate here: {rate / 1e9:.0f} GFLOP/s, so the matrix products alone take at least "
          f"**{1e3 * total_flops / rate:.0f} ms** of a transfer on this device.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
