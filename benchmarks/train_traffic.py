"""Memory traffic and matrix-product FLOPs of one training step, and the floors they put on a card.

    python benchmarks/train_traffic.py [--config configs/throughput_2k5.json] [--batch 8]
        [--bandwidth-tbs 3.35] [--tflops 495]

Builds one batch of the config's training stream (on the CPU; needs the data, docs/data.md), runs
one training step (forward + losses, backward, gradient clipping + AdamW) under a
``TorchDispatchMode`` and adds up, per phase and per op, the bytes every aten op writes
(its outputs) and reads (its tensor inputs; a broadcast axis counted once; views and bare
allocations move nothing), and the FLOPs of mm / addmm /
bmm / baddbmm (torch's ``flop_counter`` formulas); Warp launches count as their array inputs read
and outputs written once ("warp:<kernel>"). The forward is split by module (encoder stacks,
skinning predictor, decoder, losses, the rest); the backward by op. Both scale linearly with the
batch, so the totals are also printed per sample.

What it is for: the throughput target of issue 4 (≥ 150 samples/s at ~2.5k vertices on an H100).
A card needs at least (bytes read + written) / bandwidth and FLOPs / matrix rate per step; the two
floors, per sample, against the measured step say whether the step is bound by memory traffic,
by arithmetic or by neither (then launches or waiting for data). The defaults are an H100 SXM's
HBM3 bandwidth (3.35 TB/s) and its dense TF32 tensor rate (495 TFLOP/s; bf16: 989); real kernels
reach 60–90 % of the first and far less of the second at these shapes, so the floors are optimistic.
The step counted is the card's: EdgeConv's fused ReLU + BatchNorm (CUDA only in training,
``MaskedBatchNorm.fused_devices``) is switched on here too. On the CPU the optimiser runs per
tensor (on CUDA torch uses its multi-tensor path): its op count here is not the card's, its bytes are.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import sys
from pathlib import Path

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import flop_registry

sys.path.insert(0, str(Path(__file__).resolve().parent))
from count_ops import _MATMULS, _label  # noqa: E402  (the same phase labelling as the transfer's counts)

from sfpt_warp.batch import collate_pairs  # noqa: E402
from sfpt_warp.losses import LossConfig, total_loss  # noqa: E402
from sfpt_warp.model import SFPT, MaskedBatchNorm, set_ops_backend  # noqa: E402
from sfpt_warp.train import TrainConfig, build_sources, fps_samples, sample_batch  # noqa: E402


def _nbytes(x) -> int:
    """Bytes a tensor's elements occupy: broadcast (stride-0) axes count once, so an ``expand``-ed
    index is counted as the small tensor it is."""
    if not isinstance(x, torch.Tensor):
        return 0
    n = 1
    for size, stride in zip(x.shape, x.stride()):
        n *= size if stride != 0 else 1
    return n * x.element_size()


class _Traffic(TorchDispatchMode):
    """Adds up written and read bytes and matmul FLOPs per ``(phase[0], op)``."""

    def __init__(self, phase: list):
        super().__init__()
        self.phase = phase
        self.written, self.read, self.flops, self.ops = (collections.Counter() for _ in range(4))
        self.big = collections.Counter()  # bytes written in outputs of >= 64 MiB, per phase

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        if func.is_view or func._overloadpacket in _ALLOCATIONS:  # no data moved
            return out
        key = (self.phase[0], str(func._overloadpacket).replace("aten.", ""))
        outs = out if isinstance(out, (tuple, list)) else (out,)
        w = sum(_nbytes(o) for o in outs)
        flat_in = [a for a in list(args) + list(kwargs.values())]
        flat_in += [b for a in flat_in if isinstance(a, (tuple, list)) for b in a]
        r = sum(_nbytes(a) for a in flat_in)
        self.written[key] += w
        self.read[key] += r
        self.ops[key] += 1
        self.big[self.phase[0]] += sum(_nbytes(o) for o in outs if _nbytes(o) >= 64 * 2**20)
        if func._overloadpacket in _MATMULS:
            self.flops[key] += flop_registry[func._overloadpacket](*args, out_val=out, **kwargs)
        return out


@contextlib.contextmanager
def _counting_warp_traffic(traffic: _Traffic):
    """Add each Warp launch of the ``sfpt_kernels`` modules to ``traffic`` as op "warp:<kernel>"
    while the context is open: its array inputs read once and its array outputs written once (the
    dispatch mode does not see them; an array passed twice counts once)."""
    import importlib
    import pkgutil

    import warp as wp

    import sfpt_kernels
    from sfpt_kernels._common import ArrayView

    def size(a) -> int:
        if not isinstance(a, (wp.array, ArrayView)):
            return 0
        n = 1
        for s in a.shape:
            n *= s
        return n * wp.types.type_size_in_bytes(a.dtype)

    def distinct(arrays):  # an array passed twice (the same memory) is read once
        seen = {}
        for a in arrays:
            if isinstance(a, (wp.array, ArrayView)):
                ptr = a.ptr if isinstance(a, wp.array) else a.descriptor.data
                seen[(ptr, tuple(a.shape))] = a
        return seen.values()

    def counted(launch):
        def f(kernel, dim, inputs, outputs, *args, **kwargs):
            key = (traffic.phase[0], f"warp:{kernel.key}")
            traffic.ops[key] += 1
            traffic.read[key] += sum(map(size, distinct(inputs)))
            traffic.written[key] += sum(map(size, distinct(outputs)))
            return launch(kernel, dim, inputs, outputs, *args, **kwargs)
        return f

    saved = {}
    for info in pkgutil.iter_modules(sfpt_kernels.__path__):
        mod = importlib.import_module(f"sfpt_kernels.{info.name}")
        if not info.name.startswith("_") and hasattr(mod, "launch"):
            saved[mod] = mod.launch
            mod.launch = counted(mod.launch)
    try:
        yield
    finally:
        for mod, launch in saved.items():
            mod.launch = launch


_ALLOCATIONS = {torch.ops.aten.empty, torch.ops.aten.empty_like, torch.ops.aten.new_empty,
                torch.ops.aten.empty_strided, torch.ops.aten.new_empty_strided}


def _sum(counter: collections.Counter, phase: str | None = None) -> float:
    return float(sum(v for (p, _), v in counter.items() if phase is None or p == phase))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="configs/throughput_2k5.json")
    ap.add_argument("--batch", type=int, default=8, help="samples in the batch (the totals are linear in it)")
    ap.add_argument("--step", type=int, default=0, help="which step of the config's stream to draw")
    ap.add_argument("--bandwidth-tbs", type=float, default=3.35, help="the card's memory bandwidth, TB/s")
    ap.add_argument("--tflops", type=float, default=495.0, help="the card's dense matrix rate, TFLOP/s")
    ap.add_argument("--top", type=int, default=12, help="rows of the per-op tables")
    ap.add_argument("--ops-backend", default="auto", choices=["auto", "ops", "reference"],
                    help="where the network's geometric ops and EdgeConv's max come from (sfpt_warp.model."
                         "set_ops_backend): the Warp ops, or torch (reference) to compare")
    a = ap.parse_args(argv)
    set_ops_backend(a.ops_backend)
    MaskedBatchNorm.fused_devices = ("cpu", "cuda")  # count the card's path (the fused ReLU + BatchNorm)
    cfg = TrainConfig.from_json(a.config)
    sources = build_sources(cfg.sources, "train", cfg.seed, torch.device("cpu"))
    batch = collate_pairs(sample_batch(sources, cfg.mix, range(a.batch), cfg.seed, a.step), "cpu",
                          fps_samples=fps_samples(cfg))
    torch.manual_seed(0)
    model = SFPT().train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    loss_cfg = LossConfig(**cfg.loss)
    phase = ["forward: other (poses, LBS, centroids)"]
    _label(model.skinning, "forward", "forward: skinning predictor", phase)
    _label(model.encoder, "forward", "forward: mesh encoder", phase)
    _label(model.decoder, "forward", "forward: transformation decoder", phase)
    cycle = not bool(batch.paired.all())
    traffic = _Traffic(phase)
    with _counting_warp_traffic(traffic), traffic:
        out = model(batch, cycle=cycle)
        phase[0] = "losses"
        loss, _ = total_loss(out, batch, loss_cfg)
        phase[0] = "backward"
        opt.zero_grad(set_to_none=True)
        loss.backward()
        phase[0] = "clip + AdamW"
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
    B = a.batch
    nv = batch.tgt_rest.n_verts.float().mean().item(), batch.src_rest.n_verts.float().mean().item()
    print(f"## Memory traffic and matrix FLOPs of one training step ({Path(a.config).name}, batch {B}: "
          f"{int(batch.paired.sum())} paired, mean target / source vertices {nv[0]:.0f} / {nv[1]:.0f}, "
          f"cycle pass {'on' if cycle else 'off'}, ops backend {a.ops_backend})\n")
    print("| phase | ops (not views) | GB written | GB read | of the written: in tensors ≥ 64 MiB | GFLOP (matrix) |\n"
          "|---|---:|---:|---:|---:|---:|")
    phases = list(dict.fromkeys(p for p, _ in traffic.written))
    for p in phases:
        print(f"| {p} | {int(_sum(traffic.ops, p))} | {_sum(traffic.written, p) / 1e9:.2f} | "
              f"{_sum(traffic.read, p) / 1e9:.2f} | {traffic.big[p] / 1e9:.2f} | {_sum(traffic.flops, p) / 1e9:.1f} |")
    w, r, f = _sum(traffic.written), _sum(traffic.read), _sum(traffic.flops)
    print(f"| **total** | **{int(_sum(traffic.ops))}** | **{w / 1e9:.2f}** | **{r / 1e9:.2f}** | "
          f"{sum(traffic.big.values()) / 1e9:.2f} | **{f / 1e9:.1f}** |\n")
    per = (w + r) / B
    t_mem = per / (a.bandwidth_tbs * 1e12)
    t_mat = f / B / (a.tflops * 1e12)
    print(f"Per sample: {per / 1e9:.3f} GB moved, {f / B / 1e9:.1f} GFLOP. On a card of {a.bandwidth_tbs} TB/s and "
          f"{a.tflops:.0f} TFLOP/s: memory floor {t_mem * 1e3:.2f} ms a sample (**≤ {1 / t_mem:.0f} samples/s**), "
          f"matrix floor {t_mat * 1e3:.3f} ms a sample (≤ {1 / t_mat:.0f} samples/s).\n")
    for title, counter in (("forward + losses", lambda p: p != "backward" and p != "clip + AdamW"),
                           ("backward", lambda p: p == "backward")):
        rows = collections.Counter()
        for (p, op), v in traffic.written.items():
            if counter(p):
                rows[op] += v + traffic.read[(p, op)]
        print(f"| {title}: op | GB moved (read + written) | share of the step |\n|---|---:|---:|")
        for op, v in rows.most_common(a.top):
            print(f"| {op} | {v / 1e9:.2f} | {100 * v / (w + r):.0f} % |")
        print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
