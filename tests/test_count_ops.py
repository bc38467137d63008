"""benchmarks/count_ops.py: its op, launch and FLOP counting against hand counts."""

import collections
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from count_ops import _Count, _counting_warp_launches  # noqa: E402


def test_counts_matrix_product_flops_per_phase():
    counts, flops, launching, phase = collections.Counter(), collections.Counter(), collections.Counter(), ["a"]
    x, w, b = torch.randn(7, 5), torch.randn(3, 5), torch.randn(3)
    z = torch.randn(2, 4, 7)
    with _Count(counts, flops, phase, launching):
        torch.nn.functional.linear(x, w, b)  # addmm: 2·7·5·3
        phase[0] = "b"
        torch.einsum("bnk,bnc->bkc", z, z)  # bmm over n: 2·2·7·7·4
        (x * 2).relu()  # elementwise: counted as ops, no FLOPs
        phase[0] = "c"
        x.view(35).unsqueeze(0).permute(1, 0)  # views only: ops, no launches
    assert flops == {"a": 2 * 7 * 5 * 3, "b": 2 * 2 * 7 * 7 * 4}
    assert counts["a"] >= 1 and counts["b"] >= 3
    assert counts["c"] == 3 and launching["c"] == 0 and launching["b"] >= 3


def test_counts_warp_launches_per_phase():
    from sfpt_warp import ops

    counter, phase = collections.Counter(), ["centroids"]
    v, w = torch.randn(1, 30, 3), torch.softmax(torch.randn(1, 30, 4), -1)
    ops.part_centroids(v, w)  # load the kernels outside the count
    with _counting_warp_launches(counter, phase):
        ops.part_centroids(v, w)  # 2 launches (partial sums, finish)
        phase[0] = "torch"
        v.sum()
    assert counter == {"centroids": 2}
