"""Count the torch ops one warm new-target transfer dispatches, per part of the network.

    python benchmarks/count_ops.py [--device cpu|cuda]

On a GPU every op is at least one kernel launch (~5–10 µs of host time each), so the counts bound
the launch-limited time of a transfer (docs/benchmarks.md). Counted with a ``TorchDispatchMode``
(aten ops, views included) around one ``PoseTransfer.transfer`` of the 5k-vertex benchmark target
(the bundled heavy body subdivided once) with empty caches, split by which module was running.
"""

from __future__ import annotations

import argparse
import collections
import functools
import warnings

import torch
import trimesh
from torch.utils._python_dispatch import TorchDispatchMode

from sfpt_warp.demo import ASSETS_DIR
from sfpt_warp.transfer import PoseTransfer


class _Count(TorchDispatchMode):
    def __init__(self, counts: collections.Counter, phase: list):
        super().__init__()
        self.counts, self.phase = counts, phase

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.counts[self.phase[0]] += 1
        return func(*args, **(kwargs or {}))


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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    a = ap.parse_args(argv)
    warnings.filterwarnings("ignore", message=".*decimated to")
    s0 = trimesh.load(ASSETS_DIR / "source_rest.ply", process=False)
    s1 = trimesh.load(ASSETS_DIR / "source_arms_up.ply", process=False)
    tgt = trimesh.load(ASSETS_DIR / "target_heavy.ply", process=False).subdivide()
    pt = PoseTransfer.from_pretrained(device=a.device)
    counts, phase = collections.Counter(), ["other (preparation glue, LBS, map back)"]
    m = pt.model
    _label(m.skinning, "forward", "skinning predictor", phase)
    _label(m.encoder, "forward", "mesh encoder", phase)
    _label(m.decoder, "forward", "transformation decoder", phase)
    _label(m, "source_transforms", "source transforms (Procrustes + joint fit)", phase)
    pt.transfer(s0, s1, tgt)  # warm-up: kernels loaded
    pt.clear_cache()
    with _Count(counts, phase):
        pt.transfer(s0, s1, tgt)
    total = sum(counts.values())
    print(f"## Torch ops of one warm new-target transfer ({len(tgt.vertices)} vertices, {a.device})\n")
    print("| part | aten ops | share |\n|---|---:|---:|")
    for k, v in counts.most_common():
        print(f"| {k} | {v} | {100 * v / total:.0f} % |")
    print(f"| **total** | **{total}** | |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
