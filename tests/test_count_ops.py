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


def test_train_traffic_counts_bytes_against_hand_counts():
    """benchmarks/train_traffic.py: bytes written and read per op (views and bare allocations
    move nothing, a broadcast index counts once), matmul FLOPs, and a Warp launch's arrays."""
    from train_traffic import _Traffic, _counting_warp_traffic

    from sfpt_warp import ops
    from sfpt_warp.batch import group_by_row

    phase = ["a"]
    traffic = _Traffic(phase)
    x, w, b = torch.randn(7, 5), torch.randn(3, 5), torch.randn(3)
    idx = torch.zeros(7, 1, dtype=torch.int64).expand(7, 3)
    msg = torch.randn(6, 4)
    grp = group_by_row(torch.tensor([0, 1, 0, 2, 1, 0]), 3)
    ops.segment_max(msg, grp.order, grp.offsets)  # the kernels loaded outside the count
    ops.relu_batchnorm(msg, torch.ones(4), torch.zeros(4))
    with _counting_warp_traffic(traffic), traffic:
        y = torch.nn.functional.linear(x, w, b)  # addmm: writes 7·3 floats, reads 7·5 + 3·5 + 3
        phase[0] = "b"
        torch.empty(100, 100)  # an allocation: nothing moved
        y.view(21)  # a view: nothing moved
        torch.zeros(1, 3).scatter_reduce(0, idx, y, reduce="amax")  # the expanded index: 7 int64
        phase[0] = "warp"
        ops.segment_max(msg, grp.order, grp.offsets)
        phase[0] = "bn"
        ops.relu_batchnorm(msg, torch.ones(4), torch.zeros(4))  # its moments kernel gets x twice
    f4 = 4
    assert traffic.written[("a", "addmm")] == 21 * f4
    assert traffic.read[("a", "addmm")] == (35 + 15 + 3) * f4
    assert traffic.flops[("a", "addmm")] == 2 * 7 * 5 * 3
    assert not any(op in ("empty", "view") for _, op in traffic.ops)
    assert traffic.read[("b", "scatter_reduce")] == 3 * f4 + 7 * 8 + 21 * f4
    # segment_max: reads msg (6 × 4), order (6), offsets (4); writes out and arg (3 × 4 each)
    key = ("warp", "warp:segment_max_kernel")
    assert traffic.ops[key] == 1
    assert traffic.read[key] == (24 + 6 + 4) * f4 and traffic.written[key] == (12 + 12) * f4
    key = ("bn", "warp:moments_kernel")  # x passed as both of its inputs: read once
    assert traffic.read[key] == 24 * f4 and traffic.written[key] == 2 * 4 * 8
    import sfpt_kernels.segment_max as K
    assert K.launch.__module__ == "sfpt_kernels._common"  # restored after the context
