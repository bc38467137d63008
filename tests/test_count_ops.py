"""benchmarks/count_ops.py: its op and FLOP counting against hand counts."""

import collections
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from count_ops import _Count  # noqa: E402


def test_counts_matrix_product_flops_per_phase():
    counts, flops, phase = collections.Counter(), collections.Counter(), ["a"]
    x, w, b = torch.randn(7, 5), torch.randn(3, 5), torch.randn(3)
    z = torch.randn(2, 4, 7)
    with _Count(counts, flops, phase):
        torch.nn.functional.linear(x, w, b)  # addmm: 2·7·5·3
        phase[0] = "b"
        torch.einsum("bnk,bnc->bkc", z, z)  # bmm over n: 2·2·7·7·4
        (x * 2).relu()  # elementwise: counted as ops, no FLOPs
    assert flops == {"a": 2 * 7 * 5 * 3, "b": 2 * 2 * 7 * 7 * 4}
    assert counts["a"] >= 1 and counts["b"] >= 3
