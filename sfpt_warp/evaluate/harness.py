"""Run methods on datasets of PairSamples, score every case, and write the report.

``evaluate(methods, datasets, out_dir)`` is the library entry; ``main_eval(argv)`` is the
``sfpt eval`` command (also ``python -m sfpt_warp.evaluate``). The harness depends only on
:class:`~sfpt_warp.data.sample.PairSample` and the :class:`~sfpt_warp.evaluate.method.Method`
interface: data producers and the network plug in through :func:`register_dataset` and
:func:`register_method`.

Per case (paired samples only; unpaired ones are counted and skipped): PMD, centred PMD,
NPT squared PMD (both variants), edge-length change of the prediction and of the ground truth,
seconds per prediction. Per dataset x method: summaries (mean, median, std), semantic
consistency over the distinct target characters when the method returns weights and the targets
have labels, and jitter over sequences (samples whose ``meta`` has ``sequence`` and ``frame``).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from sfpt_warp.data.sample import PairSample
from sfpt_warp.errors import InputError
from sfpt_warp.evaluate import metrics as M
from sfpt_warp.evaluate.method import Method, Prediction, check_prediction
from sfpt_warp.mesh.topology import unique_edges

CASE_METRICS = ("pmd", "pmd_centred", "pmd2", "pmd2_centred", "edge", "edge_gt", "seconds")


def note_labels(labelled: dict[str, tuple[np.ndarray, np.ndarray]], sample: PairSample,
                weights: np.ndarray | None) -> None:
    """Keep ``sample``'s target's first predicted labels (argmax of ``weights``) beside its
    ground-truth labels in ``labelled`` (target name → (pred, gt)): semantic consistency counts
    each distinct character once. Nothing is kept without weights or labels."""
    if weights is not None and sample.tgt.labels is not None and sample.tgt.name not in labelled:
        labelled[sample.tgt.name] = (M.labels_from_weights(weights), np.asarray(sample.tgt.labels))


def labelled_consistency(labelled: dict[str, tuple[np.ndarray, np.ndarray]]) -> dict:
    """:func:`~sfpt_warp.evaluate.metrics.semantic_consistency` over what :func:`note_labels` kept
    (the characters must share one ground-truth label space)."""
    return M.semantic_consistency([p for p, _ in labelled.values()], [g for _, g in labelled.values()])


@dataclass
class Example:
    """One case kept for the report's picture: the sample and each method's predicted vertices."""

    dataset: str
    sample: PairSample
    predictions: dict[str, np.ndarray] = field(default_factory=dict)
    motion: float = 0.0


@dataclass
class Results:
    """Everything :func:`evaluate` measured.

    Attributes:
        rows: one dict per (dataset, method, case): ``dataset, method, case, src, tgt`` and the
            :data:`CASE_METRICS` (PMDs in % of height, NPT in (% of height)^2, edge as a fraction).
        summary: one dict per (dataset, method): ``count``, ``skipped`` (unpaired cases),
            ``<metric>_mean`` / ``_median`` / ``_std`` for the case metrics, ``sem_pred_to_gt``,
            ``sem_gt_to_pred``, ``sem_characters`` (NaN / 0 without weights or labels),
            ``jitter_acc_error`` / ``jitter_acc_pred`` / ``jitter_acc_gt`` / ``jitter_sequences``.
        sequences: one dict per (dataset, method, sequence, target) with the jitter numbers.
        examples: per dataset, the paired case that moves most from rest, with every
            method's prediction (for the report's picture).
        methods, datasets: names in evaluation order.
    """

    rows: list[dict] = field(default_factory=list)
    summary: list[dict] = field(default_factory=list)
    sequences: list[dict] = field(default_factory=list)
    examples: dict[str, Example] = field(default_factory=dict)
    methods: list[str] = field(default_factory=list)
    datasets: list[str] = field(default_factory=list)

    def table(self, dataset: str) -> list[dict]:
        """Summary rows of one dataset, in method order."""
        return [s for s in self.summary if s["dataset"] == dataset]


# --------------------------------------------------------------------------- scoring one case
def score_case(sample: PairSample, pred: Prediction) -> dict[str, float]:
    """Case metrics of a checked prediction on a paired sample (see :data:`CASE_METRICS`)."""
    rest = np.asarray(sample.tgt.rest, dtype=np.float64)
    gt = np.asarray(sample.tgt_posed, dtype=np.float64)
    if gt.shape != rest.shape:
        raise InputError(f"target {sample.tgt.name!r}: ground truth shape {gt.shape} != rest {rest.shape}")
    edges = unique_edges(sample.tgt.faces, rest.shape[0])
    v = pred.verts
    return {
        "pmd": M.pmd(v, gt, rest),
        "pmd_centred": M.pmd(v, gt, rest, centred=True),
        "pmd2": M.pmd_squared(v, gt, rest),
        "pmd2_centred": M.pmd_squared(v, gt, rest, centred=True),
        "edge": M.edge_length_change(v, rest, edges),
        "edge_gt": M.edge_length_change(gt, rest, edges),
    }


def _case_id(sample: PairSample, index: int) -> str:
    return str(sample.meta.get("id", index))


def _batches(it: Iterable[PairSample], size: int) -> Iterable[list[PairSample]]:
    batch: list[PairSample] = []
    for s in it:
        batch.append(s)
        if len(batch) == size:
            yield batch
            batch = []
    if batch:
        yield batch


def _predict(method: Method, batch: list[PairSample]) -> tuple[list[Prediction], float]:
    """Predictions for a batch (``predict_batch`` when the method has it) and seconds per case."""
    t0 = time.perf_counter()
    if hasattr(method, "predict_batch") and len(batch) > 1:
        preds = list(method.predict_batch(batch))
        if len(preds) != len(batch):
            raise InputError(f"method {method.name!r}: predict_batch returned {len(preds)} predictions for {len(batch)} samples")
    else:
        preds = [method.predict(s) for s in batch]
    return preds, (time.perf_counter() - t0) / len(batch)


# --------------------------------------------------------------------------- the harness
def evaluate(methods: Sequence[Method], datasets: Mapping[str, Iterable[PairSample]], out_dir=None, *,
             batch_size: int = 1, limit: int | None = None, progress: bool | None = None,
             write: bool = True) -> Results:
    """Run every method on every case of every dataset and score it.

    Args:
        methods: objects with ``name`` and ``predict(sample) -> Prediction`` (names unique).
        datasets: name -> iterable of PairSample (iterated once; generators are fine).
        out_dir: where the report goes (``results.json``, ``results.md``, PNGs); required if write.
        batch_size: cases handed at once to methods that define ``predict_batch``.
        limit: at most this many cases per dataset (None = all).
        progress: tqdm bar (None = only when stderr is a terminal).
        write: write the report files (see :func:`sfpt_warp.evaluate.report.write_report`).
    Returns:
        :class:`Results`.
    """
    names = [m.name for m in methods]
    if len(set(names)) != len(names):
        raise InputError(f"method names must be unique, got {names}")
    if write and out_dir is None:
        raise InputError("evaluate(write=True) needs an out_dir")
    if progress is None:
        progress = sys.stderr.isatty()
    res = Results(methods=names, datasets=list(datasets))
    for dname, data in datasets.items():
        _evaluate_dataset(res, dname, data, methods, batch_size, limit, progress)
    if write:
        from sfpt_warp.evaluate.report import write_report

        write_report(res, out_dir)
    return res


def _evaluate_dataset(res: Results, dname: str, data: Iterable[PairSample], methods: Sequence[Method],
                      batch_size: int, limit: int | None, progress: bool) -> None:
    total = len(data) if hasattr(data, "__len__") else None
    if limit is not None:
        total = limit if total is None else min(total, limit)
    rows: dict[str, list[dict]] = {m.name: [] for m in methods}
    labelled: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]] = {m.name: {} for m in methods}
    seqs: dict[tuple, list] = {}
    skipped = 0
    index = 0
    bar = tqdm(total=total, desc=f"eval {dname}", unit="case", disable=not progress)

    def limited():
        for i, s in enumerate(data):
            if limit is not None and i >= limit:
                return
            yield s

    for batch in _batches(limited(), batch_size):
        for s in batch:
            if not isinstance(s, PairSample):
                raise InputError(f"dataset {dname!r}: expected PairSample items, got {type(s).__name__}")
        paired = [s for s in batch if s.paired]
        skipped += len(batch) - len(paired)
        _pick_example(res, dname, paired)
        for m in methods:
            if not paired:
                break
            preds, sec = _predict(m, paired)
            for j, (s, p) in enumerate(zip(paired, preds)):
                p = check_prediction(p, s, m.name)
                row = {"dataset": dname, "method": m.name, "case": _case_id(s, index + j),
                       "src": s.src.name, "tgt": s.tgt.name, **score_case(s, p), "seconds": sec}
                rows[m.name].append(row)
                note_labels(labelled[m.name], s, p.weights)
                if "sequence" in s.meta and "frame" in s.meta:
                    key = (m.name, str(s.meta["sequence"]), s.tgt.name)
                    seqs.setdefault(key, []).append((s.meta["frame"], p.verts, np.asarray(s.tgt_posed, np.float64),
                                                     np.asarray(s.tgt.rest, np.float64)))
                if res.examples[dname].sample is s:
                    res.examples[dname].predictions[m.name] = p.verts
        index += len(batch)
        bar.update(len(batch))
    bar.close()
    seq_rows = _jitter_rows(dname, seqs)
    res.sequences.extend(seq_rows)
    for m in methods:
        res.rows.extend(rows[m.name])
        res.summary.append(_summarise(dname, m.name, rows[m.name], skipped, labelled[m.name],
                                      [r for r in seq_rows if r["method"] == m.name]))


def _motion(s: PairSample) -> float:
    """Mean ground-truth displacement from rest, in target units."""
    return float(np.linalg.norm(np.asarray(s.tgt_posed, np.float64) - np.asarray(s.tgt.rest, np.float64), axis=1).mean())


def _pick_example(res: Results, dname: str, paired: list[PairSample]) -> None:
    """Keep as the dataset's example the paired case whose ground truth moves most from rest."""
    for s in paired:
        cur = res.examples.get(dname)
        if cur is None or _motion(s) > cur.motion:
            res.examples[dname] = Example(dname, s)
            res.examples[dname].motion = _motion(s)


def _jitter_rows(dname: str, seqs: dict[tuple, list]) -> list[dict]:
    """Jitter per sequence: frames sorted by ``meta['frame']``, sequences of < 3 frames dropped."""
    out = []
    for (mname, seq, tgt), frames in seqs.items():
        if len(frames) < 3:
            continue
        frames.sort(key=lambda f: f[0])
        j = M.jitter(np.stack([f[1] for f in frames]), np.stack([f[2] for f in frames]), frames[0][3])
        out.append({"dataset": dname, "method": mname, "sequence": seq, "tgt": tgt, "frames": len(frames), **j})
    return out


def _summarise(dname: str, mname: str, rows: list[dict], skipped: int,
               labelled: dict[str, tuple[np.ndarray, np.ndarray]], seq_rows: list[dict]) -> dict:
    out: dict = {"dataset": dname, "method": mname, "count": len(rows), "skipped": skipped}
    for k in CASE_METRICS:
        s = M.summarize(r[k] for r in rows)
        out[f"{k}_mean"], out[f"{k}_median"], out[f"{k}_std"] = s["mean"], s["median"], s["std"]
    if labelled:
        # Characters must share one ground-truth label space; targets in a dataset are assumed to.
        sem = labelled_consistency(labelled)
        out["sem_pred_to_gt"], out["sem_gt_to_pred"] = sem["pred_to_gt"], sem["gt_to_pred"]
        out["sem_characters"] = sem["n_characters"]
    else:
        out["sem_pred_to_gt"] = out["sem_gt_to_pred"] = float("nan")
        out["sem_characters"] = 0
    for k in ("acc_error", "acc_pred", "acc_gt"):
        out[f"jitter_{k}"] = M.summarize(r[k] for r in seq_rows)["mean"]
    out["jitter_sequences"] = len(seq_rows)
    return out


# --------------------------------------------------------------------------- registries + CLI
MethodFactory = Callable[[], Method]
DatasetFactory = Callable[[argparse.Namespace], Iterable[PairSample]]
_METHODS: dict[str, MethodFactory] = {}
_DATASETS: dict[str, tuple[DatasetFactory, str]] = {}


def register_method(name: str, factory: MethodFactory) -> None:
    """Make a method available to ``sfpt eval --methods NAME`` (factory() -> Method)."""
    _METHODS[name] = factory


def register_dataset(name: str, factory: DatasetFactory, help: str = "") -> None:
    """Make a dataset available to ``sfpt eval --datasets NAME``.

    ``factory(args)`` gets the parsed CLI namespace (``args.shared_dir``, ``args.limit``,
    ``args.seed``) and returns an iterable of PairSample.
    """
    _DATASETS[name] = (factory, help)


def _register_builtins() -> None:
    from sfpt_warp.evaluate import baselines as B
    from sfpt_warp.evaluate.synthetic import tube_pairs

    for n, cls in B.BASELINES.items():
        register_method(n, cls)
    register_dataset("synthetic", lambda args: tube_pairs(), "bent tubes (built in, for smoke tests)")

    def anny(kind):
        def make(args):  # imported on use only: the harness does not depend on the data layer
            from sfpt_warp.evaluate.anny_example import anny_test_pairs

            return anny_test_pairs(args.limit or 48, args.shared_dir, seed=args.seed, kind=kind)
        return make

    register_dataset("anny-test", anny("ordinary"), "test-split anny bodies x 4 test clips (needs the shared folder)")
    register_dataset("anny-test-stylized", anny("stylized"), "the same with cartoon-proportioned bodies")

    # the trained network (shipped weights, CUDA when present) and its test-time variants
    variants = {
        "sfpt": {},
        "sfpt_refine": {"refine": True},  # + test-time refinement (sfpt_warp.refine, defaults)
        "sfpt_mirror": {"mirror": True},  # averaged with its run on the mirrored pair (sfpt_warp.mirror)
        "sfpt_heading": {"heading": True},  # + the heading correction (sfpt_warp.heading), as PoseTransfer runs it
        "sfpt_bf16": {"precision": "bfloat16"},  # bfloat16 messages, PoseTransfer's default on AMX CPUs
        "sfpt_travel": {"travel": True},  # + the source's travel taken out and put back (sfpt_warp.travel)
    }

    def sfpt(name, options):
        def make():
            from sfpt_warp.evaluate.network import SFPTMethod

            return SFPTMethod(device="auto", name=name, **options)
        return make

    for name, options in variants.items():
        register_method(name, sfpt(name, options))

    def characters(groups):
        def make(args):
            from sfpt_warp.evaluate.datasets import character_pairs

            return character_pairs(groups, args.limit or 48, args.shared_dir, seed=args.seed)
        return make

    from sfpt_warp.evaluate.datasets import ANIMAL_TEST_GROUPS, HUMANOID_TEST_GROUPS

    register_dataset("test-humanoids", characters(HUMANOID_TEST_GROUPS),
                     "rigged humanoid test pairs (kaykit_adventurers, mesh2motion/human; needs the shared folder)")
    register_dataset("test-animals", characters(ANIMAL_TEST_GROUPS),
                     "rigged quadruped test pairs (quaternius/animals; needs the shared folder)")


_register_builtins()


def _shared_dir(arg: str | None) -> Path | None:
    d = arg or os.environ.get("SFPT_SHARED_DIR")
    return Path(d) if d else None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sfpt eval",
        description="Score pose-transfer methods on datasets of pair samples; writes results.md, "
                    "results.json and PNG plots.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example:\n  sfpt eval --datasets synthetic --methods rest,nn_disp,rotfield --out results/\n",
    )
    p.add_argument("--datasets", default="synthetic", help="comma-separated dataset names (see --list)")
    p.add_argument("--methods", default="rest,nn_disp,rotfield", help="comma-separated method names (see --list)")
    p.add_argument("--out", default="sfpt_eval", help="output folder (default: ./sfpt_eval)")
    p.add_argument("--limit", type=int, default=None, help="at most this many cases per dataset")
    p.add_argument("--batch-size", type=int, default=1, help="cases per predict_batch call")
    p.add_argument("--shared-dir", default=None, help="the shared data folder (default: $SFPT_SHARED_DIR)")
    p.add_argument("--seed", type=int, default=0, help="seed passed to dataset factories")
    p.add_argument("--list", action="store_true", help="list the available datasets and methods, then exit")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no summary print")
    return p


def _pick(kind: str, names: str, registry: dict) -> list[str]:
    out = [n.strip() for n in names.split(",") if n.strip()]
    unknown = [n for n in out if n not in registry]
    if unknown or not out:
        raise InputError(f"unknown {kind} {unknown or names!r}; available: {', '.join(sorted(registry))}")
    return out


def main_eval(argv: list[str] | None = None) -> int:
    """``sfpt eval`` / ``python -m sfpt_warp.evaluate``: parse options, evaluate, write the report."""
    args = build_parser().parse_args(argv)
    args.shared_dir = _shared_dir(args.shared_dir)
    if args.list:
        print("datasets:")
        for n, (_, h) in sorted(_DATASETS.items()):
            print(f"  {n:16s} {h}")
        print("methods:\n  " + "\n  ".join(sorted(_METHODS)))
        return 0
    if args.limit is not None and args.limit < 1:
        raise InputError(f"--limit must be >= 1, got {args.limit}")
    dnames = _pick("dataset", args.datasets, _DATASETS)
    mnames = _pick("method", args.methods, _METHODS)
    methods = [_METHODS[n]() for n in mnames]
    datasets = {n: _DATASETS[n][0](args) for n in dnames}
    res = evaluate(methods, datasets, args.out, batch_size=args.batch_size, limit=args.limit,
                   progress=None if not args.quiet else False)
    if not args.quiet:
        from sfpt_warp.evaluate.report import markdown_tables

        print(markdown_tables(res))
        print(f"report written to {args.out}")
    return 0
