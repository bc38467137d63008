"""Time the training step alone (network forward + losses + backward + AdamW) at several batch sizes.

    python benchmarks/bench_train_step.py --config configs/train_gpu.json --batch-sizes 16,32,64

Batches come from the config's training sources (drawn and collated first, on the CPU, timed
separately as "data s/batch per process"), then each batch size runs ``--warmup`` untimed and
``--steps`` timed steps over those pre-built batches, synchronised on CUDA. Prints a Markdown table
(ms per step, samples/s, peak GPU memory, mean vertices) and writes it to ``--out``. Use it to pick
the batch size and precision of a GPU run; it changes no weights on disk.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time
from pathlib import Path

import torch

from sfpt_warp.losses import LossConfig, total_loss
from sfpt_warp.model import SFPT
from sfpt_warp.train import TrainConfig, build_sources, fps_samples, sample_batch
from sfpt_warp.batch import collate_pairs


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def make_batches(cfg: TrainConfig, sources: dict, B: int, n: int, device: torch.device):
    """n collated batches of B samples (steps 0..n-1 of the config's stream) and the seconds each took."""
    out, secs = [], []
    for step in range(n):
        t0 = time.perf_counter()
        b = collate_pairs(sample_batch(sources, cfg.mix, range(B), cfg.seed, step), "cpu", fps_samples=fps_samples(cfg))
        secs.append(time.perf_counter() - t0)
        out.append(b.to(device))
    return out, secs


def time_steps(cfg: TrainConfig, batches: list, device: torch.device, precision: str, warmup: int, steps: int):
    """Median ms per training step over ``steps`` (after ``warmup``), and peak GPU MiB."""
    torch.manual_seed(0)
    model = SFPT().to(device).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    loss_cfg = LossConfig(**cfg.loss)
    amp = device.type == "cuda" and precision == "bf16"
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    times = []
    for i in range(warmup + steps):
        batch = batches[i % len(batches)]
        _sync(device)
        t0 = time.perf_counter()
        with torch.autocast(device_type="cuda", dtype=torch.bfloat16, enabled=amp):
            out = model(batch, cycle=not bool(batch.paired.all()))
        loss, _ = total_loss(out, batch, loss_cfg)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        _sync(device)
        if i >= warmup:
            times.append((time.perf_counter() - t0) * 1e3)
    peak = torch.cuda.max_memory_allocated(device) / 2**20 if device.type == "cuda" else float("nan")
    return statistics.median(times), peak


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", required=True)
    ap.add_argument("--batch-sizes", default="16,32,64")
    ap.add_argument("--precisions", default="fp32", help="comma list of fp32, bf16")
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--n-batches", type=int, default=3, help="distinct batches per size (cycled)")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    cfg = TrainConfig.from_json(a.config)
    device = torch.device(a.device)
    if device.type == "cuda" and cfg.tf32:
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
    sources = build_sources(cfg.sources, "train", cfg.seed, torch.device("cpu"))
    card = torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or "CPU"
    lines = [f"Training step on {card} (torch {torch.__version__}), config {Path(a.config).name}, "
             f"TF32 {'on' if cfg.tf32 else 'off'}; medians of {a.steps} steps after {a.warmup}.", "",
             "| batch | precision | mean verts (src / tgt) | ms / step | samples / s | peak GPU MiB | data s / batch (1 process) |",
             "|---:|---|---|---:|---:|---:|---:|"]
    print("\n".join(lines), flush=True)
    for B in [int(x) for x in a.batch_sizes.split(",")]:
        batches, secs = make_batches(cfg, sources, B, a.n_batches, device)
        nv_s = statistics.mean(float(b.src_rest.n_verts.float().mean()) for b in batches)
        nv_t = statistics.mean(float(b.tgt_rest.n_verts.float().mean()) for b in batches)
        for prec in a.precisions.split(","):
            try:
                ms, peak = time_steps(cfg, batches, device, prec, a.warmup, a.steps)
                row = (f"| {B} | {prec} | {nv_s:.0f} / {nv_t:.0f} | {ms:.0f} | {B / ms * 1e3:.0f} | {peak:.0f} | "
                       f"{statistics.median(secs):.2f} |")
            except torch.OutOfMemoryError:
                row = f"| {B} | {prec} | {nv_s:.0f} / {nv_t:.0f} | out of memory | | | |"
            if device.type == "cuda":
                torch.cuda.empty_cache()
            lines.append(row)
            print(row, flush=True)
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
