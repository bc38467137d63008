"""Trainer: a short run on tiny data whose loss falls; checkpoint round trip; resume after an
interruption reproduces the uninterrupted run; 2-process gloo DDP matches one process."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from sfpt_warp.checkpoint import load_tensors
from sfpt_warp.data.toy import ToySource
from sfpt_warp.errors import InputError
from sfpt_warp.train import TrainConfig, lr_at, sample_batch, train


def _cfg(tmp_path: Path, **kw) -> TrainConfig:
    base = dict(out_dir=str(tmp_path / "run"), steps=12, batch_size=2, lr=2e-3, ckpt_every=4, val_every=6,
                log_every=1, device="cpu", sources={"toy": {"kind": "toy", "detail": 0, "n_characters": 8}},
                mix={"toy": 1.0}, val_sources={}, loss={"contrastive_samples": 32})
    base.update(kw)
    return TrainConfig(**base)


def _losses(run: Path) -> list[float]:
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    return [r["loss"]["total"] for r in rows if r["kind"] == "train"]


def test_data_stream_is_a_function_of_step_and_position():
    src = {"toy": ToySource(range(8), detail=0)}
    a = sample_batch(src, {"toy": 1.0}, range(4), seed=3, step=5)
    b = sample_batch(src, {"toy": 1.0}, range(4), seed=3, step=5)
    c = sample_batch(src, {"toy": 1.0}, range(2, 4), seed=3, step=5)  # rank 1 of 2
    d = sample_batch(src, {"toy": 1.0}, range(4), seed=3, step=6)
    assert all(np.array_equal(x.src_posed, y.src_posed) for x, y in zip(a, b))
    assert all(np.array_equal(x.src_posed, y.src_posed) for x, y in zip(a[2:], c))  # a slice, exactly
    assert not any(np.array_equal(x.src_posed, y.src_posed) for x, y in zip(a, d))


class FixedSource:
    """The same two real toy pairs every step: fitting them, the loss must fall."""

    def __init__(self):
        self.samples = ToySource(range(2), detail=0).sample(2, np.random.default_rng(0))

    def sample(self, n, rng):
        return self.samples[:n]


def test_short_run_loss_falls_and_checkpoints(tmp_path):
    cfg = _cfg(tmp_path, steps=25, val_every=25)
    val = {"toy": ToySource(range(4), detail=0).sample(2, np.random.default_rng(1))}
    state = train(cfg, sources={"toy": FixedSource()}, val_sets=val).state
    run = Path(cfg.out_dir)
    losses = _losses(run)
    assert len(losses) == 25
    assert np.mean(losses[-5:]) < 0.8 * np.mean(losses[:5]), losses
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    waits = [r["data_wait"] for r in rows if r["kind"] == "train"]
    assert all(0.0 < w < 1.0 for w in waits), waits  # batches built in this process: some waiting, not all
    for f in ("last.safetensors", "last.json", "best.safetensors", "metrics.jsonl", "curves.png", "config.json"):
        assert (run / f).is_file(), f
    meta = json.loads((run / "last.json").read_text())
    assert meta["step"] == 25 and meta["samples"] == 50 and state["step"] == 25
    w = load_tensors(run / "best.safetensors")
    from sfpt_warp.model import SFPT

    SFPT().load_state_dict(w)  # the best weights are a plain state dict of the network


def test_resume_after_interruption_matches_uninterrupted(tmp_path):
    full = _cfg(tmp_path / "a", steps=8, ckpt_every=4)
    train(full)
    # interrupted: stop at step 4 (as if killed right after the checkpoint), then resume
    part = _cfg(tmp_path / "b", steps=4, ckpt_every=4)
    train(part)
    resumed = _cfg(tmp_path / "b", steps=8, ckpt_every=4)
    train(resumed)
    la, lb = _losses(Path(full.out_dir)), _losses(Path(resumed.out_dir))
    assert len(lb) == 8
    np.testing.assert_allclose(la, lb, rtol=1e-4, atol=1e-6)
    wa = load_tensors(Path(full.out_dir) / "last.safetensors")
    wb = load_tensors(Path(resumed.out_dir) / "last.safetensors")
    for k in wa:
        torch.testing.assert_close(wa[k], wb[k], rtol=1e-4, atol=1e-6)


def test_a_kill_between_the_checkpoint_files_resumes_from_the_tensors(tmp_path):
    """Killed after last.safetensors (step 8) was written but before last.json (still step 4):
    the state travels inside the tensors file, so the run resumes at step 8, not at step 4 with
    step 8's weights; and metrics.jsonl rows logged after the checkpoint by the killed run are
    dropped on resume instead of appearing twice."""
    full = _cfg(tmp_path / "a", steps=12, ckpt_every=4)
    train(full)
    run = Path(_cfg(tmp_path / "b").out_dir)
    train(_cfg(tmp_path / "b", steps=4, ckpt_every=4))
    stale = (run / "last.json").read_text()
    train(_cfg(tmp_path / "b", steps=8, ckpt_every=4))
    (run / "last.json").write_text(stale)  # the kill: the json of step 4 beside the tensors of step 8
    rows = [json.loads(x) for x in (Path(full.out_dir) / "metrics.jsonl").read_text().splitlines()]
    with open(run / "metrics.jsonl", "a") as f:  # the killed run had logged steps 9 and 10
        for r in rows:
            if r["kind"] == "train" and r["step"] in (9, 10):
                f.write(json.dumps(r) + "\n")
    state = train(_cfg(tmp_path / "b", steps=12, ckpt_every=4)).state
    assert state["step"] == 12
    la, lb = _losses(Path(full.out_dir)), _losses(run)
    assert len(lb) == 12
    np.testing.assert_allclose(la, lb, rtol=1e-4, atol=1e-6)
    assert json.loads((run / "last.json").read_text())["step"] == 12


def test_an_old_checkpoint_whose_files_disagree_is_a_clear_error(tmp_path):
    """Checkpoints written before the state moved into the tensors file: a last.json at another
    step than last.safetensors' is refused with a message naming the run, not resumed wrongly."""
    from safetensors.torch import save_file

    cfg = _cfg(tmp_path, steps=4, ckpt_every=4)
    train(cfg)
    run = Path(cfg.out_dir)
    save_file(load_tensors(run / "last.safetensors"), str(run / "last.safetensors"), metadata={"step": "8"})
    with pytest.raises(InputError, match="step 8 but last.json at step 4"):
        train(_cfg(tmp_path, steps=8, ckpt_every=4))


def test_bad_config_is_a_clear_error(tmp_path):
    p = tmp_path / "c.json"
    p.write_text(json.dumps({"stepz": 3}))
    with pytest.raises(InputError, match="unknown config keys"):
        TrainConfig.from_json(p)
    p.write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        TrainConfig.from_json(p)
    with pytest.raises(InputError, match="not found"):
        TrainConfig.from_json(tmp_path / "missing.json")


def test_cli_seed_overrides_the_config(tmp_path):
    """`sfpt train --seed N` trains with seed N (saved in the run's config.json), the config file untouched."""
    import dataclasses

    from sfpt_warp.cli import main as cli_main

    cfg = dataclasses.asdict(_cfg(tmp_path, steps=2, ckpt_every=2, val_every=2, seed=3))
    p = tmp_path / "c.json"
    p.write_text(json.dumps(cfg))
    runs = {}
    for seed in (None, 5):
        out = tmp_path / f"run_{seed}"
        assert cli_main(["train", "--config", str(p), "--out", str(out)] + ([] if seed is None else ["--seed", str(seed)])) == 0
        assert json.loads((out / "config.json").read_text())["seed"] == (3 if seed is None else 5)
        runs[seed] = load_tensors(out / "last.safetensors")
    assert json.loads(p.read_text())["seed"] == 3
    assert any(not torch.equal(v, runs[5][k]) for k, v in runs[None].items() if v.is_floating_point())  # another init


def test_module_entry_is_the_cli_command(tmp_path):
    """`python -m sfpt_warp.train` (what torchrun launches) is `sfpt train`: the same flags in its
    help, and a missing config is the same one-line error and exit code 2, no traceback."""
    import subprocess

    def run(*args):
        return subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=300)

    mod, cli = run("-m", "sfpt_warp.train", "--help"), run("-m", "sfpt_warp.cli", "train", "--help")
    assert mod.returncode == cli.returncode == 0 and mod.stdout == cli.stdout
    assert all(flag in mod.stdout for flag in ("--config", "--out", "--max-minutes", "--seed"))
    missing = str(tmp_path / "missing.json")
    mod, cli = run("-m", "sfpt_warp.train", "--config", missing), run("-m", "sfpt_warp.cli", "train", "--config", missing)
    assert mod.returncode == cli.returncode == 2
    assert "missing.json" in mod.stderr and "not found" in mod.stderr and "Traceback" not in mod.stderr
    assert mod.stderr.strip().splitlines()[-1] == cli.stderr.strip().splitlines()[-1]


@pytest.mark.slow
def test_ddp_gloo_two_processes_match_one(tmp_path):
    """torchrun, 2 CPU processes, gloo: same global batch → parameters identical across ranks and
    the same parameters as one process (BatchNorm statistics are synchronised across ranks, each
    rank draws its exact slice of the global batch). Two terms are switched off here: the
    contrastive term samples vertex pairs with a per-rank generator, and the transformation term
    averages over the occupied (sample, part) pairs of the batch, a normaliser that differs between
    a rank's half and the whole batch (under DDP both remain unbiased estimates, not identical)."""
    loss = {"contrastive": 0.0, "transformation": 0.0}
    cfg1 = _cfg(tmp_path / "one", steps=3, batch_size=4, ckpt_every=3, loss=loss)
    cfg2 = _cfg(tmp_path / "two", steps=3, batch_size=4, ckpt_every=3, loss=loss)
    for cfg in (cfg1, cfg2):
        Path(cfg.out_dir).parent.mkdir(parents=True, exist_ok=True)
        (Path(cfg.out_dir).parent / "cfg.json").write_text(json.dumps(cfg.__dict__))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    script = Path(__file__).parent / "ddp_worker.py"
    subprocess.run([sys.executable, str(script), str(Path(cfg1.out_dir).parent / "cfg.json")], check=True, env=env)
    subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                    str(script), str(Path(cfg2.out_dir).parent / "cfg.json")], check=True, env=env, timeout=600)
    r0 = load_tensors(Path(cfg2.out_dir).parent / "rank0.safetensors")
    r1 = load_tensors(Path(cfg2.out_dir).parent / "rank1.safetensors")
    for k in r0:
        torch.testing.assert_close(r0[k], r1[k], rtol=0, atol=0)  # identical across ranks
    l1, l2 = _losses(Path(cfg1.out_dir)), _losses(Path(cfg2.out_dir))
    assert len(l1) == len(l2) == 3
    # step 1: same weights, same global batch, synchronised BatchNorm -> the same loss, up to
    # float32 rounding: DDP normalises with the explicit synchronised formulas, one process with
    # torch's fused batch_norm (same maths: equal to 1e-13 in float64, ~1e-4 apart in float32
    # through the network's ~100 BatchNorm layers)
    np.testing.assert_allclose(l2[0], l1[0], rtol=3e-4)
    # later steps: the same curve (Adam's first steps amplify float-rounding differences of
    # near-zero gradients, so parameters are not bitwise equal to the one-process run). The spread
    # at step 3 follows the rounding, not the code's correctness: 3.2 % before and 5.1 % after a
    # change that only reordered float32 sums (matrix_to_quaternion, same function), on a 2-core
    # Intel Xeon; a wrong data slice or unsynchronised statistics fail the step-1 check above, a
    # missing gradient all-reduce the identical-ranks check
    np.testing.assert_allclose(l2, l1, rtol=0.1)


def test_background_workers_give_the_same_run(tmp_path):
    """num_workers > 0 (spawned processes building the batches) = the in-process data path."""
    inline = _cfg(tmp_path / "inline", steps=3, ckpt_every=3)
    workers = _cfg(tmp_path / "workers", steps=3, ckpt_every=3, num_workers=2)
    train(inline)
    train(workers)
    np.testing.assert_allclose(_losses(Path(workers.out_dir)), _losses(Path(inline.out_dir)), rtol=1e-5)


def test_lr_schedule_warmup_and_cosine():
    cfg = TrainConfig(lr=1e-3, lr_min=1e-5, lr_schedule="cosine", warmup_steps=10, steps=110)
    assert lr_at(cfg, 0) == pytest.approx(1e-4) and lr_at(cfg, 9) == pytest.approx(1e-3)
    assert lr_at(cfg, 10) == pytest.approx(1e-3)
    assert lr_at(cfg, 60) == pytest.approx(1e-5 + 0.5 * (1e-3 - 1e-5))  # half-way: the mean
    assert lr_at(cfg, 110) == pytest.approx(1e-5) and lr_at(cfg, 500) == pytest.approx(1e-5)
    lrs = [lr_at(cfg, k) for k in range(10, 111)]
    assert all(a >= b for a, b in zip(lrs, lrs[1:]))  # monotone decay
    assert lr_at(TrainConfig(lr=3e-4), 12345) == 3e-4
    with pytest.raises(InputError, match="lr_schedule"):
        lr_at(TrainConfig(lr_schedule="step"), 0)


def test_init_weights_start_a_fresh_run_from_given_weights(tmp_path):
    """A fresh run with init_weights starts from exactly those weights (0 steps: unchanged);
    weights that do not fit are a clear error."""
    from sfpt_warp.weights import DEFAULT_WEIGHTS

    state = train(_cfg(tmp_path, steps=0, init_weights="bundled", val_sources={})).state
    assert state["step"] == 0
    from sfpt_warp.model import with_optional_state

    got = load_tensors(Path(tmp_path / "run") / "best.safetensors")
    want = with_optional_state(load_tensors(DEFAULT_WEIGHTS))  # + entries newer than those weights
    assert set(got) == set(want) and all(torch.equal(got[k], want[k]) for k in want)
    # a run's training checkpoint (model. + optim. tensors) works as init_weights too
    train(_cfg(tmp_path / "d", steps=0, init_weights=str(tmp_path / "run" / "last.safetensors"), val_sources={}))
    again = load_tensors(Path(tmp_path / "d" / "run") / "best.safetensors")
    assert set(again) == set(want) and all(torch.equal(again[k], want[k]) for k in want)
    from sfpt_warp.checkpoint import save_tensors

    bad = tmp_path / "bad.safetensors"
    save_tensors(bad, {"x": torch.zeros(2)})
    with pytest.raises(InputError, match="do not fit"):
        train(_cfg(tmp_path / "c", steps=1, init_weights=str(bad)))


def test_frozen_parts_stay_fixed_and_in_eval_mode(tmp_path):
    """freeze: the frozen parts' weights and BatchNorm running statistics do not change (eval mode),
    the decoder trains; an unknown part is a clear error."""
    from sfpt_warp.train import freeze_parts, train_mode

    train(_cfg(tmp_path / "a", steps=2, init_weights="bundled"))  # reference: everything trains
    state = train(_cfg(tmp_path / "b", steps=3, init_weights="bundled", freeze=["skinning", "encoder"])).state
    assert state["step"] == 3
    from sfpt_warp.weights import DEFAULT_WEIGHTS

    before = load_tensors(DEFAULT_WEIGHTS)
    after = {k[6:]: v for k, v in load_tensors(Path(tmp_path / "b" / "run") / "last.safetensors").items()
             if k.startswith("model.")}
    for k in before:
        same = torch.equal(before[k], after[k])
        # running_mean / running_var included; the decoder's flag buffers (anchor, correction) stay
        assert same == (not k.startswith("decoder.net.")), k
    from sfpt_warp.model import SFPT

    m = SFPT()
    freeze_parts(m, ["encoder"])
    train_mode(m, ["encoder"])
    assert m.skinning.training and not m.encoder.training and not any(p.requires_grad for p in m.encoder.parameters())
    with pytest.raises(InputError, match="unknown part"):
        freeze_parts(m, ["head"])


def test_norm_eval_trains_weights_on_running_statistics(tmp_path):
    """norm_eval: the part's weights (and BatchNorm affine terms) train, its running statistics
    stay as loaded, and its BatchNorm layers alone are in eval mode."""
    from sfpt_warp.model import SFPT, MaskedBatchNorm
    from sfpt_warp.train import train_mode
    from sfpt_warp.weights import DEFAULT_WEIGHTS

    train(_cfg(tmp_path / "b", steps=3, init_weights="bundled", freeze=["skinning"],
               norm_eval=["encoder", "decoder"]))
    before = load_tensors(DEFAULT_WEIGHTS)
    after = {k[6:]: v for k, v in load_tensors(Path(tmp_path / "b" / "run") / "last.safetensors").items()
             if k.startswith("model.")}
    stats = [k for k in before if k.endswith(("running_mean", "running_var", "num_batches_tracked"))]
    assert stats and all(torch.equal(before[k], after[k]) for k in stats)
    weights = [k for k in before if k.startswith(("encoder.", "decoder.")) and k not in stats]
    assert any(not torch.equal(before[k], after[k]) for k in weights)
    assert all(torch.equal(before[k], after[k]) for k in before if k.startswith("skinning."))
    m = SFPT()
    train_mode(m, [], ["encoder"])
    assert m.encoder.training and m.decoder.training
    norms = [mod for mod in m.encoder.modules() if isinstance(mod, MaskedBatchNorm)]
    assert norms and not any(mod.training for mod in norms)
    with pytest.raises(InputError, match="unknown part"):
        train_mode(m, [], ["head"])


def test_decoder_anchor_is_trained_and_saved(tmp_path):
    """decoder_anchor: the run trains the anchored decoder from unanchored weights and saves the flag."""
    train(_cfg(tmp_path / "a", steps=2, init_weights="bundled", decoder_anchor=True))
    saved = load_tensors(Path(tmp_path / "a" / "run") / "last.safetensors")
    assert bool(saved["model.decoder.anchored"])


def test_splice_weights_takes_the_named_parts_from_the_donor(tmp_path):
    """benchmarks/splice_weights.py: the named parts' tensors from one file, everything else (other
    parts, inference settings, metadata) from the base; unknown part names refused."""
    import sys

    from safetensors import safe_open

    from sfpt_warp.checkpoint import save_tensors
    from sfpt_warp.model import SFPT
    from sfpt_warp.weights import DEFAULT_WEIGHTS

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    try:
        import splice_weights
    finally:
        sys.path.pop(0)
    torch.manual_seed(0)
    donor = tmp_path / "donor.safetensors"
    save_tensors(donor, SFPT().state_dict())  # fresh random network: every learned tensor differs
    out = tmp_path / "out.safetensors"
    assert splice_weights.main(["--base", str(DEFAULT_WEIGHTS), "--parts-from", str(donor),
                                "--parts", "skinning", "--out", str(out)]) == 0
    a, d, o = load_tensors(DEFAULT_WEIGHTS), load_tensors(donor), load_tensors(out)
    for k, v in o.items():
        ref = d[k] if k.startswith("skinning.") else a.get(k)
        if ref is None:  # optional state the shipped file predates: SFPT's default
            continue
        assert torch.equal(v, ref), k
    assert any(not torch.equal(a[k], d[k]) for k in a if k.startswith("skinning.") and a[k].is_floating_point())
    with safe_open(str(DEFAULT_WEIGHTS), "pt") as f0, safe_open(str(out), "pt") as f1:
        assert f1.metadata()["spliced"].startswith("skinning from") and f0.metadata().items() <= f1.metadata().items()
    with pytest.raises(ValueError, match="unknown part"):
        splice_weights.splice(a, d, ["skin"])
    half = splice_weights.splice(a, d, ["decoder"], alpha=0.5)  # interpolation: the midpoint
    for k, v in half.items():
        if k.startswith("decoder.") and v.is_floating_point():
            torch.testing.assert_close(v, (a[k] + d[k]) / 2, rtol=0, atol=1e-6)
        elif k.startswith("decoder."):
            assert torch.equal(v, d[k]), k
        else:
            assert torch.equal(v, a[k]), k
    with pytest.raises(ValueError, match="alpha must lie"):
        splice_weights.splice(a, d, ["decoder"], alpha=1.5)
