"""The training loop: config, data mixing, AdamW, checkpoints + resume, logging, plots, DDP.

``sfpt train --config FILE`` runs :func:`train_from_config`. A run folder holds

- ``last.safetensors`` + ``last.json``: model and optimiser tensors, and the JSON state (step,
  samples seen, config, best validation score; inside the tensors file's metadata as well, so that
  one atomic write holds a whole checkpoint), written every ``ckpt_every`` steps, so a run killed
  at any moment resumes losing at most one checkpoint interval (metrics rows logged after that
  checkpoint are dropped on resume);
- ``best.safetensors``: the model weights with the best validation PMD so far;
- ``metrics.jsonl``: one JSON line per logged step and per validation;
- ``curves.png``: losses and validation PMD.

The data stream is a pure function of (seed, step, position in the global batch), so a resumed run sees the same samples
as an uninterrupted one. Multi-GPU: launch with ``torchrun --nproc_per_node G -m sfpt_warp.train
--config FILE``; the global batch is split over the ranks (NCCL on CUDA, gloo on CPU).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from tqdm.auto import tqdm

from . import NUM_PARTS
from .batch import collate_pairs
from .atomic import write_atomic
from .checkpoint import (load_fitting, load_metadata, load_optimizer, load_tensors, network_tensors,
                         optimizer_tensors, save_json, save_tensors)
from .errors import InputError
from .losses import LossConfig, total_loss
from .model import SFPT, MaskedBatchNorm, with_optional_state


@dataclass
class TrainConfig:
    """Everything a run needs; JSON-serialisable. ``sources`` maps a name to a source spec
    (``{"kind": ..., **kwargs}``, see ``sfpt_warp.data.sources``) and ``mix`` to its share."""

    out_dir: str = "runs/sfpt"
    seed: int = 0
    steps: int = 1000
    batch_size: int = 8  # global batch (split over ranks)
    lr: float = 1e-4
    lr_schedule: str = "constant"  # constant | cosine (decay to lr_min over `steps`, after warmup)
    lr_min: float = 0.0
    warmup_steps: int = 0
    weight_decay: float = 1e-2
    grad_clip: float = 1.0
    sources: dict = field(default_factory=lambda: {"toy": {"kind": "toy"}})
    mix: dict = field(default_factory=lambda: {"toy": 1.0})
    val_sources: dict = field(default_factory=dict)  # name -> spec; scored by PMD of paired samples
    val_samples: int = 32
    loss: dict = field(default_factory=dict)  # LossConfig overrides
    ckpt_every: int = 200
    val_every: int = 500
    log_every: int = 10
    device: str = "auto"  # auto | cpu | cuda
    precision: str = "fp32"  # fp32 | bf16 (autocast on CUDA for the network; geometry stays fp32)
    tf32: bool = True
    max_minutes: float | None = None
    num_workers: int = 0  # > 0: build batches in that many background processes (CPU sources)
    init_weights: str | None = None  # fresh runs start from these weights (.safetensors; "bundled" = shipped)
    freeze: list = field(default_factory=list)  # SFPT parts kept fixed, in eval mode: "skinning", "encoder", "decoder"
    norm_eval: list = field(default_factory=list)  # parts that train with their BatchNorms on running statistics
    decoder_anchor: bool = False  # TransformationDecoder.anchor: no motion decodes to the identity
    decoder_correction: list | None = None  # [α_rot, α_trans]: TransformationDecoder.correction (None: the weights')
    source_fit: list | None = None  # [steps, μ]: SFPT.source_fit_setting, the joint LBS fit of T^s (None: the weights')

    def __post_init__(self):
        c = self.decoder_correction
        if c is not None and (not isinstance(c, (list, tuple)) or len(c) != 2
                              or not all(isinstance(v, (int, float)) and 0 <= v <= 1 for v in c)):
            raise InputError(f"decoder_correction must be [alpha_rot, alpha_trans] with values in [0, 1], got {c!r}")
        f = self.source_fit
        if f is not None and (not isinstance(f, (list, tuple)) or len(f) != 2 or not isinstance(f[0], int)
                              or isinstance(f[0], bool) or f[0] < 0
                              or not isinstance(f[1], (int, float)) or not f[1] >= 0):
            raise InputError(f"source_fit must be [steps (integer >= 0), mu (>= 0)], got {f!r}")

    @classmethod
    def from_json(cls, path: str | os.PathLike) -> "TrainConfig":
        p = Path(path)
        if not p.is_file():
            raise InputError("config file not found", path=p)
        try:
            raw = json.loads(p.read_text())
        except json.JSONDecodeError as e:
            raise InputError(f"not valid JSON ({e})", path=p) from None
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(raw) - known)
        if unknown:
            raise InputError(f"unknown config keys {unknown}; known: {sorted(known)}", path=p)
        return cls(**raw)


def lr_at(cfg: TrainConfig, step: int) -> float:
    """Learning rate of ``step`` (0-based): linear warmup over ``warmup_steps``, then constant or a
    cosine decay from ``lr`` to ``lr_min`` at ``steps``. A function of the step alone, so resuming
    continues the schedule exactly."""
    if cfg.warmup_steps and step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    if cfg.lr_schedule == "constant":
        return cfg.lr
    if cfg.lr_schedule == "cosine":
        span = max(cfg.steps - cfg.warmup_steps, 1)
        x = min(max(step - cfg.warmup_steps, 0) / span, 1.0)
        return cfg.lr_min + 0.5 * (cfg.lr - cfg.lr_min) * (1 + math.cos(math.pi * x))
    raise InputError(f"unknown lr_schedule {cfg.lr_schedule!r} (constant, cosine)")


# ----------------------------------------------------------------------------- distributed


def _dist_info() -> tuple[int, int, int]:
    """(rank, world size, local rank) from torchrun's environment (1 process: 0, 1, 0)."""
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1)), int(os.environ.get("LOCAL_RANK", 0))


def _resolve_device(name: str, local_rank: int) -> torch.device:
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        if not torch.cuda.is_available():
            raise InputError("device 'cuda' requested but no CUDA device is available")
        torch.cuda.set_device(local_rank)
        return torch.device("cuda", local_rank)
    return torch.device(name)


# ----------------------------------------------------------------------------- data


def sample_batch(sources: dict, mix: dict, indices, seed: int, step: int) -> list:
    """The samples of global batch positions ``indices`` at ``step``.

    Sample ``i`` of step ``step`` is a pure function of (seed, step, i): its source is drawn from
    ``mix`` and its content from that source with the generator ``default_rng([seed, step, i])``.
    So a resumed run reproduces the data stream exactly, and under data parallelism rank r, given
    positions ``[r·b, (r+1)·b)``, gets exactly its slice of the batch one process would draw.
    Samples of the same source are generated together (``source.sample_each(rngs)`` when the source
    has it, else one ``sample(1, rng)`` each).
    """
    names = [k for k in mix if mix[k] > 0]
    p = np.array([mix[k] for k in names], dtype=np.float64)
    p /= p.sum()
    rngs = [np.random.default_rng([seed, step, int(i)]) for i in indices]
    picks = [names[int(r.choice(len(names), p=p))] for r in rngs]
    out: list = [None] * len(rngs)
    for name in names:
        pos = [j for j, k in enumerate(picks) if k == name]
        if not pos:
            continue
        src = sources[name]
        if hasattr(src, "sample_each"):
            got = src.sample_each([rngs[j] for j in pos])
        else:
            got = [src.sample(1, rngs[j])[0] for j in pos]
        for j, smp in zip(pos, got):
            out[j] = smp
    return out


def build_sources(specs: dict, split: str, seed: int, device: torch.device) -> dict:
    from .data.sources import make_source

    return {name: make_source(dict(spec), split=split, seed=seed, device=str(device)) for name, spec in specs.items()}


def build_val_sets(specs: dict, seed: int, n: int, device: torch.device) -> dict:
    """The trainer's validation samples: ``n`` fixed samples (rng seeded with ``[seed, 999]``) per
    val source spec of the val split."""
    sets = {}
    for name, spec in specs.items():
        src = build_sources({name: spec}, "val", seed, device)[name]
        sets[name] = src.sample(n, np.random.default_rng([seed, 999]))
    return sets


# ----------------------------------------------------------------------------- checkpoints


def save_checkpoint(run: Path, model: torch.nn.Module, opt: torch.optim.Optimizer, state: dict) -> None:
    """Atomically write last.safetensors (model + optimiser tensors, and the JSON state in its
    metadata: one file, so one atomic write, holds a consistent checkpoint), then last.json (the
    same state, for people and scripts)."""
    tensors = {f"model.{k}": v for k, v in model.state_dict().items()}
    opt_t, opt_state = optimizer_tensors(opt)
    tensors.update(opt_t)
    full = {**state, "optimizer": opt_state}
    save_tensors(run / "last.safetensors", tensors, metadata={"step": state["step"], "state": json.dumps(full)})
    save_json(run / "last.json", full)


def load_checkpoint(run: Path, model: torch.nn.Module, opt: torch.optim.Optimizer, device) -> dict | None:
    """Restore the last checkpoint of ``run`` if there is one; returns its state (None: fresh run).

    The state comes from last.safetensors' own metadata, so a run killed between writing it and
    last.json resumes from the tensors' step; checkpoints without it (before session 14) read
    last.json, which must then be at the tensors' step."""
    meta, weights = run / "last.json", run / "last.safetensors"
    if not weights.is_file():
        return None
    header = load_metadata(weights)
    if "state" in header:
        state = json.loads(header["state"])
    elif meta.is_file():
        state = json.loads(meta.read_text())
        if "step" in header and int(header["step"]) != state["step"]:
            raise InputError(f"last.safetensors is at step {header['step']} but last.json at step "
                             f"{state['step']} (a run killed between the two writes): delete both to "
                             "start again, or resume from a copy of a matching pair", path=run)
    else:
        return None
    tensors = load_tensors(weights, device=device)
    model.load_state_dict(with_optional_state(network_tensors(tensors)))
    load_optimizer(opt, tensors, state.pop("optimizer"))
    return state


def _drop_metrics_after(path: Path, step: int) -> None:
    """Keep the metrics rows up to ``step`` (a resumed run's checkpoint): rows the interrupted run
    logged after its last checkpoint, and a line torn by the kill, would otherwise stay beside the
    resumed run's rows for the same steps."""
    if not path.is_file():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if row.get("step", 0) <= step:
            keep.append(line)
    write_atomic(path, "".join(k + "\n" for k in keep))


def init_from_weights(model: torch.nn.Module, weights: str) -> None:
    """Load network weights (a ``.safetensors`` state dict or training checkpoint such as a run's
    ``last.safetensors``, or "bundled" for the shipped ones) into ``model`` before a fresh run
    (fine-tuning). Raises InputError if they do not fit."""
    from .weights import DEFAULT_WEIGHTS

    path = DEFAULT_WEIGHTS if weights == "bundled" else Path(weights)
    tensors = with_optional_state(network_tensors(load_tensors(path, device="cpu")))
    load_fitting(model, tensors, path, what="init_weights")


def model_weights(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    m = model.module if hasattr(model, "module") else model
    return dict(m.state_dict())


# ----------------------------------------------------------------------------- validation


@torch.no_grad()
def sample_pmds(model: SFPT, samples: list, device, batch_size: int = 8) -> list[float]:
    """PMD (% of height, uncentred) of each paired sample, the model in whatever modes it is in."""
    errs = []
    for i in range(0, len(samples), batch_size):
        b = collate_pairs(samples[i:i + batch_size], device)
        out = model(b, cycle=False)
        d = (out.tgt_pred - b.tgt_posed).norm(dim=-1)  # (B, N)
        m = b.tgt_rest.mask.float()
        errs.extend(((d * m).sum(1) / m.sum(1) * 100).tolist())
    return errs


def validate(model: SFPT, samples: list, device, batch_size: int = 8) -> dict:
    """Mean PMD (% of height, uncentred) of the paired ``samples``, model in eval mode."""
    modes = [(m, m.training) for m in model.modules()]  # restored one by one (frozen parts stay in eval)
    model.eval()
    errs = sample_pmds(model, samples, device, batch_size)
    for m, mode in modes:
        m.train(mode)
    return {"pmd": float(np.mean(errs)) if errs else float("nan"), "n": len(errs)}


FREEZABLE = ("skinning", "encoder", "decoder")


def _parts(model: SFPT, names, option: str) -> list:
    """The SFPT parts named in config option ``option``; an unknown name is an InputError."""
    for n in names:
        if n not in FREEZABLE:
            raise InputError(f"{option}: unknown part {n!r}; choose from {list(FREEZABLE)}")
    return [getattr(model, n) for n in names]


def freeze_parts(model: SFPT, names) -> None:
    """Keep the named parts of ``model`` fixed: no gradients, and (see :func:`train_mode`) eval
    mode, so their BatchNorm layers use the running statistics, as at inference."""
    for part in _parts(model, names, "freeze"):
        for p in part.parameters():
            p.requires_grad_(False)


def train_mode(model: SFPT, frozen, norm_eval=()) -> None:
    """Training mode for everything but the frozen parts (eval mode: running statistics) and the
    BatchNorm layers of the ``norm_eval`` parts, which normalise with their running statistics (and
    leave them unchanged) while the parts' weights still train: the features such a part passes on
    are the ones it passes on at inference, so there is no train/inference normalisation mismatch."""
    model.train()
    for part in _parts(model, frozen, "freeze"):
        part.eval()
    for part in _parts(model, norm_eval, "norm_eval"):
        for mod in part.modules():
            if isinstance(mod, MaskedBatchNorm):
                mod.eval()


# ----------------------------------------------------------------------------- plots


def plot_curves(run: Path) -> Path | None:
    """Losses (log scale) and validation PMD from metrics.jsonl to curves.png."""
    path = run / "metrics.jsonl"
    if not path.is_file():
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    train = [r for r in rows if r.get("kind") == "train"]
    val = [r for r in rows if r.get("kind") == "val"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    if train:
        x = [r["samples"] for r in train]
        for key in sorted(train[-1]["loss"]):
            y = np.abs(np.array([r["loss"].get(key, np.nan) for r in train], dtype=float))
            if np.nanmax(y) > 0:  # a term that is 0 at a step (e.g. no rest-only sample in it): a gap
                axes[0].plot(x, np.where(y > 0, y, np.nan), label=key, marker=".", markersize=3)
        axes[0].set_yscale("log")
        axes[0].set_xlabel("samples")
        axes[0].set_title("training loss terms (unweighted)")
        axes[0].legend(fontsize=7)
    for name in sorted({k for r in val for k in r.get("pmd", {})}):
        axes[1].plot([r["samples"] for r in val], [r["pmd"][name] for r in val], marker="o", label=name)
    axes[1].set_xlabel("samples")
    axes[1].set_ylabel("PMD (% of height)")
    axes[1].set_title("validation PMD")
    if val:
        axes[1].legend(fontsize=7)
    fig.tight_layout()
    out = run / "curves.png"
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


# ----------------------------------------------------------------------------- the loop


class StepBatches(torch.utils.data.Dataset):
    """Item j = the collated CPU batch of step ``start + j`` for ``rank`` (the same samples as the
    in-process path: ``sample_batch`` is a pure function of the step). Each worker process builds
    its own CPU sources from the config on first use."""

    def __init__(self, cfg: TrainConfig, rank: int, per_rank: int, start: int):
        self.cfg, self.rank, self.per_rank, self.start = cfg, rank, per_rank, start
        self._sources = None

    def __len__(self) -> int:
        return max(self.cfg.steps - self.start, 0)

    def __getitem__(self, j: int):
        if self._sources is None:
            torch.set_num_threads(1)
            self._sources = build_sources(self.cfg.sources, "train", self.cfg.seed, torch.device("cpu"))
        step = self.start + j
        idx = range(self.rank * self.per_rank, (self.rank + 1) * self.per_rank)
        return collate_pairs(sample_batch(self._sources, self.cfg.mix, idx, self.cfg.seed, step), "cpu",
                             fps_samples=fps_samples(self.cfg))


def fps_samples(cfg: TrainConfig) -> int:
    """Farthest-point samples per rest mesh the centre-spread loss uses (precomputed by collate on
    the CPU: the loss's own batched FPS is ~10 small GPU launches per sample)."""
    return LossConfig(**cfg.loss).spread_samples_per_part * NUM_PARTS


def _batch_stream(cfg: TrainConfig, sources: dict | None, rank: int, per_rank: int, start: int, device):
    """Batches of steps start, start+1, ... on ``device``: built in this process from ``sources``
    (``num_workers`` = 0), or by ``num_workers`` spawned processes that prefetch ahead of the GPU."""
    idx = range(rank * per_rank, (rank + 1) * per_rank)
    if cfg.num_workers == 0:
        step = start
        while True:
            yield collate_pairs(sample_batch(sources, cfg.mix, idx, cfg.seed, step), device,
                                fps_samples=fps_samples(cfg))
            step += 1
    loader = torch.utils.data.DataLoader(
        StepBatches(cfg, rank, per_rank, start), batch_size=None, shuffle=False, num_workers=cfg.num_workers,
        prefetch_factor=4, multiprocessing_context="spawn", pin_memory=torch.device(device).type == "cuda")
    for batch in loader:
        yield batch.to(device)


@dataclass
class TrainResult:
    """What :func:`train` returns: the final JSON state and the trained network (this rank's copy)."""

    state: dict
    model: SFPT


def train(cfg: TrainConfig, sources: dict | None = None, val_sets: dict | None = None) -> TrainResult:
    """Run (or resume) training. ``sources`` / ``val_sets`` override the config's specs (tests pass
    ready-made sources)."""
    rank, world, local_rank = _dist_info()
    device = _resolve_device(cfg.device, local_rank)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    if cfg.batch_size % world:
        raise InputError(f"batch_size {cfg.batch_size} is not divisible by the {world} processes")
    per_rank = cfg.batch_size // world
    if device.type == "cuda" and cfg.tf32:
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
    torch.manual_seed(cfg.seed)  # identical initial weights on every rank
    run = Path(cfg.out_dir)
    model = SFPT().to(device)
    freeze_parts(model, cfg.freeze)
    trainable = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(trainable, lr=cfg.lr, weight_decay=cfg.weight_decay)
    loss_cfg = LossConfig(**cfg.loss)
    state = load_checkpoint(run, model, opt, device)
    resumed = state is not None
    if not resumed and cfg.init_weights:
        init_from_weights(model, cfg.init_weights)
    model.decoder.anchor = cfg.decoder_anchor  # the config decides (over what the loaded weights say)
    if cfg.decoder_correction is not None:
        model.decoder.correction = cfg.decoder_correction
    if cfg.source_fit is not None:
        model.source_fit_setting = cfg.source_fit
    if state is None:
        state = {"step": 0, "samples": 0, "best_val": None, "elapsed_s": 0.0, "config": dataclasses.asdict(cfg)}
    net = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[local_rank] if device.type == "cuda" else None)
    if sources is None and cfg.num_workers == 0:
        sources = build_sources(cfg.sources, "train", cfg.seed, device)
    if val_sets is None:
        val_sets = build_val_sets(cfg.val_sources, cfg.seed, cfg.val_samples, device)
    if rank == 0:
        run.mkdir(parents=True, exist_ok=True)
        save_json(run / "config.json", dataclasses.asdict(cfg))
    if rank == 0 and resumed:
        _drop_metrics_after(run / "metrics.jsonl", state["step"])
    log = open(run / "metrics.jsonl", "a") if rank == 0 else None
    gen = torch.Generator(device=device).manual_seed(cfg.seed * 1000 + rank)
    amp = device.type == "cuda" and cfg.precision == "bf16"
    t0 = time.time()
    elapsed0 = state["elapsed_s"]
    bar = tqdm(total=cfg.steps, initial=state["step"], disable=rank != 0, desc="train", unit="step",
               dynamic_ncols=True)
    window_t, window_n, window_wait = time.time(), 0, 0.0
    stop_reason = "steps"
    train_mode(model, cfg.freeze, cfg.norm_eval)
    batches = _batch_stream(cfg, sources, rank, per_rank, state["step"], device)
    while state["step"] < cfg.steps:
        step = state["step"]
        gen.manual_seed(int(np.random.default_rng([cfg.seed, rank, step, 7]).integers(2**62)))  # loss sampling
        t_wait = time.perf_counter()
        batch = next(batches)  # blocks only when the data workers fall behind the step
        window_wait += time.perf_counter() - t_wait
        for group in opt.param_groups:
            group["lr"] = lr_at(cfg, step)
        with torch.autocast(device_type="cuda", dtype=torch.bfloat16, enabled=amp):
            out = net(batch, cycle=not bool(batch.paired.all()))
        loss, terms = total_loss(out, batch, loss_cfg, generator=gen)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"non-finite loss at step {step}: { {k: float(v) for k, v in terms.items()} }")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip:
            torch.nn.utils.clip_grad_norm_(trainable, cfg.grad_clip)
        opt.step()
        state["step"] = step + 1
        state["samples"] += cfg.batch_size
        window_n += cfg.batch_size
        bar.update(1)
        log_now = state["step"] % cfg.log_every == 0 or state["step"] == cfg.steps
        if world > 1 and log_now:  # log the global batch's loss: the mean of the ranks' equal shares
            names = sorted(terms)
            vec = torch.stack([terms[k].float() for k in names])
            dist.all_reduce(vec)
            terms = {k: v / world for k, v in zip(names, vec)}
        if rank == 0 and log_now:
            now = time.time()
            sps = window_n / max(now - window_t, 1e-9)
            wait = window_wait / max(now - window_t, 1e-9)
            window_t, window_n, window_wait = now, 0, 0.0
            row = {"kind": "train", "step": state["step"], "samples": state["samples"], "lr": lr_at(cfg, step),
                   "time_s": elapsed0 + now - t0, "samples_per_s": sps, "data_wait": wait,
                   "loss": {k: float(v) for k, v in terms.items()}}
            log.write(json.dumps(row) + "\n")
            log.flush()
            bar.set_postfix(loss=f"{float(terms['total']):.4f}", sps=f"{sps:.0f}")
        if val_sets and rank == 0 and (state["step"] % cfg.val_every == 0 or state["step"] == cfg.steps):
            pmd = {name: validate(model, vs, device)["pmd"] for name, vs in val_sets.items()}
            score = float(np.mean(list(pmd.values())))
            log.write(json.dumps({"kind": "val", "step": state["step"], "samples": state["samples"], "pmd": pmd}) + "\n")
            log.flush()
            if state["best_val"] is None or score < state["best_val"]:
                state["best_val"] = score
                state["best_step"] = state["step"]
                save_tensors(run / "best.safetensors", model_weights(model), metadata={"step": state["step"], "val_pmd": score})
            plot_curves(run)
        timed_out = cfg.max_minutes is not None and (time.time() - t0) > cfg.max_minutes * 60
        if rank == 0 and (state["step"] % cfg.ckpt_every == 0 or state["step"] == cfg.steps or timed_out):
            state["elapsed_s"] = elapsed0 + time.time() - t0
            save_checkpoint(run, model, opt, state)
        if world > 1:
            flag = torch.tensor([1.0 if timed_out else 0.0], device=device)
            dist.all_reduce(flag)
            timed_out = bool(flag.item() > 0)
        if timed_out:
            stop_reason = "time"
            break
    bar.close()
    if rank == 0:
        state["elapsed_s"] = elapsed0 + time.time() - t0
        save_checkpoint(run, model, opt, state)
        if not (run / "best.safetensors").exists():
            save_tensors(run / "best.safetensors", model_weights(model), metadata={"step": state["step"]})
        log.close()
        plot_curves(run)
        print(f"sfpt train: {'resumed, ' if resumed else ''}stopped at step {state['step']} ({stop_reason}), "
              f"{state['samples']} samples, run folder {run}", file=sys.stderr)
    if world > 1:
        dist.barrier()
    state["stop_reason"] = stop_reason
    return TrainResult(state, model)


def train_from_config(path: str, out_dir: str | None = None, max_minutes: float | None = None,
                      seed: int | None = None) -> TrainResult:
    """``sfpt train``'s entry: load the JSON config, apply overrides (run folder, time limit, seed),
    train (or resume); the process group of a ``torchrun`` launch is closed at the end either way."""
    cfg = TrainConfig.from_json(path)
    if out_dir:
        cfg.out_dir = out_dir
    if max_minutes is not None:
        cfg.max_minutes = max_minutes
    if seed is not None:
        cfg.seed = seed
    try:
        return train(cfg)
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()


if __name__ == "__main__":  # ``python -m sfpt_warp.train ARGS`` (what torchrun launches) is ``sfpt train ARGS``
    from sfpt_warp.cli import main

    sys.exit(main(["train", *sys.argv[1:]]))
